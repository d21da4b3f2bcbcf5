"""The command line end to end on tiny budgets (the smoke preset), and its errors."""

from __future__ import annotations

import json
import struct

import pytest

from dvac.cli import main

pytest.importorskip("metaworld")


def _png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    assert main(["bench", "--preset", "smoke", "--run-dir", str(run_dir), "--no-progress"]) == 0
    return run_dir


@pytest.mark.slow
def test_smoke_bench_end_to_end(smoke_run, capsys):
    summary = json.loads((smoke_run / "summary.json").read_text())
    methods = {r["method"] for r in summary["rows"]}
    assert methods == {"fixed-4", "fixed-16", "dvac-tau0.01", "dvac-alpha2"}
    for row in summary["rows"]:
        assert row["episodes"] == 3 and 0.0 <= row["success_rate"] <= 1.0
        assert row["success_ci95"][0] <= row["success_rate"] <= row["success_ci95"][1]
    fixed4 = next(r for r in summary["rows"] if r["method"] == "fixed-4")
    assert fixed4["exec_len_mean"] == 4.0
    assert {p["dvac_method"] for p in summary["paired"]} >= {"dvac-alpha2"}
    manifest = json.loads((smoke_run / "run.json").read_text())
    assert manifest["status"] == "complete" and manifest["policy_latency_s"] > 0
    html = (smoke_run / "report.html").read_text()
    md = (smoke_run / "report.md").read_text()
    figures = sorted((smoke_run / "figures").glob("*.png"))
    assert figures
    for fig in figures:
        assert fig.stat().st_size > 1000 and _png_size(fig) == (1000, 550)
        assert fig.name in md
    assert html.count("data:image/png;base64,") == len(figures)


@pytest.mark.slow
def test_bench_rerun_reuses_every_stage(smoke_run, capsys):
    before = {p: p.stat().st_mtime_ns for p in (smoke_run / "episodes").glob("*.jsonl")}
    ckpt = next((smoke_run / "checkpoints").iterdir()) / "model.safetensors"
    ckpt_time = ckpt.stat().st_mtime_ns
    assert main(["bench", "--preset", "smoke", "--run-dir", str(smoke_run), "--no-progress"]) == 0
    assert ckpt.stat().st_mtime_ns == ckpt_time
    assert {p: p.stat().st_mtime_ns for p in before} == before  # no episode re-run or appended
    assert "reused" in capsys.readouterr().err


@pytest.mark.slow
def test_analyze_and_report_commands(smoke_run):
    assert main(["analyze", str(smoke_run)]) == 0
    analysis = json.loads((smoke_run / "analysis.json").read_text())
    assert analysis
    assert main(["report", str(smoke_run), "--latency", "0.05"]) == 0


@pytest.mark.slow
def test_eval_command_and_its_errors(smoke_run, tmp_path, capsys):
    ckpt = next((smoke_run / "checkpoints").iterdir())
    out = tmp_path / "eval"
    args = ["eval", "--checkpoint", str(ckpt), "--task", "button-press-topdown", "--run-dir", str(out),
            "--episodes", "2", "--max-episode-steps", "30", "--num-envs", "2", "--workers", "1", "--num-steps", "6"]
    assert main([*args, "--methods", "fixed-8", "dvac-alpha2"]) == 0
    assert len((out / "episodes" / "button-press-topdown-v3__clean__fixed-8.jsonl").read_text().splitlines()) == 2
    capsys.readouterr()
    assert main([*args, "--methods", "fixed-32"]) == 2
    err = capsys.readouterr().err
    assert "fixed-32" in err and "chunk size H=16" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["collect", "peg-insrt-side", "--episodes", "1", "--out", "{tmp}/d"], "did you mean 'peg-insert-side-v3'"),
        (["bench", "--preset", "huge", "--run-dir", "{tmp}/r"], "preset='huge'"),
        (["eval", "--checkpoint", "{tmp}/missing", "--task", "reach", "--run-dir", "{tmp}/r"], "not found"),
        (["eval", "--checkpoint", "{tmp}", "--task", "reach", "--methods", "dvac-gamma1", "--run-dir", "{tmp}/r"],
         "unknown method 'dvac-gamma1'"),
        (["report", "{tmp}/nothing"], "nothing"),
    ],
)
def test_bad_input_exits_non_zero(tmp_path, capsys, argv, message):
    (tmp_path / "config.json").write_text("{}")
    code = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert code != 0
    assert message in err


def test_unwritable_run_dir(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")  # works as root too, unlike permission bits
    assert main(["bench", "--preset", "smoke", "--run-dir", str(blocker / "run")]) == 2
    assert "is not writable" in capsys.readouterr().err


def test_help_documents_flags(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--preset", "--run-dir", "--workers", "--episodes", "--redo"):
        assert flag in out
    assert "quick" in out
