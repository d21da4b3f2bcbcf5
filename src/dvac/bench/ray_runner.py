"""A Ray runner of work units (``pip install "dvac[ray]"``): one Ray task per unit, records written by the driver.

:class:`RayRunner` implements the :class:`~dvac.bench.runner.Runner` interface. For evaluation units
(``runner.run(run_unit, units)``) it works like this:

1. the driver reads each unit's episode file, refuses stale records (another fingerprint, as
   :func:`~dvac.bench.evaluate.run_unit` does) and removes the seeds already recorded there (a unit with
   nothing left is reported at once and never submitted);
2. each remaining unit becomes one Ray task (``num_cpus`` each), a streaming generator that runs
   :func:`~dvac.bench.evaluate.run_unit` into a scratch run directory on its worker and yields each
   finished episode's record as run_unit made it (opaque dicts: the runner never rebuilds them);
3. the driver appends each record to ``RUN_DIR/episodes/`` as it arrives, with
   :func:`dvac.records.write_episodes` (the same atomic, fsynced appends the local runner's workers
   make), skipping any seed already on disk; the progress bar reads those files, as with the local runner.

So local and Ray runs are interchangeable and resume into the same run directory. A worker that dies
(``kill -9``, a crashed simulator, a lost node) loses nothing: Ray runs its task again (``max_retries``)
and the episodes it had already delivered are not written twice. Ctrl-C (or a killed driver) loses only
the episodes in flight. An application error in a unit is not retried: the other units
finish, then a ``RuntimeError`` names each failed unit and its error. Any other picklable function runs as
one plain Ray task per unit (training jobs, for instance).

:meth:`RayRunner.run_graph` runs a :class:`~dvac.bench.runner.JobGraph` (``dvac bench``: training jobs, and
units that need them) the same way, job by job: units as above, anything else as plain tasks, with no
more in flight than the cluster has CPUs for, so that the graph picks what starts next.

Without an ``address`` the runner starts a local Ray instance of ``num_workers`` CPUs and shuts it down
at the end; if this process dies first (``kill -9``), a watchdog process kills what is left of that
instance (:class:`~dvac.bench.processes.InstanceWatchdog`; Linux, elsewhere ``ray stop`` does it). With
an address (``"auto"``, ``"HOST:PORT"``, ``"ray://..."``) it joins that cluster and leaves it up; an
address where nothing answers fails within seconds (:func:`check_reachable`).
If Ray is already initialised in this process it uses that. On a multi-node cluster the run directory and
the checkpoints must be on a filesystem every node sees (workers read the checkpoint; only the driver
writes results).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import socket
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from dvac._validate import require_int
from dvac.records import read_jsonl, write_episodes

from .evaluate import UnitResult, WorkUnit, run_unit, unit_fingerprint
from .fingerprint import check_recorded
from .processes import InstanceWatchdog, set_worker_threads

__all__ = ["RayRunner", "ray_available", "check_reachable"]

U = TypeVar("U")
R = TypeVar("R")


def ray_available() -> bool:
    """Whether Ray is installed (the ``ray`` extra), without importing it."""
    import importlib.util

    return importlib.util.find_spec("ray") is not None


LOCAL_SYSTEM_CONFIG = {
    "worker_niceness": 0,
    "health_check_period_ms": 5_000,
    "health_check_timeout_ms": 30_000,
    "health_check_failure_threshold": 20,
}
"""Ray settings of a local instance the runner starts, for a machine that other work keeps busy.

Workers at the driver's priority: Ray starts them at niceness 15, so that on a machine of its own they
never slow its raylet; beside other programs at niceness 0 they get about 3 % of a core each (a test
file that takes 4 min took over 20 beside two busy loops), where the local runner's workers get their
share. And the one node is declared dead only after minutes of missed health checks: Ray's defaults
(3 s period, 10 s timeout, 5 misses) suit a cluster, where work moves to another node; here a raylet
starved for a while would be declared dead, with nothing to move the work to."""

CONNECT_TIMEOUT_S = 10.0
"""How long :func:`check_reachable` waits for a cluster's address to accept a connection."""


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Raise a one-line ``RuntimeError`` naming ``address`` when nothing accepts a connection there.

    ``ray.init(address="HOST:PORT")`` with no cluster there retries for minutes (or fails on an unrelated
    authentication message); a TCP connection with a timeout tells in seconds. Only ``[ray://]HOST:PORT``
    is checked; other forms (``"auto"``, ``"local"``) are left to Ray.
    """
    target = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = target.rpartition(":")
    host = host.strip("[]")  # an IPv6 literal, [::1]:6379
    if not sep or not host or not port.isdigit():
        return
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as err:
        why = "timed out" if isinstance(err, TimeoutError) else (err.strerror or str(err) or type(err).__name__)
        raise RuntimeError(
            f"no Ray cluster answers at address {address!r} ({why} within {timeout_s:g} s): start one there "
            "(ray start --head) or give no address to start a local Ray instance"
        ) from None


def _remote_unit(unit: WorkUnit, threads: int) -> Iterator[tuple[str, Any]]:
    """The Ray task of one evaluation unit (a streaming generator): ``run_unit`` into a scratch run dir.

    Yields ``("episode", record)`` as each episode finishes (the record exactly as run_unit wrote it), then
    ``("result", UnitResult)``. The scratch directory is removed in any case.
    """
    import queue
    import threading

    set_worker_threads(threads)
    scratch = Path(tempfile.mkdtemp(prefix="dvac-ray-unit-"))
    out: queue.Queue = queue.Queue()
    done = object()

    def work() -> None:
        try:
            out.put(("result", run_unit(dataclasses.replace(unit, run_dir=str(scratch)),
                                        on_episode=lambda rec: out.put(("episode", rec)))))
        except BaseException as err:  # noqa: BLE001 - re-raised in the task below
            out.put(("error", err))
        finally:
            out.put(done)

    worker = threading.Thread(target=work, name="dvac-unit", daemon=True)
    worker.start()
    try:
        while (item := out.get()) is not done:
            if item[0] == "error":
                raise item[1]
            yield item
    finally:
        worker.join()
        shutil.rmtree(scratch, ignore_errors=True)


def _remote_call(fn: Callable[[Any], Any], unit: Any, threads: int) -> Any:
    """The Ray task of any other function: ``fn(unit)`` with ``threads`` BLAS/torch threads."""
    set_worker_threads(threads)
    return fn(unit)


def _describe(err: BaseException) -> str:
    """The application error inside a Ray error (RayTaskError wraps the unit's own exception)."""
    cause = getattr(err, "cause", None)
    return repr(cause) if cause is not None else f"{type(err).__name__}: {err}"


class RayRunner:
    """Runs work units as Ray tasks (see the module docstring).

    Args:
        num_workers: CPUs of the local Ray instance started when there is no ``address`` (default: all
            cores); ignored when joining a cluster.
        address: None starts (and at the end stops) a local instance; ``"auto"``, ``"HOST:PORT"`` or
            ``"ray://HOST:PORT"`` joins an existing cluster.
        cpus_per_task: ``num_cpus`` of every task (the scheduler runs cluster CPUs / this many at once).
        threads_per_task: BLAS / torch threads inside a task.
        max_retries: how often Ray reruns a task whose worker died (application errors are not retried).
        seeds_per_task: None: one task per unit; otherwise an evaluation unit's remaining seeds are split
            into tasks of at most this many (finer load balancing, less work redone after a failure).
        init_kwargs: extra keyword arguments of ``ray.init`` (e.g. ``include_dashboard=True``).
    """

    def __init__(
        self,
        num_workers: int | None = None,
        *,
        address: str | None = None,
        cpus_per_task: float = 1,
        threads_per_task: int = 1,
        max_retries: int = 3,
        seeds_per_task: int | None = None,
        init_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not ray_available():
            raise RuntimeError('the Ray runner needs Ray: pip install "dvac[ray]"')
        if num_workers is not None:
            num_workers = require_int("num_workers", num_workers, low=1)
        if address is not None and (not isinstance(address, str) or not address):
            raise ValueError(f"address must be None or a non-empty string, got address={address!r}")
        if isinstance(cpus_per_task, bool) or not isinstance(cpus_per_task, int | float) or not cpus_per_task > 0:
            raise ValueError(f"cpus_per_task must be a number > 0, got cpus_per_task={cpus_per_task!r}")
        self.num_workers = num_workers
        self.address = address
        self.cpus_per_task = cpus_per_task
        self.threads_per_task = require_int("threads_per_task", threads_per_task, low=1)
        self.max_retries = require_int("max_retries", max_retries, low=0)
        self.seeds_per_task = (
            None if seeds_per_task is None else require_int("seeds_per_task", seeds_per_task, low=1)
        )
        self.init_kwargs = dict(init_kwargs or {})
        if address is not None and address != "auto":
            check_reachable(address)  # when the runner is made, before a command writes anything

    # -- the Ray session --------------------------------------------------------------------------

    @contextmanager
    def session(self) -> Iterator[Any]:
        """Ray, initialised for the duration of the block (an instance this runner started is shut down)."""
        try:
            import ray
        except ImportError as err:
            raise RuntimeError('the Ray runner needs Ray: pip install "dvac[ray]"') from err
        owned = False
        watchdog: InstanceWatchdog | None = None
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"log_to_driver": False, **self.init_kwargs}
            if self.address is None:
                kwargs.setdefault("num_cpus", self.num_workers or os.cpu_count() or 1)
                kwargs.setdefault("include_dashboard", False)
                kwargs.setdefault("_system_config", dict(LOCAL_SYSTEM_CONFIG))
                watchdog = InstanceWatchdog()  # a kill -9 of this process leaves no Ray process behind
                try:
                    with watchdog.marking():
                        ray.init(**kwargs)
                except BaseException:
                    watchdog.close()
                    raise
            else:
                check_reachable(self.address)
                ray.init(address=self.address, **kwargs)
            owned = True
        try:
            yield ray
        finally:
            if owned:
                try:
                    ray.shutdown()
                finally:
                    if watchdog is not None:
                        watchdog.close()

    # -- the Runner interface ---------------------------------------------------------------------

    def run(self, fn: Callable[[U], R], units: Sequence[U]) -> Iterator[tuple[U, R]]:
        """Run ``fn(unit)`` for every unit as Ray tasks; yields ``(unit, result)`` as units finish."""
        if not units:
            return
        with self.session() as ray:
            if fn is run_unit and all(isinstance(u, WorkUnit) for u in units):
                yield from self._run_work_units(ray, list(units))  # type: ignore[misc]
            else:
                yield from self._run_calls(ray, fn, list(units))

    def _options(self) -> dict[str, Any]:
        return {"num_cpus": self.cpus_per_task, "max_retries": self.max_retries, "retry_exceptions": False}

    def _run_calls(self, ray: Any, fn: Callable[[Any], Any], units: list[Any]) -> Iterator[tuple[Any, Any]]:
        task = ray.remote(_remote_call).options(**self._options())
        pending = {task.remote(fn, u, self.threads_per_task): u for u in units}
        errors: list[tuple[Any, str]] = []
        for ref, unit in self._completed(ray, pending):
            try:
                result = ray.get(ref)
            except Exception as err:  # noqa: BLE001 - collected and raised after the other units
                errors.append((unit, _describe(err)))
                continue
            yield unit, result
        _raise_failures(errors)

    def _run_work_units(self, ray: Any, units: list[WorkUnit]) -> Iterator[tuple[WorkUnit, UnitResult]]:
        task = ray.remote(_remote_unit).options(**self._options())
        recorded: dict[Path, dict[int, dict[str, Any]]] = {}  # episode file -> seed -> record (on disk)
        remaining = [0] * len(units)  # per unit: tasks not yet finished
        stats = [[0, 0, 0.0] for _ in units]  # per unit: new episodes, policy calls, inference seconds
        pending: dict[Any, tuple[int, WorkUnit]] = {}  # ref -> (unit index, the part of it submitted)
        errors: list[tuple[Any, str]] = []
        for i, unit in enumerate(units):
            try:  # what run_unit checks first (stale episodes, a missing checkpoint) fails this unit only
                parts = self._parts(unit, recorded)
            except Exception as err:  # noqa: BLE001 - collected and raised after the other units
                errors.append((unit, repr(err)))
                continue
            if not parts:  # finished by an earlier run: reported, never submitted
                yield unit, self._result(unit, recorded[unit.path], stats[i])
                continue
            for part in parts:
                pending[task.remote(part, self.threads_per_task)] = (i, part)  # a generator of items
                remaining[i] += 1
        failed: set[int] = set()
        for i, part, kind, payload in self._streamed(ray, pending):
            unit = units[i]
            if kind == "episode":
                self._write(unit, part, [payload], recorded)
                continue
            if kind == "error":
                errors.append((part, payload))
                failed.add(i)
            else:
                stats[i][0] += payload.episodes_done
                stats[i][1] += payload.policy_calls
                stats[i][2] += payload.inference_time_s
            remaining[i] -= 1
            if remaining[i] == 0 and i not in failed:
                yield unit, self._result(unit, recorded[unit.path], stats[i])
        _raise_failures(errors)

    def run_graph(self, graph: Any) -> Iterator[tuple[Any, Any]]:
        """Run a :class:`~dvac.bench.runner.JobGraph` as Ray tasks; yields ``(job, result)`` as jobs finish.

        At most as many tasks are in flight as the cluster has CPUs for (``num_cpus`` / ``cpus_per_task``),
        so each starts at once and the next is the graph's choice (:meth:`JobGraph.take`) when one ends; Ray's
        own queue would start them in the order submitted. An evaluation unit (``run_unit`` on a
        :class:`WorkUnit`) runs as in :meth:`run`: its remaining seeds as streaming tasks, the driver
        appending each record; any other job is one plain task. A unit's error fails that job only (the
        jobs that need it are skipped); the failures are raised at the end (:meth:`JobGraph.raise_failures`).
        """
        if not graph.jobs:
            return
        with self.session() as ray:
            slots = max(1, int(float(ray.cluster_resources().get("CPU", 1)) // self.cpus_per_task))
            yield from self._run_graph(ray, graph, slots)
        graph.raise_failures()

    def _run_graph(self, ray: Any, graph: Any, slots: int) -> Iterator[tuple[Any, Any]]:
        unit_task = ray.remote(_remote_unit).options(**self._options())
        call_task = ray.remote(_remote_call).options(**self._options())
        recorded: dict[Path, dict[int, dict[str, Any]]] = {}
        pending: dict[Any, tuple[Any, WorkUnit | None]] = {}  # ref or generator -> (job, the unit part or None)
        parts_left: dict[int, int] = {}  # id(job) -> its unit's tasks not yet finished
        stats: dict[int, list[float]] = {}  # id(job) -> new episodes, policy calls, inference seconds
        try:
            while True:
                while len(pending) < slots and (job := graph.take()) is not None:
                    if job.fn is not run_unit or not isinstance(job.item, WorkUnit):
                        pending[call_task.remote(job.fn, job.item, self.threads_per_task)] = (job, None)
                        continue
                    try:
                        parts = self._parts(job.item, recorded)
                    except Exception as err:  # noqa: BLE001 - this job fails; raised at the end
                        graph.fail(job, err)
                        continue
                    stats[id(job)] = [0, 0, 0.0]
                    if not parts:  # finished by an earlier run
                        graph.finish(job)
                        yield job, self._result(job.item, recorded[job.item.path], stats[id(job)])
                        continue
                    parts_left[id(job)] = len(parts)
                    for part in parts:
                        pending[unit_task.remote(part, self.threads_per_task)] = (job, part)
                if not pending:
                    return
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    job, part = pending[ref]
                    if part is None:  # a plain task ended
                        del pending[ref]
                        try:
                            result = ray.get(ref)
                        except Exception as err:  # noqa: BLE001 - this job fails; raised at the end
                            graph.fail(job, RuntimeError(_describe(err)))
                            continue
                        graph.finish(job)
                        yield job, result
                        continue
                    try:  # a unit's streaming task has an item (or ended)
                        kind, payload = ray.get(next(ref))
                    except StopIteration:
                        del pending[ref]
                        continue
                    except Exception as err:  # noqa: BLE001 - the task failed (after its retries)
                        del pending[ref]
                        if job.state == "running":
                            graph.fail(job, RuntimeError(_describe(err)))
                        continue
                    if kind == "episode":
                        self._write(job.item, part, [payload], recorded)
                        continue
                    stats[id(job)][0] += payload.episodes_done
                    stats[id(job)][1] += payload.policy_calls
                    stats[id(job)][2] += payload.inference_time_s
                    parts_left[id(job)] -= 1
                    if parts_left[id(job)] == 0 and job.state == "running":
                        graph.finish(job)
                        yield job, self._result(job.item, recorded[job.item.path], stats[id(job)])
        finally:
            _cancel(ray, pending)

    # -- helpers ----------------------------------------------------------------------------------

    def _parts(self, unit: WorkUnit, recorded: dict[Path, dict[int, dict[str, Any]]]) -> list[WorkUnit]:
        """The unit's seeds not yet on disk, in parts of at most ``seeds_per_task`` (none: finished).

        Reads the unit's episode file once per run (into ``recorded``) and refuses stale records as
        run_unit would; raises what that check raises (stale episodes, a missing checkpoint).
        """
        path = unit.path
        if path not in recorded:
            records = read_jsonl(path)
            check_recorded(path, records, unit_fingerprint(unit))
            recorded[path] = {int(r["seed"]): r for r in records}
        todo = [s for s in unit.seeds if s not in recorded[path]]
        size = self.seeds_per_task or len(todo) or 1
        return [dataclasses.replace(unit, seeds=tuple(todo[start : start + size]))
                for start in range(0, len(todo), size)]

    def _write(
        self, unit: WorkUnit, part: WorkUnit, records: list[dict[str, Any]],
        recorded: dict[Path, dict[int, dict[str, Any]]],
    ) -> None:
        """Append finished episodes to the unit's file: only seeds its task was given, each at most once.

        A task that Ray reran after its worker died yields its episodes again: those already on disk
        are skipped here, so nothing is counted twice.
        """
        path = unit.path
        on_disk = recorded[path]
        wanted = set(part.seeds)
        new = [rec for rec in records if int(rec["seed"]) in wanted and int(rec["seed"]) not in on_disk]
        if new:
            write_episodes(path, new)
            on_disk.update({int(r["seed"]): r for r in new})

    @staticmethod
    def _result(unit: WorkUnit, on_disk: dict[int, dict[str, Any]], stats: list[float]) -> UnitResult:
        seeds = set(unit.seeds)
        successes = sum(bool(r.get("success")) for s, r in on_disk.items() if s in seeds)
        return UnitResult(unit.key, int(stats[0]), len(unit.seeds), successes, int(stats[1]), float(stats[2]))

    @staticmethod
    def _streamed(ray: Any, pending: dict[Any, tuple[int, WorkUnit]]) -> Iterator[tuple[int, WorkUnit, str, Any]]:
        """``(unit index, part, kind, payload)`` from streaming tasks as items arrive: ``episode`` records,
        one ``result`` per finished task, or an ``error`` (its description) for a failed one.
        On Ctrl-C (or any exit) the tasks still running are cancelled."""
        waiting = list(pending)
        try:
            while waiting:
                ready, _ = ray.wait(waiting, num_returns=1, timeout=1.0)
                for gen in ready:
                    i, part = pending[gen]
                    try:
                        ref = next(gen)
                    except StopIteration:
                        waiting.remove(gen)
                        continue
                    try:
                        kind, payload = ray.get(ref)
                    except Exception as err:  # noqa: BLE001 - the task failed (after its retries)
                        waiting.remove(gen)
                        yield i, part, "error", _describe(err)
                        continue
                    yield i, part, kind, payload
        finally:
            for gen in waiting:
                try:
                    ray.cancel(gen, force=True)
                except Exception:  # noqa: BLE001, S110 - best effort: the task may have just finished
                    pass

    @staticmethod
    def _completed(ray: Any, pending: dict[Any, Any]) -> Iterator[tuple[Any, Any]]:
        """``(ref, value)`` of ``pending`` as tasks finish; on Ctrl-C (or any exit) the rest are cancelled."""
        waiting = list(pending)
        try:
            while waiting:
                done, waiting = ray.wait(waiting, num_returns=1, timeout=1.0)
                for ref in done:
                    yield ref, pending[ref]
        finally:
            _cancel(ray, waiting)


def _cancel(ray: Any, refs: Any) -> None:
    """Cancel the tasks of ``refs`` still running (an interrupted run: Ctrl-C, a closed generator)."""
    for ref in list(refs):
        try:
            ray.cancel(ref, force=True)
        except Exception:  # noqa: BLE001, S110 - best effort: the task may have just finished
            pass


def _raise_failures(errors: list[tuple[Any, str]]) -> None:
    if not errors:
        return
    lines = "\n".join(f"  {getattr(u, 'key', u)!s} (seeds {_seed_span(u)}): {why}" for u, why in errors)
    raise RuntimeError(
        f"{len(errors)} work unit(s) failed:\n{lines}\n"
        "The other units finished and were recorded; fix the cause and run the same command again to resume."
    )


def _seed_span(unit: Any) -> str:
    seeds = getattr(unit, "seeds", None)
    if not seeds:
        return "-"
    return f"{min(seeds)}..{max(seeds)}, {len(seeds)}"
