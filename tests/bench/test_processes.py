"""Processes and faults: workers die with their parent, one writer per run directory, and a full
disk or a read-only directory is one line with rc 1 and loses nothing."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from dvac.cli import main
from dvac.records import read_jsonl

pytest.importorskip("metaworld")
pytest.importorskip("torch")

from bench.faults import HANG_S, interrupted_run, skip_unless_landed  # noqa: E402
from bench.policies import TINY, make_checkpoint  # noqa: E402 - needs torch

EPISODES = 8


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy", tasks=["reach-v3"], **TINY)


def _args(checkpoint: Path, run_dir: Path, *, episodes: int = EPISODES, workers: int = 2) -> list[str]:
    return ["eval", "--checkpoint", str(checkpoint), "--task", "reach", "--run-dir", str(run_dir),
            "--episodes", str(episodes), "--max-episode-steps", "30", "--num-envs", "2", "--num-steps", "4",
            "--workers", str(workers), "--methods", "fixed-2", "dvac-alpha2-L3", "--no-progress"]


def _marked(marker: str) -> list[int]:
    """Live processes whose environment holds ``marker`` (the CLI and every worker it spawned)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if marker.encode() in (entry / "environ").read_bytes():
                pids.append(int(entry.name))
        except OSError:  # gone, or a zombie
            continue
    return pids


def _recorded(run_dir: Path) -> int:
    return sum(len(read_jsonl(p)) for p in (run_dir / "episodes").glob("*.jsonl")) if (run_dir / "episodes").is_dir() else 0


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs /proc to find the workers")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "sigterm"])
def test_killing_the_parent_kills_its_workers_and_a_rerun_is_exact(checkpoint, tmp_path, sig, capsys):
    marker = f"DVAC_TEST_MARKER={uuid.uuid4().hex}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", marker.split("=")[0]: marker.split("=")[1]}
    workers: list[int] = []

    def start(attempt: int):
        run_dir = tmp_path / f"run{attempt}"
        cmd = [sys.executable, "-m", "dvac.cli", *_args(checkpoint, run_dir)]
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        def kill() -> None:
            workers[:] = [pid for pid in _marked(marker) if pid != proc.pid]
            os.kill(proc.pid, sig)  # the parent only: its workers are not signalled

        return proc, lambda: _recorded(run_dir), kill

    attempt, partial, landed = interrupted_run(start, at_least=2, total=2 * EPISODES)
    run_dir = tmp_path / f"run{attempt}"
    if landed:
        assert len(workers) >= 2, "the 2-worker pool was not running at the kill"
    deadline = time.monotonic() + HANG_S  # the kernel kills them at once; this only bounds a failure
    while time.monotonic() < deadline and _marked(marker):
        time.sleep(0.1)
    assert _marked(marker) == [], "worker processes outlived their parent"

    assert main(_args(checkpoint, run_dir)) == 0  # at once: the dead run left no lock and no writer behind
    for path in sorted((run_dir / "episodes").glob("*.jsonl")):
        seeds = [r["seed"] for r in read_jsonl(path)]
        assert sorted(seeds) == list(range(1_000_000, 1_000_000 + EPISODES)), path.name  # each exactly once
    rows = json.loads((run_dir / "summary.json").read_text())["rows"]
    assert sorted(r["method"] for r in rows) == ["dvac-alpha2-L3", "fixed-2"]
    assert all(r["episodes"] == EPISODES for r in rows)
    skip_unless_landed(landed, f"kill of the parent ({partial} of {2 * EPISODES} episodes at the kill)")


def test_a_second_process_in_the_same_run_dir_is_refused(checkpoint, tmp_path, capsys):
    from dvac.rundir import lock_run_dir

    run_dir = tmp_path / "run"
    with lock_run_dir(run_dir):  # another dvac holds it (flock: per open file, so this process counts too)
        assert main(_args(checkpoint, run_dir, episodes=1, workers=1)) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and "is in use by another dvac process" in err[0] and f"pid {os.getpid()}" in err[0]
        assert not (run_dir / "run.json").exists() and not (run_dir / "episodes").exists()
    assert main(_args(checkpoint, run_dir, episodes=1, workers=1)) == 0  # released: the next run goes ahead


def _fail_jsonl_fsync(monkeypatch, after: int) -> None:
    """os.fsync raises ENOSPC (a full disk) for episode files once ``after`` episodes were written."""
    real = os.fsync
    calls = {"n": 0}

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(".jsonl"):
            calls["n"] += 1
            if calls["n"] > after:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


@pytest.mark.parametrize("fault", ["disk-full", "read-only"])
def test_a_failed_write_is_one_line_rc_1_and_loses_nothing(checkpoint, tmp_path, capsys, monkeypatch, fault):
    run_dir = tmp_path / "run"
    args = _args(checkpoint, run_dir, episodes=3, workers=1)
    if fault == "disk-full":
        if not Path("/proc/self/fd").is_dir():
            pytest.skip("needs /proc/self/fd to tell episode files from others")
        _fail_jsonl_fsync(monkeypatch, after=2)
    else:
        if os.geteuid() == 0:
            pytest.skip("root ignores permission bits; the disk-full case covers root")
        assert main([*args[:-4], "--methods", "fixed-2", "--no-progress", "--episodes", "2"]) == 0
        (run_dir / "episodes").chmod(0o555)
        for path in (run_dir / "episodes").iterdir():
            path.chmod(0o444)
    capsys.readouterr()
    try:
        assert main(args) == 1
    finally:
        if fault == "read-only":
            (run_dir / "episodes").chmod(0o755)
            for path in (run_dir / "episodes").iterdir():
                path.chmod(0o644)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    reason = "No space left on device" if fault == "disk-full" else "Permission denied"
    assert reason in err[0] and ".jsonl" in err[0] and str(run_dir / "episodes") in err[0]
    assert "run the same command again to resume" in err[0]
    kept = {p.name: read_jsonl(p) for p in (run_dir / "episodes").glob("*.jsonl")}
    assert sum(len(v) for v in kept.values()) >= 2  # what was written before the fault is on disk
    monkeypatch.undo()
    assert main(args) == 0  # space freed / permissions fixed: the run resumes
    for path in (run_dir / "episodes").glob("*.jsonl"):
        assert sorted(r["seed"] for r in read_jsonl(path)) == [1_000_000, 1_000_001, 1_000_002], path.name


def _full_disk(unit: int) -> int:
    """A work unit whose write fails as on a full disk (module level: a spawned worker imports it)."""
    if unit == 1:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/runs/x/episodes/e.jsonl")
    return unit


@pytest.mark.slow
def test_a_worker_s_os_error_reaches_the_caller_as_it_is():
    """With several workers too, a full disk is reported as the OSError it is (the CLI makes it one line)."""
    from dvac.bench.runner import LocalProcessRunner

    finished = []
    with pytest.raises(OSError) as caught:
        for unit, result in LocalProcessRunner(2).run(_full_disk, [0, 1, 2]):
            finished.append((unit, result))
    assert caught.value.errno == errno.ENOSPC and caught.value.filename == "/runs/x/episodes/e.jsonl"
    assert sorted(finished) == [(0, 0), (2, 2)]  # the other units finished first
