"""Environment slots stepped in worker processes: :class:`ProcessEnvBatch`, the interface of SeededEnvBatch.

W worker processes (from the clean fork server of :func:`dvac.bench.processes.worker_context`, or spawned: no
simulator state is inherited) each own every W-th slot and hold a
:class:`~dvac.bench.envs.SeededEnvBatch` of their own; ``step(actions, slots)`` sends every worker its
rows at once and then gathers the results, so the workers simulate in parallel while the caller waits.
The caller keeps the policy (one batched call for all slots), so the evaluation loop
(:func:`dvac.bench.evaluate.run_unit`) is unchanged and its outcomes are bit-identical: each slot runs
the same code on the same inputs, only in another process (observations travel pickled, exactly).

Workers die with their parent: each blocks on its pipe between requests and exits when the pipe
closes (the parent exited, crashed or was killed), and on Linux also gets SIGKILL from the kernel
when the parent dies (``PR_SET_PDEATHSIG``). An error inside a worker is raised in the parent as a
``RuntimeError`` carrying the worker's traceback.

:func:`make_env_batch` picks the in-process batch (``workers=0``) or this one.
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Sequence
from typing import Any

import numpy as np

from dvac._validate import require_int
from dvac.bench.envs.batch import BatchStep, SeededEnvBatch, SlotState
from dvac.bench.envs.config import OBSERVATION_DIM, EnvConfig
from dvac.bench.processes import die_with_parent, worker_context

__all__ = ["ProcessEnvBatch", "make_env_batch"]


def _worker(conn: Any, config: EnvConfig, num_slots: int, parent_pid: int) -> None:
    """A worker's loop: ``num_slots`` local slots, one request at a time, until told to close or orphaned."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    die_with_parent(parent_pid)
    try:
        envs = SeededEnvBatch(config, num_slots)
    except Exception:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ready", None))
    try:
        while True:
            try:
                kind, payload = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                return
            try:
                if kind == "step":
                    local, actions = payload
                    out = envs.step(actions, local)
                    reply: Any = (out.obs, out.done, out.summaries, out.sim_time_s)
                elif kind == "reset":
                    local, seed = payload
                    reply = envs.reset_slot(local, seed)
                elif kind == "close":
                    conn.send(("ok", None))
                    return
                else:  # pragma: no cover - the parent sends only the kinds above
                    raise RuntimeError(f"unknown request {kind!r}")
            except Exception:  # noqa: BLE001 - reported to the parent, which raises it
                conn.send(("error", traceback.format_exc()))
                continue
            try:
                conn.send(("ok", reply))
            except (BrokenPipeError, OSError):
                return
    finally:
        envs.close()


class ProcessEnvBatch(SlotState):
    """B environment slots of one config, stepped in ``workers`` processes (see the module docstring).

    Same interface and semantics as :class:`~dvac.bench.envs.SeededEnvBatch`.

    Args:
        config: the task and condition of every slot.
        num_slots: B, the number of environments (>= 1).
        workers: W >= 1 worker processes (at most B are started); slot s lives in worker s mod W.
    """

    def __init__(self, config: EnvConfig, num_slots: int, workers: int = 2) -> None:
        num_slots = require_int("num_slots", num_slots, low=1)
        workers = min(require_int("workers", workers, low=1), num_slots)
        if not isinstance(config, EnvConfig):
            raise ValueError(f"config must be an EnvConfig, got {type(config).__name__}")
        self.config = config
        self._num_slots = num_slots
        self._workers = workers
        self._seeds: list[int | None] = [None] * num_slots
        self._sim_time_s = np.zeros(num_slots)
        self._conns: list[Any] = []
        self._procs: list[Any] = []
        self._closed = False
        context = worker_context()
        try:
            for w in range(workers):
                parent, child = context.Pipe()
                proc = context.Process(
                    target=_worker,
                    args=(child, config, len(range(w, num_slots, workers)), os.getpid()),
                    daemon=True,
                    name=f"dvac-env-worker-{w}",
                )
                proc.start()
                child.close()  # the parent keeps its end only, so a dead worker reads as EOF
                self._conns.append(parent)
                self._procs.append(proc)
            for w in range(workers):
                self._receive(w)
        except BaseException:
            self._terminate()
            raise

    # -- the SeededEnvBatch interface -------------------------------------------------------------

    @property
    def num_slots(self) -> int:
        """B."""
        return self._num_slots

    @property
    def num_workers(self) -> int:
        """W, the worker processes."""
        return self._workers

    def reset_slot(self, slot: int, seed: int) -> np.ndarray:
        """Start an episode with layout ``seed`` in ``slot``; returns its ``(39,)`` float64 first observation."""
        slot = require_int("slot", slot, low=0, high=self.num_slots - 1)
        seed = require_int("seed", seed, low=0)
        self._check_open()
        worker, local = slot % self._workers, slot // self._workers
        self._conns[worker].send(("reset", (local, seed)))
        obs = self._receive(worker)
        self._seeds[slot] = seed
        self._sim_time_s[slot] = 0.0
        return obs

    def step(self, actions: Any, slots: Sequence[int] | np.ndarray | None = None) -> BatchStep:
        """Step each of ``slots`` once with its row of ``actions`` (workers in parallel); rows follow ``slots``."""
        slots, actions = self._check_step(actions, slots)
        self._check_open()
        owner = slots % self._workers
        rows_of = [np.flatnonzero(owner == w) for w in range(self._workers)]
        for w, rows in enumerate(rows_of):  # send everything first: the workers run concurrently
            if rows.size:
                self._conns[w].send(("step", ((slots[rows] // self._workers).tolist(), actions[rows])))
        obs = np.empty((len(slots), OBSERVATION_DIM))
        done = np.zeros(len(slots), dtype=bool)
        summaries: list[Any] = [None] * len(slots)
        for w, rows in enumerate(rows_of):
            if not rows.size:
                continue
            w_obs, w_done, w_summaries, w_sim = self._receive(w)
            obs[rows] = w_obs
            done[rows] = w_done
            self._sim_time_s[slots[rows]] = w_sim
            for j, row in enumerate(rows):
                summaries[row] = w_summaries[j]
                if w_done[j]:
                    self._seeds[int(slots[row])] = None
        return BatchStep(obs, done, tuple(summaries), self._sim_time_s[slots].copy())

    def close(self) -> None:
        """Close every environment and stop the workers (the batch cannot be used afterwards)."""
        if self._closed:
            return
        self._closed = True
        for conn in self._conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
        self._terminate()
        self._seeds = [None] * self.num_slots

    def __enter__(self) -> ProcessEnvBatch:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __del__(self) -> None:  # a batch dropped without close() must not leave workers behind
        try:
            self._terminate()
        except Exception:  # noqa: BLE001, S110 - interpreter shutdown: best effort
            pass

    # -- internals --------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("the environment batch is closed")

    def _receive(self, worker: int) -> Any:
        try:
            status, payload = self._conns[worker].recv()
        except (EOFError, OSError) as err:
            code = self._procs[worker].exitcode
            self._closed = True
            self._terminate()
            raise RuntimeError(
                f"environment worker {worker} of {self.config.task} died (exit code {code})"
            ) from err
        if status == "error":
            self._closed = True
            self._terminate()
            raise RuntimeError(f"environment worker {worker} failed:\n{payload}")
        return payload

    def _terminate(self) -> None:
        for proc in getattr(self, "_procs", []):
            if proc.is_alive():
                proc.kill()
            proc.join(timeout=5)
        for conn in getattr(self, "_conns", []):
            conn.close()
        self._procs, self._conns = [], []


def make_env_batch(config: EnvConfig, num_slots: int, workers: int = 0) -> SeededEnvBatch | ProcessEnvBatch:
    """``workers=0``: the in-process :class:`SeededEnvBatch`; otherwise a :class:`ProcessEnvBatch` of that many."""
    workers = require_int("workers", workers, low=0)
    if workers == 0:
        return SeededEnvBatch(config, num_slots)
    return ProcessEnvBatch(config, num_slots, workers)
