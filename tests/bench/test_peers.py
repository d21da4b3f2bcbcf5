"""Every peer strategy runs in the benchmark's rollout loop: costs, traces, latency, batching, CLI overrides."""

from __future__ import annotations

import numpy as np
import pytest

from dvac.bench.evaluate import WorkUnit, run_unit
from dvac.bench.noise import flow_noise, rollout_noise
from dvac.bench.presets import DENSE_FIXED, PEER_METHODS, SAMPLING_PEER_METHODS, get_preset
from dvac.execution import FAMILIES, ORACLE, parse_method
from dvac.records import read_jsonl
from dvac.rundir import UnitKey, episodes_path

NUM_STEPS = 6

# What each peer's recorded strategy must say, written from the method names' documented syntax with H = 16
# (random-meanX: the widest integer range centred on X inside [1, 16]; disagree: n_first = H // 2 = 8).
_DVAC_VARIANT = {"kind": "dvac-variant", "threshold": "alpha", "value": 2.0, "hysteresis": 1, "smooth": 1,
                 "gripper": False, "nogrip": False, "tail": 5, "window": 5, "n_min": 1, "n_max": 16}
EXPECTED_STRATEGY = {
    "te-m0.01": {"kind": "te", "m": 0.01, "query_every": 1},
    "te-m0": {"kind": "te", "m": 0.0, "query_every": 1},
    "random-mean2": {"kind": "random", "n_min": 1, "n_max": 3, "mean": 2.0, "matched": True},
    "random-mean4": {"kind": "random", "n_min": 1, "n_max": 7, "mean": 4.0, "matched": True},
    "random-mean6": {"kind": "random", "n_min": 1, "n_max": 11, "mean": 6.0, "matched": True},
    "random-mean8": {"kind": "random", "n_min": 1, "n_max": 15, "mean": 8.0, "matched": True},
    "random-mean10": {"kind": "random", "n_min": 4, "n_max": 16, "mean": 10.0, "matched": True},
    "random-mean12": {"kind": "random", "n_min": 8, "n_max": 16, "mean": 12.0, "matched": True},
    "random-6-16": {"kind": "random", "n_min": 6, "n_max": 16, "mean": 11.0, "matched": False},
    "speed-min": {"kind": "speed", "threshold": None, "local_min": True, "absolute": False, "position_dims": 3, "n_min": 1},
    "speed-thr0.1": {"kind": "speed", "threshold": 0.1, "local_min": False, "absolute": False, "position_dims": 3, "n_min": 1},
    "speed-thr0.3": {"kind": "speed", "threshold": 0.3, "local_min": False, "absolute": False, "position_dims": 3, "n_min": 1},
    "disagree-eps0.1": {"kind": "disagree", "eps": 0.1, "period": None, "n_first": 8},
    "disagree-eps0.3": {"kind": "disagree", "eps": 0.3, "period": None, "n_first": 8},
    "disagree-s4-eps0.1": {"kind": "disagree", "eps": 0.1, "period": 4, "n_first": 8},
    "disagree-s4-eps0.3": {"kind": "disagree", "eps": 0.3, "period": 4, "n_first": 8},
    "dvac-alpha2-hyst2": {**_DVAC_VARIANT, "hysteresis": 2},
    "dvac-alpha2-smooth3": {**_DVAC_VARIANT, "smooth": 3},
    "dvac-q0.9": {**_DVAC_VARIANT, "threshold": "quantile", "value": 0.9},
    "dvac-z2": {**_DVAC_VARIANT, "threshold": "zscore"},
    "dvac-alpha2-grip": {**_DVAC_VARIANT, "gripper": True},
    "dvac-alpha2-nogrip": {**_DVAC_VARIANT, "nogrip": True},
    "spread-S4-tau0.01": {"kind": "spread", "samples": 4, "mode": "tau", "tau": 0.01, "alpha": None, "window": None,
                          "n_min": 1, "n_max": 16, "executed_sample": 0},
    "spread-S4-alpha2": {"kind": "spread", "samples": 4, "mode": "alpha", "tau": None, "alpha": 2.0, "window": 5,
                         "n_min": 1, "n_max": 16, "executed_sample": 0},
    "spread-S4-elbow": {"kind": "spread", "samples": 4, "mode": "elbow", "tau": None, "alpha": None, "window": None,
                        "n_min": 1, "n_max": 16, "executed_sample": 0},
    "bid-N4-n4": {"kind": "bid", "samples": 4, "n": 4, "forward": False, "decay": 0.99, "weak_policy": None},
    "bid-N4-n4-fwd": {"kind": "bid", "samples": 4, "n": 4, "forward": True, "decay": 0.99},
    "oracle-shadow-eps0.05": {"kind": "oracle-shadow", "eps": 0.05, "deployable": False},
    "oracle-hindsight-k10": {"kind": "oracle-hindsight", "candidates": [1, 2, 4, 8, 16], "horizon": 32,
                             "continuation": 4, "max_seeds": 10, "deployable": False},
}
SAMPLES_PER_QUERY = {"spread-S4-tau0.01": 4, "spread-S4-alpha2": 4, "spread-S4-elbow": 4, "bid-N4-n4": 4, "bid-N4-n4-fwd": 8}


@pytest.fixture(scope="module")
def checkpoint16(tmp_path_factory):
    """A tiny untrained policy of the MetaWorld shapes with H = 16 (the plumbing needs no skill)."""
    torch = pytest.importorskip("torch")
    from dvac.bench.policy import FlowPolicy, PolicyConfig, save_checkpoint

    torch.manual_seed(0)
    config = PolicyConfig(obs_dim=39, action_dim=4, chunk_size=16, width=32, depth=1, num_heads=2, num_steps=NUM_STEPS)
    path = tmp_path_factory.mktemp("ckpt16") / "policy"
    save_checkpoint(FlowPolicy(config), config, path)
    torch.manual_seed(1)  # the weak checkpoint of bid-...-fwd (training writes it with weak_checkpoint_at)
    save_checkpoint(FlowPolicy(config), config, path / "weak")
    return path


def _unit(run_dir, checkpoint, method, seeds, *, num_envs=2, latency=0, steps=24):
    return WorkUnit(run_dir=str(run_dir), checkpoint=str(checkpoint), task="reach-v3", condition="clean",
                    method=method, seeds=tuple(seeds), env={"max_episode_steps": steps},
                    eval={"num_envs": num_envs, "num_steps": NUM_STEPS, "tail": 5, "latency_steps": latency})


def _check_costs(rec, method):
    from dvac.bench.analysis.run import Episode

    trace = rec["trace"]
    adopted = [e for e in trace if e.get("adopted", True)]
    samples = rec["samples"] // max(rec["queries"], 1)
    if rec["strategy"]["kind"] == "oracle-hindsight":
        # its look-ahead calls are queries (and NFE) that leave no decision in the trace
        assert rec["queries"] >= len(trace)
    else:
        assert rec["queries"] == len(trace)
    assert rec["policy_calls"] == len(adopted) == len(rec["exec_lengths"])
    # executed = decided up to the chunk the episode's end cuts; any later one (still in flight) ran 0
    decided = [e["n_exec"] for e in adopted]
    executed = rec["exec_lengths"]
    cut = next((i for i, (e, d) in enumerate(zip(executed, decided, strict=True)) if e != d), len(decided))
    assert executed[:cut] == decided[:cut] and all(e == 0 for e in executed[cut + 1:])
    assert cut == len(decided) or 0 <= executed[cut] < decided[cut]
    assert all(e["n_exec"] == 0 for e in trace if not e.get("adopted", True))
    steps = [e["step"] for e in trace]
    assert steps == sorted(set(steps)) and steps[0] == 0
    assert sum(rec["exec_lengths"]) == rec["steps"]
    if samples == 1:
        assert rec["nfe"] == NUM_STEPS * rec["queries"]
    Episode.from_record(rec, where=method)  # the analysis reads it


def test_the_expected_strategies_cover_the_peer_presets():
    assert set(EXPECTED_STRATEGY) == {*PEER_METHODS, *SAMPLING_PEER_METHODS}


@pytest.mark.parametrize("method", [*PEER_METHODS, *SAMPLING_PEER_METHODS])
def test_every_peer_runs_and_accounts_its_cost(tmp_path, checkpoint16, method):
    result = run_unit(_unit(tmp_path, checkpoint16, method, [1_000_000, 1_000_001]))
    assert result.episodes_done == 2
    expected = EXPECTED_STRATEGY[method]
    for rec in read_jsonl(episodes_path(tmp_path, UnitKey("reach-v3", "clean", method))):
        assert rec["method"] == method and rec["latency_steps"] == 0
        assert {k: rec["strategy"].get(k) for k in expected} == expected
        if method in SAMPLES_PER_QUERY:
            assert rec["strategy"]["cost"]["samples_per_query"] == SAMPLES_PER_QUERY[method]
            assert rec["samples"] == SAMPLES_PER_QUERY[method] * rec["queries"]
        _check_costs(rec, method)


@pytest.mark.parametrize("method", ["fixed-4", "dvac-alpha2", "te-m0.01", "random-4-12", "speed-min", "disagree-s4-eps0.1",
                                    "dvac-z2"])
def test_latency_in_the_rollout(tmp_path, checkpoint16, method):
    run_unit(_unit(tmp_path, checkpoint16, method, [1_000_000], latency=2))
    (rec,) = read_jsonl(episodes_path(tmp_path, UnitKey("reach-v3", "clean", parse_method(method).name)))
    assert rec["latency_steps"] == 2
    _check_costs(rec, method)
    later = [e for e in rec["trace"] if e.get("adopted", True)][1:]
    assert later and all(e["offset"] == 2 for e in later)


@pytest.mark.parametrize("method", ["random-4-12", "disagree-s4-eps0.1", "te-m0.01", "dvac-alpha2-grip"])
def test_outcomes_do_not_depend_on_batching(tmp_path, checkpoint16, method):
    seeds = [1_000_000 + i for i in range(3)]
    strip = lambda recs: [{k: v for k, v in r.items() if not k.endswith("time_s")} for r in recs]  # noqa: E731
    got = []
    for num_envs in (1, 3):
        run_unit(_unit(tmp_path / f"b{num_envs}", checkpoint16, method, seeds, num_envs=num_envs, latency=1, steps=18))
        recs = read_jsonl(episodes_path(tmp_path / f"b{num_envs}", UnitKey("reach-v3", "clean", parse_method(method).name)))
        got.append(sorted(strip(recs), key=lambda r: r["seed"]))
    assert got[0] == got[1]


def test_rollout_noise_for_querying_rows_only():
    import dvac
    from execution.scripted import ScriptedPlan, index_plan, step_obs

    ex = dvac.FixedHorizon(ScriptedPlan(index_plan(8)), 3, num_envs=3)
    ex.act(step_obs(3, 0))
    ex.reset([1])
    noise = rollout_noise(ex, np.array([0, 1, 2]), np.array([5, 6, 7]), (8, 2))
    assert noise.shape == (3, 8, 2) and not noise[[0, 2]].any()
    np.testing.assert_array_equal(noise[1], flow_noise(6, 0, (8, 2)))
    ex.num_samples = 4  # an S-sample executor gets (b, S, H, A), sample 0 = the single-sample noise
    noise = rollout_noise(ex, np.array([1]), np.array([5, 6, 7]), (8, 2))
    assert noise.shape == (1, 4, 8, 2)
    np.testing.assert_array_equal(noise[0, 0], flow_noise(6, 0, (8, 2)))
    assert not np.array_equal(noise[0, 1], noise[0, 0])


def test_peers_preset_covers_every_family():
    peers = get_preset("peers")
    kinds = {parse_method(m).kind for m in peers.methods}
    assert {f.kind for f in FAMILIES} <= kinds
    assert {parse_method(m).role for m in peers.methods if m.startswith("oracle-")} == {ORACLE}
    assert [m for m in peers.methods if m.startswith("fixed-")] == [f"fixed-{n}" for n in DENSE_FIXED]
    assert peers.cases == get_preset("quick").cases and get_preset("quick").methods != peers.methods
    # quick is chosen from the peers run: every quick method was measured there on the same cases and recipe
    assert set(get_preset("quick").methods) <= set(peers.methods)


def test_with_cases():
    quick = get_preset("quick")
    assert quick.with_cases(["push", "reach-v3"], ["clean"]).cases == (("push-v3", "clean"), ("reach-v3", "clean"))
    assert quick.with_cases(conditions=["obs_noise"]).cases == tuple((t, "obs_noise") for t in quick.tasks)
    assert quick.with_cases(["reach"]).cases == (("reach-v3", "clean"), ("reach-v3", "actuation_noise"))
    with pytest.raises(ValueError, match=r"unknown MetaWorld task\(s\) \['pusj'\]; valid tasks: assembly-v3"):
        quick.with_cases(["pusj"])
    with pytest.raises(ValueError, match=r"unknown condition\(s\) \['foggy'\]; valid conditions: clean, perturbed"):
        quick.with_cases(conditions=["foggy"])


def test_a_slice_of_a_preset_collects_the_demonstrations_of_the_whole_preset(monkeypatch, tmp_path):
    """A task's demonstration seed is its position's in the whole preset, whatever else runs beside it: a run of
    pick-place alone collects from 1000, as the five-task preset does (it used to collect from 0)."""
    from dvac.bench import data, pipeline
    from dvac.bench.presets import BenchPreset, named_demo_seed

    whole = get_preset("multimodal")
    assert [whole.demo_seed(t) for t in whole.tasks] == [1000 * i for i in range(len(whole.tasks))]
    assert "demo_seeds" not in whole.to_dict()  # every preset's own run.json stays as it was
    alone = whole.with_cases(["pick-place"])
    assert alone.demo_seed("pick-place-v3") == whole.demo_seed("pick-place-v3") == 1000
    assert alone.to_dict()["demo_seeds"] == [["pick-place-v3", 1000]]
    assert BenchPreset.from_dict(alone.to_dict()) == alone
    seen = {}
    monkeypatch.setattr(data, "collect", lambda task, n, *, seed, **kw: seen.setdefault(task, seed))
    pipeline.prepare_data(alone, tmp_path)
    assert seen == {"pick-place-v3": 1000}
    # A task from outside the preset gets a seed of its name, the same in every run, away from the positions'.
    outside = get_preset("quick").with_cases(["drawer-close", "push"])
    seed = outside.demo_seed("drawer-close-v3")
    assert seed == named_demo_seed("drawer-close-v3") and seed % 1000 == 0 and 100_000 <= seed < 400_000
    assert outside.demo_seed("push-v3") == get_preset("quick").demo_seed("push-v3")
    with pytest.raises(ValueError, match=r"task='reach-v3' is not one of the preset's tasks"):
        outside.demo_seed("reach-v3")


@pytest.mark.parametrize(("demo_seeds", "message"), [
    ((("reach-v3", 5),), r"demo_seeds must name each of the cases' tasks"),
    ((("push-v3", 5), ("push-v3", 6)), r"demo_seeds must name each of the cases' tasks"),
    ((("push-v3", -1),), r"demo_seeds\['push-v3'\]"),
    ("push-v3", r"demo_seeds must be \(task, seed\) pairs"),
])
def test_bad_demo_seeds_are_refused_naming_them(demo_seeds, message):
    import dataclasses

    push = get_preset("quick").with_cases(["push"])
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(push, demo_seeds=demo_seeds)


@pytest.mark.parametrize(("flags", "message"), [
    (["--tasks", "pusj"], "unknown MetaWorld task(s) ['pusj']; valid tasks:"),
    (["--conditions", "foggy"], "unknown condition(s) ['foggy']"),
    (["--methods", "fixed-4", "greedy-3"], "unknown method 'greedy-3': expected one of:"),
    (["--latency-steps", "-1"], "latency_steps must be an integer >= 0"),
])
def test_bench_overrides_refused_up_front(tmp_path, capsys, flags, message):
    from dvac.cli import main

    run_dir = tmp_path / "run"
    assert main(["bench", "--preset", "smoke", "--run-dir", str(run_dir), "--no-progress", *flags]) == 2
    assert message in capsys.readouterr().err
    assert not run_dir.exists()  # nothing was written


def test_every_preset_reads_back_from_its_run_json_config():
    """``BenchPreset.from_dict`` is ``to_dict``'s inverse through JSON (what ``dvac label`` reads from a bench run),
    and it names an unknown field."""
    import json

    from dvac.bench.presets import PRESETS, BenchPreset

    for name, preset in PRESETS.items():
        assert BenchPreset.from_dict(json.loads(json.dumps(preset.to_dict()))) == preset, name
    with pytest.raises(ValueError, match=r"unknown preset fields \['colour'\]"):
        BenchPreset.from_dict({**PRESETS["smoke"].to_dict(), "colour": "red"})
