"""The command line at the default model size (1.03M parameters): the same eval twice gives byte-identical
episode files, and an eval killed with SIGKILL mid-run resumes to exactly the uninterrupted run.

"Exactly": every record, outcome and trace (each V(k), tau) bitwise, none lost or counted twice, the same
summary; only the wall-clock fields (``inference_time_s``, ``sim_time_s``) differ.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dvac.cli import main
from dvac.records import read_jsonl

pytest.importorskip("metaworld")
pytest.importorskip("torch")

from bench.faults import interrupted_run, skip_unless_landed  # noqa: E402
from bench.policies import lines_by_seed, make_checkpoint, strip_wall_clock  # noqa: E402 - needs torch

EPISODES = 4
METHODS = ("fixed-3", "dvac-tau0.0005")  # a fixed horizon, and a rule whose chunk lengths vary per call


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """Default-size policy with random weights (a fresh one's velocity is 0: every trace would be trivial)."""
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy", seed=0, tasks=["reach-v3"])


def _eval_cmd(checkpoint: Path, run_dir: Path) -> list[str]:
    return ["eval", "--checkpoint", str(checkpoint), "--task", "reach", "--run-dir", str(run_dir),
            "--episodes", str(EPISODES), "--max-episode-steps", "24", "--num-envs", "3", "--num-steps", "10",
            "--workers", "2", "--methods", *METHODS, "--no-progress"]


@pytest.fixture(scope="module")
def reference(checkpoint, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    assert main(_eval_cmd(checkpoint, run_dir)) == 0
    return run_dir


def _recorded(run_dir: Path) -> int:
    return sum(len(read_jsonl(p)) for p in run_dir.glob("episodes/*.jsonl"))


@pytest.mark.slow
def test_the_same_command_twice_gives_byte_identical_episode_files(checkpoint, reference, tmp_path):
    assert main(_eval_cmd(checkpoint, tmp_path / "again")) == 0
    names = sorted(p.name for p in (reference / "episodes").glob("*.jsonl"))
    assert names == sorted(p.name for p in (tmp_path / "again" / "episodes").glob("*.jsonl")) and len(names) == 2
    for name in names:  # same command, same process layout: even the order of the lines is the same
        again = strip_wall_clock((tmp_path / "again" / "episodes" / name).read_bytes())
        assert again == strip_wall_clock((reference / "episodes" / name).read_bytes()), name


@pytest.mark.slow
def test_kill_minus_nine_then_resume_equals_uninterrupted(checkpoint, reference, tmp_path):
    def start(attempt: int):
        run_dir = tmp_path / f"interrupted{attempt}"
        cmd = [sys.executable, "-m", "dvac.cli", *_eval_cmd(checkpoint, run_dir)]
        proc = subprocess.Popen(cmd, env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # the CLI and its worker processes, without warning
        return proc, lambda: _recorded(run_dir), lambda: os.killpg(proc.pid, signal.SIGKILL)

    attempt, partial, landed = interrupted_run(start, at_least=2, total=2 * EPISODES)
    interrupted = tmp_path / f"interrupted{attempt}"

    assert main(_eval_cmd(checkpoint, interrupted)) == 0
    for path in sorted((reference / "episodes").glob("*.jsonl")):
        got, want = lines_by_seed(interrupted / "episodes" / path.name), lines_by_seed(path)
        assert len(read_jsonl(interrupted / "episodes" / path.name)) == EPISODES  # none lost, none twice
        assert got == want, path.name  # outcomes and traces bitwise equal
    summary_a = json.loads((interrupted / "summary.json").read_text())["rows"]
    summary_b = json.loads((reference / "summary.json").read_text())["rows"]
    strip = lambda rows: [{k: v for k, v in r.items() if "time" not in k} for r in rows]  # noqa: E731
    assert strip(summary_a) == strip(summary_b)  # same seeds and config, same summary
    skip_unless_landed(landed, f"resume after kill -9 ({partial} of {2 * EPISODES} episodes at the kill)")
