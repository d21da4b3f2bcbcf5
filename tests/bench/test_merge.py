"""Bench runs made in slices and merged (dvac.bench.merge, dvac merge-runs): the merge is the run the slices add up to."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dvac.bench.merge import merge_runs
from dvac.bench.presets import get_preset
from dvac.cli import main
from dvac.records import read_jsonl
from dvac.rundir import EPISODES_DIR, PlannedUnit, UnitKey, lock_run_dir, read_plan, write_plan

WALL_CLOCK = ("inference_time_s", "sim_time_s")
REDUCED = ["--preset", "smoke", "--no-progress", "--episodes", "1", "--demos", "2", "--train-steps", "15",
           "--workers", "1", "--methods", "fixed-4"]
"""The reduced smoke budgets of conftest's ``reduced_smoke_bench`` (its one task: button-press-topdown)."""


def _episodes(run_dir: Path) -> dict[str, list[dict]]:
    """Every episode file's records without their wall-clock fields."""
    return {p.name: [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in read_jsonl(p)]
            for p in sorted((run_dir / EPISODES_DIR).glob("*.jsonl"))}


@pytest.fixture(scope="module")
def slices(reduced_smoke_bench, tmp_path_factory):
    """The reduced smoke run (button-press-topdown) as one slice, reach as another, and the run of both."""
    root = tmp_path_factory.mktemp("slices")
    reach, joint = root / "reach", root / "joint"
    assert main(["bench", *REDUCED, "--tasks", "reach", "--run-dir", str(reach)]) == 0
    assert main(["bench", *REDUCED, "--tasks", "button-press-topdown", "reach", "--run-dir", str(joint)]) == 0
    return reduced_smoke_bench, reach, joint


def test_the_merge_of_two_slices_is_the_run_of_both(slices, tmp_path):
    first, second, joint = slices
    merged = tmp_path / "merged"
    assert main(["merge-runs", str(merged), str(first), str(second)]) == 0
    a, b = read_plan(merged), read_plan(joint)
    assert a.config == b.config and a.units == b.units and a.preset == b.preset
    assert [s["cases"] for s in a.document["merged_from"]] == [[["button-press-topdown-v3", "clean"]],
                                                                [["reach-v3", "clean"]]]
    assert _episodes(merged) == _episodes(joint) and len(_episodes(merged)) == 2
    for name in ("button-press-topdown-v3-s0", "reach-v3-s0"):
        assert (merged / "checkpoints" / name / "model.safetensors").read_bytes() == \
               (joint / "checkpoints" / name / "model.safetensors").read_bytes()
    rows = {side: [{k: r[k] for k in ("task", "method", "episodes", "success_rate", "replans_mean")}
                   for r in json.loads((path / "summary.json").read_text())["rows"]]
            for side, path in (("merged", merged), ("joint", joint))}
    assert rows["merged"] == rows["joint"] and len(rows["merged"]) == 2
    assert (merged / "report.md").is_file()
    # The merged run resumes like the run of both: the same bench command finds nothing left to do.
    before = {p: p.read_bytes() for p in (merged / EPISODES_DIR).glob("*.jsonl")}
    assert main(["bench", *REDUCED, "--tasks", "button-press-topdown", "reach", "--run-dir", str(merged)]) == 0
    assert {p: p.read_bytes() for p in (merged / EPISODES_DIR).glob("*.jsonl")} == before


def _plan(run_dir: Path, tasks=("reach",), status="complete", versions=None, **overrides) -> Path:
    """A run.json as `dvac bench --preset smoke --tasks ...` writes it (no episodes: the checks come first)."""
    preset = get_preset("smoke").with_cases(tasks)
    config = {**preset.to_dict(), **overrides}
    units = [PlannedUnit(UnitKey(task, condition, "fixed-4"), (0,)) for task, condition in preset.cases]
    versions = {"dvac": "1", "metaworld": "3", "mujoco": "3", "torch": "2", "numpy": "2", "platform": "x",
                **(versions or {})}
    write_plan(run_dir, kind="bench", preset="smoke", config=config, versions=versions, units=units,
               control_period_s=0.0125, status=status)
    return run_dir


@pytest.mark.parametrize(("second", "message"), [
    (dict(tasks=("reach",)), "case (reach-v3, clean) is in two sources"),
    (dict(tasks=("push",), episodes=7), "differ in their recipe's episodes: episodes=3"),
    (dict(tasks=("push",), status="running"), "is not finished (status='running')"),
    (dict(tasks=("push",), versions={"torch": "9"}), "different torch versions: '2'"),
    (dict(tasks=("push",), multitask=True), "multi-task policy"),
    (dict(tasks=("reach",), cases=[["reach-v3", "actuation_noise"]], demo_seeds=[["reach-v3", 7000]]),
     "reach-v3's demonstrations were collected from seed"),
])
def test_slices_that_are_not_one_run_are_refused(tmp_path, second, message):
    a = _plan(tmp_path / "a")
    b = _plan(tmp_path / "b", **second)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        merge_runs([a, b], tmp_path / "out")
    assert not (tmp_path / "out").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


def test_settings_that_change_no_episode_may_differ(tmp_path):
    a = _plan(tmp_path / "a")
    b = _plan(tmp_path / "b", tasks=("push",), workers=4, num_envs=8, versions={"platform": "another machine"})
    out = merge_runs([a, b], tmp_path / "out")
    plan = read_plan(out)
    assert plan.config["cases"] == [["reach-v3", "clean"], ["push-v3", "clean"]]
    assert plan.config["workers"] == 1 and [u.key.task for u in plan.units] == ["reach-v3", "push-v3"]
    assert plan.document["merged_from"][1]["versions"]["platform"] == "another machine"


def test_bad_arguments_are_refused(tmp_path):
    a, b = _plan(tmp_path / "a"), _plan(tmp_path / "b", tasks=("push",))
    with pytest.raises(ValueError, match="at least two runs"):
        merge_runs([a], tmp_path / "out")
    with pytest.raises(ValueError, match="distinct"):
        merge_runs([a, tmp_path / "a" / "."], tmp_path / "out")
    (tmp_path / "taken").mkdir()
    with pytest.raises(ValueError, match="out='.*taken' exists"):
        merge_runs([a, b], tmp_path / "taken")
    with pytest.raises(FileNotFoundError):
        merge_runs([a, tmp_path / "nowhere"], tmp_path / "out")
    with lock_run_dir(b), pytest.raises(Exception, match="lock|already|another process"):
        merge_runs([a, b], tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "taken"]  # no half-written merge left


def test_the_cli_exits_2_naming_the_difference(tmp_path):
    a, b = _plan(tmp_path / "a"), _plan(tmp_path / "b", tasks=("push",), episodes=7)
    proc = subprocess.run([sys.executable, "-m", "dvac.cli", "merge-runs", str(tmp_path / "out"), str(a), str(b)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "dvac merge-runs: error:" in proc.stderr and "episodes" in proc.stderr


LABEL = ["--episodes", "1", "--method", "oracle-label-h16-c8", "--workers", "1"]
"""A short labelling oracle: the merge's mechanics are under test, not the labels' quality."""


@pytest.mark.slow
def test_labelling_runs_of_two_slices_merge_into_the_labelling_of_both(slices, tmp_path, capsys):
    import numpy as np

    from dvac.bench.decisions import load_decisions

    first, second, joint = slices
    labels = {name: tmp_path / f"label-{name}" for name in ("first", "second", "joint", "short")}
    assert main(["label", str(first), "--out", str(labels["first"]), *LABEL]) == 0
    assert main(["label", str(second), "--out", str(labels["second"]), *LABEL]) == 0
    assert main(["label", str(joint), "--out", str(labels["joint"]), *LABEL]) == 0
    merged = tmp_path / "merged"
    assert main(["merge-runs", str(merged), str(labels["first"]), str(labels["second"])]) == 0
    assert f"dvac fit-gate {merged}" in capsys.readouterr().out
    a, b = load_decisions(merged), load_decisions(labels["joint"])
    assert sorted(set(a.task.tolist())) == ["button-press-topdown-v3", "reach-v3"]
    for name in ("task", "seed", "step", "n_exec", "candidates", "features", "reward"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    plan = read_plan(merged)
    assert plan.document["status"] == "complete"
    assert [u["checkpoint"] for u in plan.config["units"]] == [
        str(first / "checkpoints" / "button-press-topdown-v3-s0"), str(second / "checkpoints" / "reach-v3-s0")]
    # Refused: a case labelled twice, other layouts, a bench run among labelling runs.
    assert main(["merge-runs", str(tmp_path / "x"), str(labels["first"]), str(labels["joint"])]) == 2
    assert "labelled in two sources" in capsys.readouterr().err
    assert main(["label", str(second), "--out", str(labels["short"]), *LABEL, "--seed-offset", "1"]) == 0
    assert main(["merge-runs", str(tmp_path / "x"), str(labels["first"]), str(labels["short"])]) == 2
    assert "labelling units differ in seeds" in capsys.readouterr().err
    for sources in ((labels["first"], second), (second, labels["first"])):  # either order
        assert main(["merge-runs", str(tmp_path / "x"), *map(str, sources)]) == 2
        assert "all be `dvac label` runs or all `dvac bench` runs" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
