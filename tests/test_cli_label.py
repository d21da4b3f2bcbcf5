"""dvac label: a bench run's own policies and settings, oracle-labelled on training layouts, on worker processes;
resumable; refused for what is not a bench run, a task it lacks, or a method that is no labelling oracle."""

from __future__ import annotations

import json

import pytest

from dvac.bench.decisions import LABEL_SEED_BASE, load_decisions
from dvac.bench.envs import EVAL_SEED_BASE
from dvac.cli import main
from dvac.execution.features import FEATURE_NAMES

pytest.importorskip("metaworld")
pytest.importorskip("torch")

METHOD = "oracle-label-h16-c8"
"""A short look-ahead: the labelling's mechanics, not its quality, are under test."""


@pytest.fixture(scope="module")
def bench_run(reduced_smoke_bench):
    """The reduced smoke bench run (tests/conftest.py; test_cli.py reads it too): labelling only reads it."""
    return reduced_smoke_bench


def _units(run_dir):
    return json.loads((run_dir / "run.json").read_text())["config"]["units"]


@pytest.mark.slow
def test_label_uses_the_bench_runs_policy_and_settings_on_training_layouts(bench_run, tmp_path, capsys):
    out = tmp_path / "label"
    assert main(["label", str(bench_run), "--out", str(out), "--episodes", "2", "--method", METHOD,
                 "--workers", "2"]) == 0
    assert f"dvac fit-gate {out}" in capsys.readouterr().out
    bench_units = json.loads((bench_run / "run.json").read_text())["config"]
    (unit,) = _units(out)
    assert unit["checkpoint"] == str(bench_run / "checkpoints" / "button-press-topdown-v3-s0")
    assert unit["seeds"] == [LABEL_SEED_BASE, LABEL_SEED_BASE + 1] and max(unit["seeds"]) < EVAL_SEED_BASE
    assert unit["env"] == {"max_episode_steps": bench_units["max_episode_steps"]}
    assert (unit["eval"]["num_envs"], unit["eval"]["num_steps"]) == (bench_units["num_envs"], bench_units["num_steps"])
    manifest = json.loads((out / "run.json").read_text())
    source = manifest["config"]["source"]
    assert source["bench_dir"] == str(bench_run) and source["method"] == METHOD
    assert manifest["status"] == "complete" and manifest["wall_time_s"] > 0
    decisions = load_decisions(out)
    assert decisions.features.shape[1] == len(FEATURE_NAMES) and decisions.features.shape[0] >= 2
    assert set(decisions.task.tolist()) == {"button-press-topdown-v3"}
    episodes = out / "episodes" / f"button-press-topdown-v3__clean__{METHOD}.jsonl"
    before = episodes.read_bytes()
    assert main(["label", str(bench_run), "--out", str(out), "--episodes", "2", "--method", METHOD,
                 "--workers", "1"]) == 0  # resumed: both layouts are done, nothing is run or appended
    assert episodes.read_bytes() == before


@pytest.mark.slow
def test_label_refuses_what_it_cannot_label(bench_run, tmp_path, capsys):
    out = tmp_path / "label"
    assert main(["label", str(bench_run), "--out", str(out), "--method", "oracle-hindsight"]) == 2
    assert "oracle-label method" in capsys.readouterr().err
    assert main(["label", str(bench_run), "--out", str(out), "--tasks", "reach"]) == 2
    assert "tasks must name tasks of the bench run" in capsys.readouterr().err
    assert main(["label", str(out), "--out", str(tmp_path / "x")]) != 0
    assert not (out / "run.json").exists()


@pytest.mark.slow
def test_label_tasks_of_a_run_with_several_tasks_demonstration_seeds(bench_run, tmp_path):
    # A merged run lists each of its tasks' demonstration seeds; labelling some of its tasks keeps theirs.
    run = tmp_path / "merged"
    run.mkdir()
    (run / "checkpoints").symlink_to(bench_run / "checkpoints")
    manifest = json.loads((bench_run / "run.json").read_text())
    (task, condition), = manifest["config"]["cases"]
    manifest["config"]["cases"] = [[task, condition], ["reach-v3", condition]]
    manifest["config"]["demo_seeds"] = [[task, 7000], ["reach-v3", 1000]]
    (run / "run.json").write_text(json.dumps(manifest))
    out = tmp_path / "label"
    assert main(["label", str(run), "--out", str(out), "--episodes", "1", "--method", METHOD,
                 "--tasks", task, "--workers", "1"]) == 0
    (unit,) = _units(out)
    assert unit["task"] == task and unit["checkpoint"] == str(run / "checkpoints" / f"{task}-s0")
    assert set(load_decisions(out).task.tolist()) == {task}
