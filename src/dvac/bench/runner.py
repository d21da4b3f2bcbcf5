"""Pluggable runners of work units: local processes by default, any engine that can map a function.

A runner takes a picklable function and a list of plain-data units and yields results as units finish.
The evaluation code never knows which runner runs it, so a distributed engine plugs in by implementing
the same one-method interface (:class:`~dvac.bench.ray_runner.RayRunner`).

This module sits above :mod:`dvac.bench.ray_runner`: :func:`make_runner` knows both kinds, and the Ray
runner never imports this module (what both need, :mod:`dvac.bench.processes`, sits below them).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Protocol, TypeVar

from .processes import set_worker_threads

__all__ = ["Runner", "SerialRunner", "LocalProcessRunner", "RUNNERS", "make_runner"]

U = TypeVar("U")
R = TypeVar("R")


class Runner(Protocol):
    """Runs ``fn(unit)`` for every unit, yielding ``(unit, result)`` pairs in completion order."""

    def run(self, fn: Callable[[U], R], units: Sequence[U]) -> Iterator[tuple[U, R]]:  # pragma: no cover
        ...


class SerialRunner:
    """Runs units one after another in this process (tests, debugging, a single core)."""

    def run(self, fn: Callable[[U], R], units: Sequence[U]) -> Iterator[tuple[U, R]]:
        for unit in units:
            yield unit, fn(unit)


PARENT_POLL_S = 1.0
"""How often a worker checks that its parent is alive (the fallback where PR_SET_PDEATHSIG is missing)."""


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker process exit when the process that started it dies, however it dies.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, so the kernel kills the worker the moment its parent
    exits (``kill -9`` included). Everywhere: a daemon thread that exits the worker once it has been
    re-parented (its parent pid changed), within :data:`PARENT_POLL_S`. Either way a worker never goes
    on writing into a run directory whose lock its dead parent no longer holds.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the watcher below remains
            pass
    if os.getppid() != parent_pid:  # the parent died before the death signal was armed
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="dvac-parent-watch", daemon=True).start()


def _init_worker(threads: int, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    set_worker_threads(threads)


class LocalProcessRunner:
    """Runs units in a pool of local worker processes (spawned, so no state leaks between runs).

    A worker that dies (a crashed simulator, kill -9) fails its unit only: the error is raised after the
    other units finish, and since results are appended episode by episode, re-running resumes it.
    Workers die with this process (see :func:`_die_with_parent`), and an exception here (Ctrl-C, a
    SIGTERM turned into one) kills them before it propagates. An OSError of a unit (disk full, permission
    denied) is raised as it is, so that the caller can report the file and the reason.
    """

    def __init__(self, num_workers: int | None = None, threads_per_worker: int = 1) -> None:
        if num_workers is None:
            num_workers = max(1, os.cpu_count() or 1)
        if not isinstance(num_workers, int) or num_workers < 1:
            raise ValueError(f"num_workers must be an integer >= 1, got num_workers={num_workers!r}")
        self.num_workers = num_workers
        self.threads_per_worker = threads_per_worker

    def run(self, fn: Callable[[U], R], units: Sequence[U]) -> Iterator[tuple[U, R]]:
        if not units:
            return
        context = multiprocessing.get_context("spawn")
        errors: list[tuple[Any, BaseException]] = []
        pool = ProcessPoolExecutor(
            max_workers=min(self.num_workers, len(units)), mp_context=context,
            initializer=_init_worker, initargs=(self.threads_per_worker, os.getpid()),
        )
        try:
            pending: dict[Future, Any] = {pool.submit(fn, u): u for u in units}
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    unit = pending.pop(fut)
                    try:
                        result = fut.result()
                    except Exception as err:  # noqa: BLE001 - collected and re-raised below
                        errors.append((unit, err))
                        continue
                    yield unit, result
        except BaseException:
            _kill_workers(pool)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        if errors:
            unit, err = errors[0]
            disk = next((e for _, e in errors if isinstance(e, OSError)), None)
            if disk is not None:
                raise disk
            raise RuntimeError(f"{len(errors)} work unit(s) failed; first: {getattr(unit, 'key', unit)}: {err}. "
                               "Run the same command again to resume.") from err


def _kill_workers(pool: ProcessPoolExecutor) -> None:
    """SIGKILL every worker process of ``pool`` and reap them (an interrupted run leaves none behind)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for process in processes:
        if process.is_alive():
            process.kill()
    for process in processes:
        process.join(timeout=5)


RUNNERS = ("local", "ray")
"""Runner kinds of :func:`make_runner` (and of ``dvac bench/eval --runner``)."""


def make_runner(workers: int, kind: str = "local", *, ray_address: str | None = None) -> Runner:
    """``kind="local"``: in-process for ``workers`` <= 1, else a local process pool of that size.

    ``kind="ray"``: a :class:`~dvac.bench.ray_runner.RayRunner`; without ``ray_address`` it starts a local
    Ray instance of ``workers`` CPUs (shut down at the end), with one (``auto``, ``HOST:PORT``) it joins it.
    """
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 0:
        raise ValueError(f"workers must be an integer >= 0, got workers={workers!r}")
    if kind not in RUNNERS:
        raise ValueError(f"runner must be one of {RUNNERS}, got runner={kind!r}")
    if kind == "ray":
        from .ray_runner import RayRunner

        return RayRunner(max(1, workers), address=ray_address)
    if ray_address is not None:
        raise ValueError(f"ray_address needs runner='ray', got runner={kind!r}, ray_address={ray_address!r}")
    return SerialRunner() if workers <= 1 else LocalProcessRunner(workers)
