"""Process plumbing shared by the runners: how worker processes start and die, their thread counts, and a
watchdog for a Ray instance.

The lowest of the runner modules: it imports only the standard library (torch lazily), so that both
:mod:`dvac.bench.runner` and :mod:`dvac.bench.ray_runner` use it without importing each other, and so
that this file runs as a script (the watchdog process) without importing dvac.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["set_worker_threads", "InstanceWatchdog", "marked_processes", "worker_context", "die_with_parent",
           "WORKER_PRELOAD", "PARENT_POLL_S"]

WORKER_PRELOAD = ("numpy", "torch", "mujoco", "metaworld", "dvac.bench.evaluate", "dvac.bench.envs.metaworld_env")
"""Modules the fork server imports once, so that each worker forked from it starts with them loaded (a spawned
worker spent ~4 s of CPU importing them, every time)."""

PARENT_POLL_S = 1.0
"""How often a worker checks that the process that started it is alive (besides the kernel's death signal)."""


def worker_context() -> Any:
    """The multiprocessing context of the benchmark's worker processes.

    Where the platform has it, a fork server with :data:`WORKER_PRELOAD` imported: each worker is a fork of
    that clean, single-threaded server process (no run state, no thread pool: what a spawned worker starts
    from, minus the imports), so a pool starts in a fraction of a second instead of ~4 CPU seconds per
    worker. Elsewhere: spawn. The server is started with the driver's environment and ``sys.path`` on the
    first pool and serves the driver's later pools; it exits when the driver does (and with it, through
    :func:`die_with_parent`, every worker).
    """
    import multiprocessing

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(WORKER_PRELOAD))
    return context


def die_with_parent(driver_pid: int) -> None:
    """Make this worker process exit when the process that started it dies, however it dies.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, so the kernel kills the worker the moment its parent exits
    (``kill -9`` included): the driver itself, or the fork server (:func:`worker_context`), which exits when
    the driver does. Everywhere: a daemon thread that exits the worker, within :data:`PARENT_POLL_S`, once its
    parent has changed (it was re-parented) or ``driver_pid`` is gone. Either way a worker never goes on
    writing into a run directory whose lock its dead driver no longer holds.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the watcher below remains
            pass
    starter = os.getppid()

    def orphaned() -> bool:
        if os.getppid() != starter:
            return True
        try:
            os.kill(driver_pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:  # alive, another user's (a reused pid): the parent check above decides
            return False
        return False

    if orphaned():  # the driver died before the death signal was armed
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if orphaned():
                os._exit(1)

    threading.Thread(target=watch, name="dvac-parent-watch", daemon=True).start()


def set_worker_threads(threads: int) -> None:
    """One BLAS/torch thread count for a worker process (several workers on few cores: 1 avoids oversubscription)."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["MKL_NUM_THREADS"] = str(threads)
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # pragma: no cover - torch is a bench dependency
        pass


def marked_processes(marker: str) -> list[int]:
    """PIDs of live processes whose environment has the entry ``marker`` (``"NAME=value"``), from /proc.

    Empty where there is no /proc (the watchdog then has nothing to go by). A process's environment in
    /proc is the one it was started with, which is what its children inherit.
    """
    entry = marker.encode()
    pids = []
    proc = Path("/proc")
    if not proc.is_dir():
        return pids
    for path in proc.iterdir():
        if not path.name.isdigit():
            continue
        try:
            if entry in (path / "environ").read_bytes().split(b"\0"):
                pids.append(int(path.name))
        except OSError:  # gone, a zombie, or another user's
            continue
    return pids


def _process_table() -> dict[int, tuple[int, int]]:
    """``pid -> (parent pid, start time in clock ticks)`` of every live process, from /proc."""
    table = {}
    for path in Path("/proc").iterdir() if Path("/proc").is_dir() else ():
        if not path.name.isdigit():
            continue
        try:
            fields = (path / "stat").read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if fields and fields[0] != "Z":  # a zombie is dead already
            table[int(path.name)] = (int(fields[1]), int(fields[19]))
    return table


def _family(marker: str, table: dict[int, tuple[int, int]]) -> dict[int, int]:
    """``pid -> start time`` of the marked processes and all their descendants in ``table``.

    The descendants matter: Ray's agents rewrite their command line over their environment (setproctitle),
    so they no longer show the marker they inherited, but they are children of the marked raylet.
    """
    family = {pid for pid in marked_processes(marker) if pid in table}
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    todo = list(family)
    while todo:
        for child in children.get(todo.pop(), ()):
            if child not in family:
                family.add(child)
                todo.append(child)
    return {pid: table[pid][1] for pid in family}


WATCH_POLL_S = 1.0
"""How often the watchdog notes the instance's processes while its owner lives."""

REAP_ROUNDS = 50
"""How many times the watchdog looks again for processes left (0.1 s apart) before it gives up."""


def _reap(marker: str, known: dict[int, int]) -> None:
    """SIGKILL ``known`` processes (``pid -> start time``, so a reused pid is spared) and any marked one."""
    for _ in range(REAP_ROUNDS):
        table = _process_table()
        known.update(_family(marker, table))
        alive = [pid for pid, started in known.items()
                 if pid != os.getpid() and pid in table and table[pid][1] == started]
        if not alive:
            return
        for pid in alive:
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        time.sleep(0.1)


class InstanceWatchdog:
    """Kills the processes of a Ray instance this process started, once this process is gone, however.

    Ray's head processes (GCS, raylet) die with the driver that started them, but the agents and workers
    the raylet started outlive a ``kill -9`` of the driver by a minute or more. The watchdog is a separate
    process (its own session, so a signal to the driver's process group spares it) that reads a pipe from
    this process: end of file comes when this process closes it (:meth:`close`) or dies. Meanwhile it notes,
    every :data:`WATCH_POLL_S`, the processes whose environment carries this instance's marker (which
    every process of the instance inherits when it is started inside :meth:`marking`) and their
    descendants; at the end it kills them all. Linux (/proc) only; elsewhere ``ray stop`` cleans up after
    a killed driver.
    """

    ENV = "DVAC_RAY_INSTANCE"

    def __init__(self) -> None:
        self.marker = f"{self.ENV}={uuid.uuid4().hex}"
        env = {k: v for k, v in os.environ.items() if k != self.ENV}
        self._proc = subprocess.Popen(
            [sys.executable, "-I", str(Path(__file__).resolve()), self.marker],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=env, start_new_session=True,
        )

    @contextmanager
    def marking(self) -> Iterator[None]:
        """Processes started in this block (and everything they start later) carry the marker."""
        name, value = self.marker.split("=", 1)
        previous = os.environ.get(name)
        os.environ[name] = value
        try:
            yield
        finally:
            if previous is None:
                del os.environ[name]
            else:
                os.environ[name] = previous

    def close(self, timeout_s: float = 30.0) -> None:
        """Let the watchdog kill what is left of the instance now and exit."""
        if self._proc.stdin is not None and not self._proc.stdin.closed:
            self._proc.stdin.close()
        try:
            self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:  # pragma: no cover - it only reads /proc and sends signals
            self._proc.kill()


def _watch(marker: str) -> None:
    """The watchdog process: note the instance's processes until the pipe from its owner ends, then kill them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C meant for the driver must not skip the cleanup
    known: dict[int, int] = {}
    stdin = sys.stdin.fileno()
    while True:
        ready, _, _ = select.select([stdin], [], [], WATCH_POLL_S)
        if ready and not os.read(stdin, 4096):
            break  # end of file: the owner closed the pipe or died
        table = _process_table()
        known = {pid: started for pid, started in known.items() if table.get(pid, (0, -1))[1] == started}
        known.update(_family(marker, table))
    _reap(marker, known)


if __name__ == "__main__":
    _watch(sys.argv[1])
