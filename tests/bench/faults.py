"""Fault injection that waits for events, not for time: a run is killed once K episodes are on disk.

A loaded machine makes every phase of a run slower by an unknown factor, so no test here sleeps for a
fixed time or kills at a deadline. The one deadline left, :data:`HANG_S`, only turns a hang into a failure.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable

import pytest

HANG_S = 600.0
"""A run that records nothing for this long hangs (minutes more than any run here takes, loaded or not)."""

ATTEMPTS = 3
"""Fresh runs tried before a test says that its kill never landed mid-run (the run was always faster)."""


def kill_after(proc: subprocess.Popen, recorded: Callable[[], int], at_least: int, kill: Callable[[], None]) -> int:
    """Kill ``proc`` (with ``kill()``) as soon as ``recorded()`` >= ``at_least``; returns ``recorded()`` after.

    If the process ends first, nothing is killed and what it recorded is returned (the caller compares it
    with the total: a run that finished was not interrupted). A process that neither records ``at_least``
    episodes nor ends within :data:`HANG_S` is killed and the test fails.
    """
    deadline = time.monotonic() + HANG_S
    while recorded() < at_least and proc.poll() is None:
        if time.monotonic() > deadline:
            kill()
            proc.wait()
            pytest.fail(f"fewer than {at_least} episodes recorded in {HANG_S:.0f} s: the run hangs")
        time.sleep(0.02)
    if proc.poll() is None:
        kill()
    try:
        proc.wait(timeout=HANG_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"the process was still running {HANG_S:.0f} s after the kill")
    return recorded()


def interrupted_run(start: Callable[[int], tuple[subprocess.Popen, Callable[[], int], Callable[[], None]]],
                    at_least: int, total: int) -> tuple[int, int, bool]:
    """Start a run (``start(attempt)`` -> process, episode counter, kill) and kill it after ``at_least`` episodes.

    Returns ``(attempt, episodes recorded, landed)``; ``landed`` is whether the kill came mid-run
    (``at_least`` <= recorded < ``total``). A run that finished before the kill is tried again in a fresh
    place (``start`` gets the attempt number), up to :data:`ATTEMPTS` times; the caller checks its claim
    on the last run either way, and then skips (with the reason) if the fault never landed.
    """
    for attempt in range(ATTEMPTS):
        proc, recorded, kill = start(attempt)
        partial = kill_after(proc, recorded, at_least, kill)
        if partial < at_least:
            pytest.fail(f"the run ended with {partial} episodes recorded (rc {proc.returncode}), "
                        f"before the {at_least} the kill waits for")
        if partial < total:
            return attempt, partial, True
    return attempt, partial, False


def skip_unless_landed(landed: bool, what: str) -> None:
    """After the claim was checked on an uninterrupted run: say so instead of passing as if tested."""
    if not landed:
        pytest.skip(f"{what}: the run finished before the kill {ATTEMPTS} times (checked anyway, but "
                    "the interruption itself was never injected)")
