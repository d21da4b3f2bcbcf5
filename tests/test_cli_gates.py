"""A learned gate run by name from `dvac eval` and `dvac bench`: found with --gates DIR by content, copied into
RUN_DIR/gates, carried to worker processes (local and Ray) as a document, resumed without --gates; refused when
missing or ambiguous before any work."""

from __future__ import annotations

import json
import re

import pytest

from dvac.cli import main
from execution.gate_models import colliding_gates, plausible_gate

pytest.importorskip("metaworld")
pytest.importorskip("torch")


def _one_line(text: str) -> str:
    return re.sub(r"\s+", " ", text)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from bench.policies import TINY, make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy", tasks=["reach-v3"], **TINY)


@pytest.fixture(scope="module")
def gate_dir(tmp_path_factory):
    """A directory as `dvac fit-gate --out` leaves it, holding one hand-built artifact."""
    directory = tmp_path_factory.mktemp("gates")
    (directory / "gate.json").write_text(json.dumps(plausible_gate().to_document()))
    return directory


def _eval_args(checkpoint, run_dir, *extra):
    return ["eval", "--checkpoint", str(checkpoint), "--task", "reach", "--run-dir", str(run_dir),
            "--max-episode-steps", "24", "--num-envs", "2", "--num-steps", "4", "--no-progress", *extra]


def _records(run_dir, method):
    path = run_dir / "episodes" / f"reach-v3__clean__{method}.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.mark.slow
def test_eval_runs_a_gate_by_name_on_two_workers_and_resumes_without_gates(tiny_checkpoint, gate_dir, tmp_path,
                                                                           capsys):
    model = plausible_gate()
    gate = model.method_name(0.5)
    run_dir = tmp_path / "run"
    assert main(_eval_args(tiny_checkpoint, run_dir, "--episodes", "2", "--workers", "2",
                           "--methods", "fixed-4", gate, "--gates", str(gate_dir))) == 0
    records = _records(run_dir, gate)
    assert len(records) == 2 and len(_records(run_dir, "fixed-4")) == 2
    for rec in records:  # the strategy, and so the fingerprint, holds the whole artifact
        assert rec["strategy"]["artifact_sha256"] == model.sha256 and rec["strategy"]["artifact"] == model.to_document()
        assert rec["fingerprint"]["strategy"]["artifact_sha256"] == model.sha256
        assert set(rec["exec_lengths"][:-1]) <= {4, 8}  # the gate's two arms (the last chunk is cut by the end)
    copy = run_dir / "gates" / f"{model.sha256}.json"
    assert json.loads(copy.read_text()) == model.to_document()
    assert json.loads((run_dir / "run.json").read_text())["config"]["gate_dirs"] == [str(gate_dir)]
    first = (run_dir / "episodes" / f"reach-v3__clean__{gate}.jsonl").read_bytes()
    # Resumed without --gates: the artifact comes from RUN_DIR/gates, the recorded episodes are reused.
    capsys.readouterr()
    assert main(_eval_args(tiny_checkpoint, run_dir, "--episodes", "3", "--workers", "1",
                           "--methods", "fixed-4", gate)) == 0
    again = (run_dir / "episodes" / f"reach-v3__clean__{gate}.jsonl").read_bytes()
    assert again.startswith(first) and len(_records(run_dir, gate)) == 3
    assert gate in capsys.readouterr().out


@pytest.mark.slow
def test_a_missing_or_ambiguous_artifact_is_refused_before_any_work(tiny_checkpoint, gate_dir, tmp_path, capsys):
    run_dir = tmp_path / "run"
    missing = "gate-0badc0de-c0.5"
    assert main(_eval_args(tiny_checkpoint, run_dir, "--episodes", "1", "--methods", "fixed-4", missing,
                           "--gates", str(gate_dir))) == 2
    line = _one_line(capsys.readouterr().err)
    assert "dvac eval: error:" in line and missing in line and str(gate_dir) in line
    assert str(run_dir / "gates") in line
    x, y = colliding_gates()
    for name, model in (("one", x), ("two", y)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "gate.json").write_text(json.dumps(model.to_document()))
    assert main(_eval_args(tiny_checkpoint, run_dir, "--episodes", "1", "--methods", x.method_name(0.5),
                           "--gates", str(tmp_path / "one"), "--gates", str(tmp_path / "two"))) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(tmp_path / "one" / "gate.json") in line and str(tmp_path / "two" / "gate.json") in line
    assert main(["bench", "--preset", "smoke", "--run-dir", str(run_dir), "--no-progress",
                 "--methods", "fixed-4", missing]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "dvac bench: error:" in line and missing in line and str(run_dir / "gates") in line
    assert not run_dir.exists()  # nothing written, nothing started


@pytest.mark.slow
def test_a_changed_artifact_is_another_method_with_another_fingerprint(tiny_checkpoint, tmp_path) -> None:
    from dvac.bench.evaluate import unit_fingerprint
    from dvac.bench.pipeline import plan_eval

    prints = {}
    for coef in (-1.0, -1.25):
        model = plausible_gate(coef_step=coef)
        directory = tmp_path / f"gates{coef}"
        directory.mkdir()
        (directory / "gate.json").write_text(json.dumps(model.to_document()))
        units, _ = plan_eval(tmp_path / "run", tiny_checkpoint, "reach", methods=[model.method_name(0.5)], episodes=1,
                             max_episode_steps=10, num_envs=1, num_steps=4, workers=1, gate_dirs=[directory])
        assert units[0].gate == model.to_document()
        prints[model.method_name(0.5)] = unit_fingerprint(units[0])
    (a, fa), (b, fb) = prints.items()
    assert a != b and fa["strategy"] != fb["strategy"] and fa != fb


@pytest.mark.slow
def test_bench_runs_a_gate_by_name(gate_dir, tmp_path) -> None:
    """In-process (the worker processes are the eval test's): the preset's --gates, RUN_DIR/gates, the summary."""
    model = plausible_gate()
    gate = model.method_name(0.3)
    run_dir = tmp_path / "run"
    assert main(["bench", "--preset", "smoke", "--run-dir", str(run_dir), "--no-progress", "--episodes", "1",
                 "--demos", "2", "--train-steps", "15", "--workers", "1", "--methods", "fixed-4", gate,
                 "--gates", str(gate_dir)]) == 0
    records = [json.loads(line) for line in next((run_dir / "episodes").glob(f"*__{gate}.jsonl")).read_text().splitlines()]
    assert len(records) == 1 and records[0]["strategy"]["artifact_sha256"] == model.sha256
    assert (run_dir / "gates" / f"{model.sha256}.json").is_file()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert {r["method"] for r in summary["rows"]} == {"fixed-4", gate}
    assert json.loads((run_dir / "run.json").read_text())["config"]["gate_dirs"] == [str(gate_dir)]


@pytest.mark.slow
def test_ray_tasks_build_the_gate_from_the_carried_document(tiny_checkpoint, gate_dir, tmp_path) -> None:
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'dvac[ray]')")
    model = plausible_gate()
    gate = model.method_name(0.7)
    run_dir = tmp_path / "run"
    assert main(_eval_args(tiny_checkpoint, run_dir, "--episodes", "2", "--workers", "2", "--runner", "ray",
                           "--methods", gate, "--gates", str(gate_dir))) == 0
    records = _records(run_dir, gate)
    assert len(records) == 2 and {r["strategy"]["artifact_sha256"] for r in records} == {model.sha256}
