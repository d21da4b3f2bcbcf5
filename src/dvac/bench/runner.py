"""Pluggable runners of work units: local processes by default, any engine that can map a function.

A runner takes a picklable function and a list of plain-data units and yields results as units finish.
The evaluation code never knows which runner runs it, so a distributed engine plugs in by implementing
the same one-method interface (:class:`~dvac.bench.ray_runner.RayRunner`).

A runner may also run a :class:`JobGraph` (``run_graph``): jobs of several functions with dependencies,
each started when a worker is free and everything it needs has finished, the ready job of the lowest
rank first. ``dvac bench`` uses it to evaluate a case as soon as its policy is trained, while the other
policies still train.

This module sits above :mod:`dvac.bench.ray_runner`: :func:`make_runner` knows both kinds, and the Ray
runner never imports this module (what both need, :mod:`dvac.bench.processes`, sits below them).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

from dvac._validate import require_int

from .processes import die_with_parent, set_worker_threads, worker_context

__all__ = ["Runner", "SerialRunner", "LocalProcessRunner", "Job", "JobGraph", "simulate", "RUNNERS", "make_runner"]

U = TypeVar("U")
R = TypeVar("R")


class Runner(Protocol):
    """Runs ``fn(unit)`` for every unit, yielding ``(unit, result)`` pairs in completion order."""

    def run(self, fn: Callable[[U], R], units: Sequence[U]) -> Iterator[tuple[U, R]]:  # pragma: no cover
        ...


@dataclass(eq=False)
class Job:
    """One job of a :class:`JobGraph`: ``fn(item)`` once the jobs it ``needs`` have finished."""

    name: str
    """For messages and timings (a unit's key, a checkpoint's name)."""
    fn: Callable[[Any], Any]
    """Picklable function run on a worker."""
    item: Any
    """Its argument (plain data)."""
    needs: tuple[Job, ...] = ()
    """Jobs that must finish (successfully) before this one may start."""
    rank: int = 0
    """Among ready jobs the lowest rank starts first; equal ranks in the order the jobs were added."""
    check: Callable[[], None] | None = None
    """Run in this process when the job is about to start; an exception refuses the job (it never runs)
    and is raised as it is at the end (e.g. a unit's stale episodes, which need its checkpoint)."""
    start_s: float | None = None
    """Seconds since the graph's first job started, when this one started (None: not started)."""
    end_s: float | None = None
    """Seconds since the graph's first job started, when this one ended (finished or failed)."""
    state: str = field(default="waiting")
    """``waiting``, ``running``, ``done``, ``failed``, ``refused`` (its check raised) or ``skipped`` (a job
    it needs did not finish)."""


class JobGraph:
    """Jobs with dependencies, handed to workers by :meth:`take` (a runner's ``run_graph`` drives it).

    :meth:`take` returns the ready job of the lowest (rank, order added) and marks it running, or None when
    no job is ready now (some may become ready when running ones finish). The runner reports each ended job
    with :meth:`finish` or :meth:`fail`; a job that needs a failed one is skipped. Nothing here depends on
    the order in which jobs finish: which job starts next depends only on which have finished.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.jobs: list[Job] = []
        self.errors: list[tuple[Job, BaseException]] = []
        """Failed and refused jobs with their exceptions, in the order they ended."""
        self.clock = clock
        """Where start and end times come from (:func:`simulate` sets its simulated clock)."""
        self._t0: float | None = None

    def add(self, name: str, fn: Callable[[Any], Any], item: Any, *, needs: Sequence[Job] = (), rank: int = 0,
            check: Callable[[], None] | None = None) -> Job:
        """Add a job (after every job it needs) and return it."""
        for need in needs:
            if not any(need is job for job in self.jobs):
                raise ValueError(f"job {name!r} needs {getattr(need, 'name', need)!r}, which is not in this graph "
                                 "(add the jobs it needs first)")
        job = Job(name=name, fn=fn, item=item, needs=tuple(needs), rank=rank, check=check)
        self.jobs.append(job)
        return job

    def _now(self) -> float:
        if self._t0 is None:
            self._t0 = self.clock()
        return self.clock() - self._t0

    def take(self) -> Job | None:
        """The next job to start (now marked running), or None when none is ready now."""
        while True:
            ready = [job for job in self.jobs
                     if job.state == "waiting" and all(need.state == "done" for need in job.needs)]
            if not ready:
                return None
            job = min(ready, key=lambda j: j.rank)  # min keeps the first of equal ranks: the order added
            if job.check is not None:
                try:
                    job.check()
                except Exception as err:  # noqa: BLE001 - raised at the end, after the other jobs
                    job.state, job.start_s = "refused", self._now()
                    job.end_s = job.start_s
                    self.errors.append((job, err))
                    self._skip_dependents()
                    continue
            job.state, job.start_s = "running", self._now()
            return job

    def finish(self, job: Job) -> None:
        """``job`` ended and returned its result: the jobs that need it may become ready."""
        job.state, job.end_s = "done", self._now()

    def fail(self, job: Job, err: BaseException) -> None:
        """``job`` raised ``err``: every job that needs it (directly or not) is skipped."""
        job.state, job.end_s = "failed", self._now()
        self.errors.append((job, err))
        self._skip_dependents()

    def _skip_dependents(self) -> None:
        changed = True
        while changed:
            changed = False
            for job in self.jobs:
                if job.state == "waiting" and any(n.state in ("failed", "refused", "skipped") for n in job.needs):
                    job.state, changed = "skipped", True

    def raise_failures(self) -> None:
        """After the run: nothing if every job finished; else the first refusal as it is (a job's check
        raised: e.g. stale episodes), else the first OSError of a job as it is (disk full, permission
        denied), else one RuntimeError naming the first failed job, the count and the skipped jobs."""
        if not self.errors:
            return
        refused = next((err for job, err in self.errors if job.state == "refused"), None)
        if refused is not None:
            raise refused
        disk = next((err for _, err in self.errors if isinstance(err, OSError)), None)
        if disk is not None:
            raise disk
        job, err = self.errors[0]
        skipped = [j.name for j in self.jobs if j.state == "skipped"]
        not_run = (f" {len(skipped)} job(s) that need a failed one did not run (first: {skipped[0]})."
                   if skipped else "")
        raise RuntimeError(f"{len(self.errors)} work unit(s) failed; first: {job.name}: {err}.{not_run} "
                           "Run the same command again to resume.") from err


def simulate(graph: JobGraph, workers: int, duration: Callable[[Job], float]) -> float:
    """Play ``graph`` on ``workers`` simulated workers, running no job: each job takes ``duration(job)``
    seconds, and a free worker takes :meth:`JobGraph.take`'s choice, as ``run_graph`` does. Returns the
    makespan; each job's ``start_s`` / ``end_s`` are the simulated times. For comparing schedules on
    measured durations (``benchmarks/schedule_sim.py``); a job's check still runs when it is taken.
    """
    import heapq

    workers = require_int("workers", workers, low=1)
    if any(job.state != "waiting" for job in graph.jobs):
        raise ValueError("simulate needs a graph whose jobs have not started")
    now = [0.0]
    graph.clock, graph._t0 = (lambda: now[0]), None
    ending: list[tuple[float, int, Job]] = []
    order = 0
    while True:
        while len(ending) < workers and (job := graph.take()) is not None:
            seconds = float(duration(job))
            if not seconds >= 0.0:
                raise ValueError(f"duration of job {job.name!r} must be >= 0 seconds, got {seconds!r}")
            heapq.heappush(ending, (now[0] + seconds, order, job))
            order += 1
        if not ending:
            return now[0]
        now[0], _, job = heapq.heappop(ending)
        graph.finish(job)


class SerialRunner:
    """Runs units one after another in this process (tests, debugging, a single core)."""

    def run(self, fn: Callable[[U], R], units: Sequence[U]) -> Iterator[tuple[U, R]]:
        for unit in units:
            yield unit, fn(unit)

    def run_graph(self, graph: JobGraph) -> Iterator[tuple[Job, Any]]:
        """Run ``graph``'s jobs one at a time in :meth:`JobGraph.take`'s order; yields ``(job, result)``."""
        while (job := graph.take()) is not None:
            try:
                result = job.fn(job.item)
            except Exception as err:  # noqa: BLE001 - collected and raised at the end
                graph.fail(job, err)
                continue
            graph.finish(job)
            yield job, result
        graph.raise_failures()


def _init_worker(threads: int, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        die_with_parent(parent_pid)
    set_worker_threads(threads)


class LocalProcessRunner:
    """Runs units in a pool of local worker processes (forked from a clean fork server, or spawned, so no state
    leaks between runs; :func:`~dvac.bench.processes.worker_context`).

    A unit that raises fails alone: the other units run, then the error is raised. A worker that dies (a
    crashed simulator, kill -9) breaks the pool: the units running then fail, no other starts, and the
    error is raised once they have ended; since results are appended episode by episode, re-running
    resumes.
    Workers die with this process (see :func:`~dvac.bench.processes.die_with_parent`), and an exception here (Ctrl-C, a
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
        graph = JobGraph()
        for unit in units:  # independent jobs: they start in the given order
            graph.add(str(getattr(unit, "key", unit)), fn, unit)
        for job, result in self.run_graph(graph):
            yield job.item, result

    def run_graph(self, graph: JobGraph) -> Iterator[tuple[Job, Any]]:
        """Run ``graph``'s jobs on the pool; yields ``(job, result)`` as jobs finish.

        At most ``num_workers`` jobs are handed to the pool at a time, so each starts on a free worker at
        once and the next is :meth:`JobGraph.take`'s choice when a worker frees (a pool's own queue would
        start them in the order submitted, before their dependencies or a better-ranked job were known).
        """
        size = min(self.num_workers, len(graph.jobs))
        if size == 0:
            return
        pool = ProcessPoolExecutor(
            max_workers=size, mp_context=worker_context(),
            initializer=_init_worker, initargs=(self.threads_per_worker, os.getpid()),
        )
        try:
            running: dict[Future, Job] = {}
            broken = False  # a worker died: the pool fails what it runs and takes nothing more
            while True:
                while not broken and len(running) < size and (job := graph.take()) is not None:
                    try:
                        running[pool.submit(job.fn, job.item)] = job
                    except BrokenProcessPool as err:
                        graph.fail(job, err)
                        broken = True
                if not running:
                    break
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    job = running.pop(fut)
                    try:
                        result = fut.result()
                    except Exception as err:  # noqa: BLE001 - collected and raised at the end
                        graph.fail(job, err)
                        broken = broken or isinstance(err, BrokenProcessPool)
                        continue
                    graph.finish(job)
                    yield job, result
        except BaseException:
            _kill_workers(pool)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        graph.raise_failures()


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
