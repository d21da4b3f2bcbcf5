"""The command line end to end on tiny budgets (the smoke preset), and its errors."""

from __future__ import annotations

import json
import struct

import pytest

from dvac.bench.presets import SMOKE_PEERS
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
    assert methods == {"fixed-4", "fixed-16", "dvac-tau0.01", "dvac-alpha2", *SMOKE_PEERS}
    for row in summary["rows"]:
        expected = 1 if row["method"].startswith("oracle-hindsight") else 3  # the -k1 oracle runs one seed
        assert row["episodes"] == expected and 0.0 <= row["success_rate"] <= 1.0
        assert row["success_ci95"][0] <= row["success_rate"] <= row["success_ci95"][1]
    fixed4 = next(r for r in summary["rows"] if r["method"] == "fixed-4")
    assert fixed4["exec_len_mean"] == 4.0
    assert {p["dvac_method"] for p in summary["paired"]} >= {"dvac-alpha2"}
    manifest = json.loads((smoke_run / "run.json").read_text())
    assert manifest["status"] == "complete" and manifest["policy_latency_s"] > 0 and manifest["kind"] == "bench"
    # the plan is what runs: the -k1 oracle plans the one seed it runs, so a fresh run is complete
    oracle = next(u for u in manifest["expected_units"] if u["method"].startswith("oracle-hindsight"))
    assert len(oracle["seeds"]) == 1
    stages = manifest["stage_s"]  # this invocation's wall time per stage (benchmarks/bench_wall.py reads them)
    assert all(stages[s] >= 0 for s in ("data", "train", "eval")) and stages["workers"] == 1
    assert sum(stages[s] for s in ("data", "train", "eval")) <= manifest["wall_time_s"]
    html = (smoke_run / "report.html").read_text()
    md = (smoke_run / "report.md").read_text()
    planned = sum(len(u["seeds"]) for u in manifest["expected_units"])
    assert f"Complete run: all {planned} planned episodes finished." in md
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
def test_analyze_and_report_commands(smoke_run, capsys):
    assert main(["analyze", str(smoke_run)]) == 0
    analysis = json.loads((smoke_run / "analysis.json").read_text())
    assert analysis
    capsys.readouterr()
    assert main(["report", str(smoke_run), "--latency", "0.05"]) == 0
    out = capsys.readouterr().out
    assert str(smoke_run / "report.html") in out and str(smoke_run / "report.md") in out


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
    # A rejected command changes nothing of the finished run: every check runs before the plan is written.
    plan = (out / "run.json").read_bytes()
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "config.json").write_bytes((ckpt / "config.json").read_bytes())
    (corrupt / "model.safetensors").write_bytes((ckpt / "model.safetensors").read_bytes()[:100])
    corrupt_args = [a if a != str(ckpt) else str(corrupt) for a in args]
    for argv, message in (([*args, "--methods", "fixed-8", "--latency-steps", "20"], "latency must be <= H/2=8"),
                          ([*args, "--methods", "dvac-alpha2-L20"], "tail L=20 needs 2 <= L <= num_steps=6"),
                          ([*args, "--methods", "fixed-5", "--latency-steps", "20"], "fixed-5 (latency"),
                          ([*corrupt_args, "--methods", "fixed-8"], "corrupt checkpoint weights")):
        assert main(argv) == 2
        assert message in _one_line(capsys.readouterr().err)
        assert (out / "run.json").read_bytes() == plan
    # ... and a directory of another kind of run is refused, not mixed into
    bench_plan = (smoke_run / "run.json").read_bytes()
    assert main([*args[:5], "--run-dir", str(smoke_run), *args[7:], "--methods", "fixed-8"]) == 2
    assert "holds a bench run" in _one_line(capsys.readouterr().err)
    assert (smoke_run / "run.json").read_bytes() == bench_plan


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


# ---------------------------------------------------------------------------------------------------------
# CLI messages: real flag names, arguments checked before any work, one-line errors, honest help.
# ---------------------------------------------------------------------------------------------------------


@pytest.fixture()
def helptext(capsys):
    """``dvac ARGV --help`` as one line of text (rich's box characters and line breaks collapsed)."""
    import re

    def text(argv):
        with pytest.raises(SystemExit):
            main([*argv, "--help"])
        return re.sub(r"[\s\u2502]+", " ", capsys.readouterr().out)

    return text


def _one_line(err: str) -> str:
    """The error: one line (the "[dvac] ..." progress log lines before it aside)."""
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("[dvac] ")]
    assert len(lines) == 1, err
    return lines[0]


def test_help_shows_the_choices_and_no_placeholder_defaults(helptext):
    from dvac.bench.envs import CONDITIONS
    from dvac.bench.presets import PRESETS
    from dvac.bench.train import TRAIN_PRESETS
    from dvac.cli import TRAIN_PRESET_NAMES

    bench = helptext(["bench"])
    assert "--preset {" + ",".join(PRESETS) + "}" in bench.replace(", ", ",")  # a long choice list wraps
    assert "--progress, --no-progress" in bench and "--no-no-progress" not in bench
    assert "(default: runs/PRESET)" in bench and "runs/PRESET). (default: None)" not in bench
    for flag in ("--run-dir", "--workers", "--episodes"):
        assert f"{flag} {{None}}|" not in bench, flag
    evaluation = helptext(["eval"])
    assert "--condition {" + ",".join(CONDITIONS) + "}" in evaluation
    assert "--task TASK" in evaluation and "peg-insert-side" in evaluation and "--task STR" not in evaluation
    assert "--methods METHOD [METHOD ...]" in evaluation and "(default: the quick preset's)" in evaluation
    assert "--redo" in evaluation and "--allow-task-mismatch" in evaluation
    train = helptext(["train"])
    assert tuple(TRAIN_PRESETS) == TRAIN_PRESET_NAMES and "--preset {smoke,default,long}" in train
    assert "--steps {None}|INT" not in train and "--warmup-steps INT" in train
    collect = helptext(["collect"])
    assert "TASK" in collect and "STR" not in collect and "--out {None}|PATH" not in collect


def test_advice_names_the_real_flags(tmp_path, capsys):
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "f").write_text("not a dataset")
    assert main(["collect", "reach", "--episodes", "1", "--out", str(junk)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "pass --overwrite" in line and "overwrite=True" not in line
    run_dir = tmp_path / "run"
    (run_dir / "data" / "button-press-topdown-v3").mkdir(parents=True)
    (run_dir / "data" / "button-press-topdown-v3" / "f").write_text("not a dataset")
    assert main(["bench", "--preset", "smoke", "--run-dir", str(run_dir), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "pass --redo" in line and "overwrite=True" not in line


@pytest.mark.slow
def test_a_short_training_run_scales_its_warmup(tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "ckpt"
    assert main(["collect", "reach", "--episodes", "1", "--out", str(data)]) == 0
    assert main(["train", str(data), "--steps", "5", "--out", str(out)]) == 0  # default preset: warmup 200
    assert json.loads((out / "train_result.json").read_text())["train_config"]["warmup_steps"] == 0
    capsys.readouterr()
    assert main(["train", str(data), "--steps", "5", "--warmup-steps", "9", "--out", str(tmp_path / "c2")]) == 2
    assert "warmup_steps must be <= steps=5, got warmup_steps=9" in _one_line(capsys.readouterr().err)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    pytest.importorskip("torch")
    from bench.policies import TINY, make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy", tasks=["reach-v3"], **TINY)


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--condition", "bogus"], "condition must be one of"),
     (["--methods"], "methods must name at least one strategy"),
     (["--methods", "fixed-2", "dvac-gamma1"], "unknown method 'dvac-gamma1'"),
     (["--max-episode-steps", "501"], "max_episode_steps"),
     (["--num-envs", "0"], "num_envs"),
     (["--workers", "-1"], "workers must be an integer >= 0")],
)
def test_eval_checks_every_argument_before_any_work(tiny_checkpoint, tmp_path, capsys, extra, message):
    run_dir = tmp_path / "run"
    args = ["eval", "--checkpoint", str(tiny_checkpoint), "--task", "reach", "--run-dir", str(run_dir),
            "--episodes", "1", "--max-episode-steps", "10", "--workers", "1", "--methods", "fixed-2", "--no-progress"]
    assert main([*args, *extra]) == 2
    line = _one_line(capsys.readouterr().err)
    assert message in line and "resume" not in line
    assert not run_dir.exists()  # nothing written, nothing started


@pytest.mark.parametrize(("extra", "message"), [
    (["--workers", "-1"], "workers"), (["--episodes", "0"], "episodes"), (["--preset", "huge"], "huge"),
    (["--train-steps", "0"], "train_steps"), (["--demos", "0"], "demos"),
    (["--methods", "fixed-4", "dvac-alpha2-L12"], "dvac-alpha2-L12 (its tail L=12 needs 2 <= L <= num_steps=6)"),
    # a latency says which of the preset's methods it excludes, before any data is collected
    (["--latency-steps", "1"], "3 method(s) cannot run with chunk size H=16, num_steps=6, latency_steps=1: fixed-16"),
    (["--latency-steps", "1"], "oracle-hindsight-h16-k1 (the hindsight oracle does not simulate inference delay"),
])
def test_bench_checks_its_arguments_before_any_work(tmp_path, capsys, extra, message):
    run_dir = tmp_path / "run"
    assert main(["bench", "--preset", "smoke", "--run-dir", str(run_dir), "--no-progress", *extra]) == 2
    assert message in _one_line(capsys.readouterr().err)
    assert not run_dir.exists()


def test_an_unwritable_out_is_one_line_naming_the_directory(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")  # works as root too, unlike permission bits
    assert main(["collect", "reach", "--episodes", "1", "--out", str(blocker / "d")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"output directory '{blocker / 'd'}' is not writable" in line and "is a file, not a directory" in line
    assert "Errno" not in line and ".tmp" not in line
    assert main(["train", str(tmp_path / "no-data"), "--out", str(blocker / "ckpt")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"output directory '{blocker / 'ckpt'}' is not writable" in line


@pytest.mark.slow
def test_stale_bench_episodes_are_refused_and_redo_redoes_them(smoke_run, capsys):
    """Last of the smoke-run tests: --redo redoes every stage, the recorded episodes included."""
    path = smoke_run / "episodes" / "button-press-topdown-v3__clean__fixed-4.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()]
    records[0]["fingerprint"]["eval"]["num_steps"] = 99  # as if an earlier run had used another M
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    capsys.readouterr()
    assert main(["bench", "--preset", "smoke", "--run-dir", str(smoke_run), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "different eval.num_steps (recorded 99, now 6)" in line and "--redo" in line
    assert main(["bench", "--preset", "smoke", "--run-dir", str(smoke_run), "--no-progress", "--redo"]) == 0
    redone = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(redone) == 3 and {r["fingerprint"]["eval"]["num_steps"] for r in redone} == {6}


@pytest.mark.slow
def test_bench_reduced_budgets_are_recorded(reduced_smoke_bench):
    # A reduced run of a preset's structure (`bench --preset smoke --episodes 1 --demos 2 --train-steps 15
    # --methods fixed-4`, tests/conftest.py): --demos and --train-steps reach the recipe recorded in run.json.
    run_dir = reduced_smoke_bench
    config = json.loads((run_dir / "run.json").read_text())["config"]
    assert config["demos_per_task"] == 2 and config["train"]["steps"] == 15 and config["episodes"] == 1
    assert config["train"]["batch_size"] == 32  # the preset's other training overrides are kept
    assert config["train"]["warmup_steps"] == 10  # the preset's (it fits within the 15 steps)
    meta = json.loads(next((run_dir / "data").rglob("meta.json")).read_text())
    assert meta["request"]["num_episodes"] == 2 and meta["counts"]["episodes_kept"] == 2


@pytest.mark.parametrize("command", ["bench", "eval"])
def test_methods_help_names_every_registered_family(helptext, command):
    import re

    from dvac.execution import FAMILIES

    text = helptext([command])
    for family in FAMILIES:
        assert re.sub(r"\s+", " ", family.syntax) in text, family.kind


def test_a_training_recipe_that_cannot_run_is_refused_before_any_work(tmp_path):
    from dvac.bench.pipeline import run_bench
    from dvac.bench.presets import get_preset

    preset = get_preset("smoke").with_overrides(train={"steps": 10, "warmup_steps": 50})
    with pytest.raises(ValueError, match="warmup_steps must be <= steps=10, got warmup_steps=50"):
        run_bench(preset, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()  # not after collecting the demonstrations


def test_the_summary_table_widens_its_method_column_for_a_long_name():
    """A gate's 18-character name keeps the columns aligned; names of 16 or fewer keep today's layout."""
    from dvac.cli import _table

    row = {"task": "push-v3", "condition": "clean", "episodes": 3, "success_rate": 0.5, "success_ci95": [0.1, 0.9],
           "replans_mean": 3.0, "exec_len_mean": 4.0}
    long = _table({"rows": [{**row, "method": "fixed-4"}, {**row, "method": "gate-1a2b3c4d-c0.5"}]}).splitlines()
    assert len({len(line) for line in long}) == 1  # header, rule and both rows equally wide
    assert long[2].index(" 3 ") == long[3].index(" 3 ")
    short = _table({"rows": [{**row, "method": "fixed-4"}]}).splitlines()
    assert short[0].index(" n ") == 24 + 1 + 10 + 1 + 16 + 1 + 2
