"""Worker processes start from a fork server that imported the heavy modules once (a spawned worker spent ~4 s
of CPU importing them), and still die with the driver (tests/bench/test_processes.py kills drivers)."""

from __future__ import annotations

import multiprocessing
import os
import sys

import pytest

from dvac.bench.processes import WORKER_PRELOAD, worker_context
from dvac.bench.runner import LocalProcessRunner


def _loaded_at_start(_: object) -> tuple[list[str], int, int]:
    return [m for m in WORKER_PRELOAD if m in sys.modules], os.getpid(), os.getppid()


@pytest.mark.skipif("forkserver" not in multiprocessing.get_all_start_methods(), reason="no fork server here")
def test_pool_workers_are_forked_with_the_heavy_modules_already_imported():
    assert worker_context().get_start_method() == "forkserver"
    (_, (loaded, pid, ppid)), = list(LocalProcessRunner(1).run(_loaded_at_start, ["unit"]))
    assert loaded == list(WORKER_PRELOAD)  # imported before the job ran: the server's, not the job's
    assert pid != os.getpid() and ppid != os.getpid()  # a fork of the server, not a child of this process
