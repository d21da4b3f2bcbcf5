"""Pluggable runners of work units: local processes by default, any engine that can map a function.

A runner takes a picklable function and a list of plain-data units and yields results as units finish.
The evaluation code never knows which runner runs it, so a distributed engine (Ray, in a later issue)
plugs in by implementing the same one-method interface.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Protocol, TypeVar

__all__ = ["Runner", "SerialRunner", "LocalProcessRunner", "make_runner"]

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


def _init_worker(threads: int) -> None:
    # Several workers on few cores: one BLAS/torch thread each avoids oversubscription.
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["MKL_NUM_THREADS"] = str(threads)
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # pragma: no cover - torch is a bench dependency
        pass


class LocalProcessRunner:
    """Runs units in a pool of local worker processes (spawned, so no state leaks between runs).

    A worker that dies (a crashed simulator, kill -9) fails its unit only: the error is raised after the
    other units finish, and since results are appended episode by episode, re-running resumes it.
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
        with ProcessPoolExecutor(
            max_workers=min(self.num_workers, len(units)), mp_context=context,
            initializer=_init_worker, initargs=(self.threads_per_worker,),
        ) as pool:
            pending: dict[Future, Any] = {pool.submit(fn, u): u for u in units}
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    unit = pending.pop(fut)
                    try:
                        yield unit, fut.result()
                    except Exception as err:  # noqa: BLE001 - collected and re-raised below
                        errors.append((unit, err))
        if errors:
            unit, err = errors[0]
            raise RuntimeError(f"{len(errors)} work unit(s) failed; first: {unit!r}: {err!r}. "
                               "Run the same command again to resume.") from err


def make_runner(workers: int) -> Runner:
    """``workers`` <= 1: in-process; otherwise a local process pool of that size."""
    if not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be an integer >= 0, got workers={workers!r}")
    return SerialRunner() if workers <= 1 else LocalProcessRunner(workers)
