"""Evaluation units: method names, resume after an interruption, determinism, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dvac.bench.evaluate import WorkUnit, run_unit
from dvac.records import append_jsonl, read_jsonl, repair_jsonl
from dvac.rundir import UnitKey, episodes_path


def test_jsonl_torn_line_is_repaired(tmp_path):
    path = tmp_path / "e.jsonl"
    append_jsonl(path, [{"seed": 1}, {"seed": 2}])
    with open(path, "a") as f:
        f.write('{"seed": 3, "succ')  # a write cut off by kill -9
    assert [r["seed"] for r in read_jsonl(path)] == [1, 2]
    append_jsonl(path, [{"seed": 3}])
    assert [r["seed"] for r in read_jsonl(path)] == [1, 2, 3]
    assert repair_jsonl(path) == 0
    path.write_text('{"seed": 1}\nnot json\n')
    with pytest.raises(ValueError, match=r"e\.jsonl:2: invalid JSON"):
        read_jsonl(path)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A tiny untrained policy of the MetaWorld shapes with random weights (plumbing needs no skill, but a
    fresh policy's velocity is 0, which would make every chunk and variance trivially equal)."""
    pytest.importorskip("torch")
    from bench.policies import TINY, make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy", **TINY)


def _unit(run_dir, checkpoint, method, seeds, num_envs=2):
    return WorkUnit(run_dir=str(run_dir), checkpoint=str(checkpoint), task="reach-v3", condition="clean",
                    method=method, seeds=tuple(seeds), env={"max_episode_steps": 20},
                    eval={"num_envs": num_envs, "num_steps": 4, "tail": 3})


def _strip_timing(records):
    return [{k: v for k, v in r.items() if not k.endswith("time_s")} for r in records]


def test_unit_records_and_resumes(tmp_path, tiny_checkpoint):
    seeds = [1_000_000 + i for i in range(5)]
    full = run_unit(_unit(tmp_path / "a", tiny_checkpoint, "dvac-alpha2-L3", seeds))
    assert full.episodes_done == 5
    recs = read_jsonl(episodes_path(tmp_path / "a", UnitKey("reach-v3", "clean", "dvac-alpha2-L3")))
    assert sorted(r["seed"] for r in recs) == seeds
    r = recs[0]
    assert r["steps"] == len(r["operating"]) == 20 and sum(r["exec_lengths"]) >= r["steps"]
    assert r["policy_calls"] == len(r["trace"]) == len(r["exec_lengths"]) and r["nfe"] == 4 * r["policy_calls"]
    assert all(len(t["variance"]) == 8 and t["tau"] > 0 for t in r["trace"])

    # Interrupted run: only 2 episodes made it to disk (plus a torn line), then the unit runs again.
    path_b = episodes_path(tmp_path / "b", UnitKey("reach-v3", "clean", "dvac-alpha2-L3"))
    run_unit(_unit(tmp_path / "b", tiny_checkpoint, "dvac-alpha2-L3", seeds[:2]))
    with open(path_b, "a") as f:
        f.write('{"seed": 1000002, "tr')
    resumed = run_unit(_unit(tmp_path / "b", tiny_checkpoint, "dvac-alpha2-L3", seeds))
    assert resumed.episodes_done == 3
    by_seed = lambda rs: sorted(_strip_timing(rs), key=lambda x: x["seed"])  # noqa: E731
    assert by_seed(read_jsonl(path_b)) == by_seed(recs)  # same episodes, none lost or counted twice
    assert run_unit(_unit(tmp_path / "b", tiny_checkpoint, "dvac-alpha2-L3", seeds)).episodes_done == 0


def test_outcomes_do_not_depend_on_batching(tmp_path, tiny_checkpoint):
    seeds = [1_000_000 + i for i in range(3)]
    run_unit(_unit(tmp_path / "b1", tiny_checkpoint, "fixed-4", seeds, num_envs=1))
    run_unit(_unit(tmp_path / "b3", tiny_checkpoint, "fixed-4", seeds, num_envs=3))
    a = read_jsonl(episodes_path(tmp_path / "b1", UnitKey("reach-v3", "clean", "fixed-4")))
    b = read_jsonl(episodes_path(tmp_path / "b3", UnitKey("reach-v3", "clean", "fixed-4")))
    key = lambda rs: sorted(_strip_timing(rs), key=lambda x: x["seed"])  # noqa: E731
    assert key(a) == key(b)
    assert all(r["exec_lengths"] == [4] * 5 for r in a)
    np.testing.assert_allclose(json.loads(json.dumps(a[0]["trace"][0]["variance"])), a[0]["trace"][0]["variance"])


def test_multi_task_checkpoint_conditions_on_the_task(tmp_path):
    torch = pytest.importorskip("torch")
    from dvac.bench.policy import FlowPolicy, PolicyConfig, save_checkpoint

    torch.manual_seed(0)
    config = PolicyConfig(obs_dim=39, action_dim=4, chunk_size=8, num_tasks=2, width=32, depth=1, num_heads=2,
                          num_steps=4)
    ckpt = save_checkpoint(FlowPolicy(config), config, tmp_path / "mt", tasks=["reach-v3", "push-v3"])
    unit = WorkUnit(run_dir=str(tmp_path / "run"), checkpoint=str(ckpt), task="push-v3", condition="clean",
                    method="fixed-8", seeds=(1_000_000,), env={"max_episode_steps": 10},
                    eval={"num_envs": 1, "num_steps": 4, "tail": 3})
    assert run_unit(unit).episodes_done == 1
    bad = WorkUnit(**{**unit.to_dict(), "task": "door-open-v3", "seeds": (1_000_000,)})
    with pytest.raises(ValueError, match="does not list task 'door-open-v3'"):
        run_unit(bad)


@pytest.mark.parametrize("method", ["fixed-16", "oracle-shadow-eps0"])
def test_exec_lengths_are_what_was_executed(tmp_path, method):
    """The episode's end cuts its last chunk: the actions executed sum to the steps taken (fixed-16 used to
    log 16 + 16 in a 20-step episode; the shadow oracle the last adopted chunk's whole length), while the
    trace's n_exec stays what the strategy decided. eps=0 adopts a new chunk at (almost) every step."""
    from bench.policies import TINY, make_checkpoint

    checkpoint = make_checkpoint(tmp_path / "h16", **{**TINY, "chunk_size": 16})
    unit = WorkUnit(run_dir=str(tmp_path / "run"), checkpoint=str(checkpoint), task="reach-v3", condition="clean",
                    method=method, seeds=(1_000_000, 1_000_001),
                    env={"max_episode_steps": 20, "terminate_on_success": False},
                    eval={"num_envs": 2, "num_steps": 4, "tail": 3})
    run_unit(unit)
    records = read_jsonl(unit.path)
    assert len(records) == 2
    for r in records:
        decided = [t["n_exec"] for t in r["trace"] if t.get("adopted", True)]
        assert r["steps"] == 20 and sum(r["exec_lengths"]) == 20
        assert len(r["exec_lengths"]) == r["policy_calls"] == len(decided)
        assert all(0 <= e <= d for e, d in zip(r["exec_lengths"], decided, strict=True))
        if method == "fixed-16":
            assert r["exec_lengths"] == [16, 4] and decided == [16, 16]
        else:
            assert r["exec_lengths"][:-1] == decided[:-1] and decided[-1] == 16 > r["exec_lengths"][-1]
            assert r["queries"] == 20 and r["policy_calls"] > 10  # mean N_exec = 20 / policy_calls, < 2
