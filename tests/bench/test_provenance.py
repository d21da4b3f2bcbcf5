"""Stale episodes are never reused: fingerprints, --redo, planned seeds, and a checkpoint's own task."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dvac.cli import main
from dvac.records import read_jsonl
from dvac.rundir import UnitKey, episodes_path

pytest.importorskip("metaworld")
pytest.importorskip("torch")

from bench.policies import TINY, make_checkpoint  # noqa: E402 - needs torch

FILE = "reach-v3__clean__fixed-2.jsonl"


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Two tiny checkpoints trained (nominally) on reach, same config, different weights."""
    root = tmp_path_factory.mktemp("ckpts")
    return (make_checkpoint(root / "a", seed=0, tasks=["reach-v3"], **TINY),
            make_checkpoint(root / "b", seed=1, tasks=["reach-v3"], **TINY))


def _eval(checkpoint: Path, run_dir: Path, *extra: str) -> list[str]:
    args = ["eval", "--checkpoint", str(checkpoint), "--task", "reach", "--run-dir", str(run_dir),
            "--episodes", "2", "--max-episode-steps", "10", "--num-envs", "2", "--workers", "1", "--num-steps", "4",
            "--methods", "fixed-2", "--no-progress"]
    return [*args, *extra]


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_records_carry_their_fingerprint(tmp_path, checkpoints):
    from dvac.bench.fingerprint import weights_sha256

    assert main(_eval(checkpoints[0], tmp_path / "r")) == 0
    records = read_jsonl(tmp_path / "r" / "episodes" / FILE)
    fp = records[0]["fingerprint"]
    assert all(r["fingerprint"] == fp for r in records)
    assert fp["weights_sha256"] == weights_sha256(checkpoints[0]) and len(fp["weights_sha256"]) == 64
    assert fp["task"] == "reach-v3" and fp["condition"] == "clean" and fp["method"] == "fixed-2"
    assert fp["strategy"] == {"kind": "fixed", "n": 2}
    assert fp["eval"]["num_steps"] == 4 and "num_envs" not in fp["eval"]  # batching does not change numbers
    assert fp["env"]["max_episode_steps"] == 10 and fp["policy_config"]["chunk_size"] == 8
    assert fp["chunk_policy"]["batch_block"] == 8
    assert {"dvac", "metaworld", "mujoco", "torch", "numpy"} <= set(fp["versions"])


@pytest.mark.parametrize(
    ("change", "field"),
    [("checkpoint", "weights_sha256"), (("--num-steps", "3"), "eval.num_steps"),
     (("--max-episode-steps", "12"), "env.max_episode_steps")],
)
def test_a_resume_with_other_settings_is_refused(tmp_path, checkpoints, capsys, change, field):
    run_dir = tmp_path / "r"
    assert main(_eval(checkpoints[0], run_dir)) == 0
    before = (run_dir / "episodes" / FILE).read_bytes()
    capsys.readouterr()
    args = _eval(checkpoints[1], run_dir) if change == "checkpoint" else [*_eval(checkpoints[0], run_dir), *change]
    assert main(args) == 2
    line = _one_line(capsys.readouterr().err)
    assert FILE in line and f"different {field} (recorded" in line
    assert "--run-dir" in line and "--redo" in line
    assert (run_dir / "episodes" / FILE).read_bytes() == before  # nothing appended, nothing lost

    # --redo discards the stale episodes and runs them again with the new settings.
    assert main([*args, "--redo"]) == 0
    records = read_jsonl(run_dir / "episodes" / FILE)
    assert sorted(r["seed"] for r in records) == [1_000_000, 1_000_001]
    from dvac.bench.fingerprint import weights_sha256

    used = checkpoints[1] if change == "checkpoint" else checkpoints[0]
    for r in records:
        fp = r["fingerprint"]
        assert fp["weights_sha256"] == weights_sha256(used)
        assert (fp["eval"]["num_steps"], fp["env"]["max_episode_steps"]) == {
            "weights_sha256": (4, 10), "eval.num_steps": (3, 10), "env.max_episode_steps": (4, 12)}[field]


def test_records_without_a_fingerprint_are_not_reused(tmp_path, checkpoints, capsys):
    run_dir = tmp_path / "r"
    assert main(_eval(checkpoints[0], run_dir)) == 0
    path = run_dir / "episodes" / FILE
    old = [{k: v for k, v in json.loads(line).items() if k != "fingerprint"} for line in path.read_text().splitlines()]
    path.write_text("".join(json.dumps(r) + "\n" for r in old))  # as an older dvac wrote them
    capsys.readouterr()
    assert main(_eval(checkpoints[0], run_dir)) == 2
    assert "without a fingerprint" in _one_line(capsys.readouterr().err)


def test_run_unit_refuses_stale_records_itself(tmp_path, checkpoints):
    """The workers check too: a unit run through the Python API never mixes episodes."""
    from dvac.bench.evaluate import WorkUnit, run_unit
    from dvac.bench.fingerprint import StaleEpisodesError
    from dvac.bench.pipeline import prepare_units

    unit = WorkUnit(run_dir=str(tmp_path), checkpoint=str(checkpoints[0]), task="reach-v3", condition="clean",
                    method="fixed-2", seeds=(1_000_000,), env={"max_episode_steps": 8},
                    eval={"num_envs": 1, "num_steps": 4, "tail": 3})
    assert run_unit(unit).episodes_done == 1
    other = WorkUnit(**{**unit.to_dict(), "seeds": (1_000_000, 1_000_001), "checkpoint": str(checkpoints[1])})
    with pytest.raises(StaleEpisodesError, match="different weights_sha256"):
        run_unit(other)
    with pytest.raises(StaleEpisodesError, match="different weights_sha256"):
        prepare_units([other])
    prepare_units([other], redo=True)  # what `dvac bench --redo` and `dvac eval --redo` do before running
    assert not episodes_path(tmp_path, UnitKey("reach-v3", "clean", "fixed-2")).exists()
    assert run_unit(other).episodes_done == 2


def test_check_recorded_names_the_first_differing_field(tmp_path):
    from dvac.bench.fingerprint import StaleEpisodesError, check_recorded
    from dvac.records import EPISODE_FIELDS

    # check_recorded also refuses a record a resume cannot read: these carry every episode field.
    episode = {**dict.fromkeys(EPISODE_FIELDS), "seed": 1_000_000, "success": True, "policy_calls": 1,
               "inference_time_s": 0.01}
    fingerprint = {"weights_sha256": "ab" * 32, "eval": {"num_steps": 10, "tail": 5}}
    check_recorded(tmp_path / "f.jsonl", [{**episode, "fingerprint": fingerprint}], fingerprint)  # equal: no error
    stale = {"weights_sha256": "ab" * 32, "eval": {"num_steps": 6, "tail": 5}}
    with pytest.raises(StaleEpisodesError, match=r"2 episode\(s\) recorded with a different eval\.num_steps "
                                                 r"\(recorded 6, now 10\)"):
        check_recorded(tmp_path / "f.jsonl", [{**episode, "fingerprint": stale}] * 2, fingerprint)


def test_fewer_episodes_than_recorded_reports_exactly_the_planned_seeds(tmp_path, checkpoints, capsys):
    run_dir = tmp_path / "r"
    assert main([*_eval(checkpoints[0], run_dir), "--episodes", "3"]) == 0
    capsys.readouterr()
    assert main([*_eval(checkpoints[0], run_dir), "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "1 recorded episode(s) of seeds this run does not plan were left out" in out
    rows = json.loads((run_dir / "summary.json").read_text())["rows"]
    assert [r["episodes"] for r in rows] == [2]
    assert main(["report", str(run_dir)]) == 0
    md = (run_dir / "report.md").read_text()
    assert "Complete run: all 2 planned episodes finished." in md
    assert "left out" in md  # the report says so, under its loading notes
    summary = json.loads((run_dir / "summary.json").read_text())
    assert [r["episodes"] for r in summary["rows"]] == [2]


def test_units_outside_the_plan_are_left_out(tmp_path, checkpoints, capsys):
    run_dir = tmp_path / "r"
    assert main([*_eval(checkpoints[0], run_dir)]) == 0
    assert main([*_eval(checkpoints[1], run_dir)[:-3], "--methods", "fixed-4", "--no-progress"]) == 0
    rows = json.loads((run_dir / "summary.json").read_text())["rows"]
    assert [r["method"] for r in rows] == ["fixed-4"]  # fixed-2 came from the other checkpoint's run
    assert f"{FILE}: left out (not a unit of this run's plan" in capsys.readouterr().out


def test_a_checkpoint_runs_only_on_its_own_task(tmp_path, checkpoints, capsys):
    args = [a if a != "reach" else "push" for a in _eval(checkpoints[0], tmp_path / "r")]
    assert main(args) == 2
    line = _one_line(capsys.readouterr().err)
    assert "trained on reach-v3, not on task='push-v3'" in line and "--allow-task-mismatch" in line
    assert not (tmp_path / "r").exists()  # refused before anything was written
    assert main([*args, "--allow-task-mismatch"]) == 0
    assert len(read_jsonl(tmp_path / "r" / "episodes" / "push-v3__clean__fixed-2.jsonl")) == 2


def test_a_multi_task_checkpoint_refuses_other_tasks_even_when_allowed(tmp_path, capsys):
    ckpt = make_checkpoint(tmp_path / "mt", tasks=["reach-v3", "push-v3"], num_tasks=2, **TINY)
    args = [a if a != "reach" else "door-open" for a in _eval(ckpt, tmp_path / "r")]
    assert main([*args, "--allow-task-mismatch"]) == 2
    assert "a multi-task checkpoint runs only its own tasks" in _one_line(capsys.readouterr().err)
