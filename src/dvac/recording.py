"""Record every policy call of any executor to a trace directory that ``dvac analyze`` / ``calibrate`` read.

A :class:`TraceRecorder` is switched on by attaching it to an executor (``dvac.DVACExecutor``,
``dvac.FixedHorizon``, the executor inside ``DVACLeRobotPolicy`` or ``DVACActionChunkBroker``)::

    recorder = TraceRecorder("traces/pick", task="pick-cube", method="dvac-alpha2")
    executor = recorder.attach(dvac.DVACExecutor(policy, dvac.DVAC(alpha=2.0), num_envs=4))
    ...                                           # executor.act(obs) in your own loop
    recorder.end_episode(env_id, success=True)    # at each episode's end (then executor.reset([env_id]))

Per policy call it keeps: the episode, the control step, V(0..H-1), tau, N_exec, V_total, the call's NFE
and its wall-clock latency (from ``predict_chunk`` being entered to the decision, which follows the host
copy of the chunk, so it includes a GPU's work). At ``end_episode`` the episode is written as ONE line in
the benchmark's own episode schema (:func:`dvac.records.episode_record`, appended and fsynced by
:func:`dvac.records.write_episodes`): a crash loses at most the episodes still in flight. The directory::

    TRACE_DIR/run.json                                   kind "trace": what was recorded
    TRACE_DIR/episodes/<task>__<condition>__<method>.jsonl   one finished episode per line

is a run directory like a benchmark's (:mod:`dvac.rundir`), so ``dvac analyze`` / ``dvac calibrate`` / ``dvac report`` read it.
A recorder refuses a directory written by ``dvac bench`` / ``dvac eval``, holds the directory's lock for
its life (one writer at a time, see :class:`TraceRecorder`), and stamps every record with a
``fingerprint`` (task, condition, method, strategy, chunk size, ``config`` and the dvac version): it
appends to a unit's file only when that file's records carry the same one.
Optional per-step labels: ``operating`` (the phase, 1 = OPERATING, as the benchmark labels it; without
it the episode is written all-MOVING and flagged ``phase_labelled: false``) and any other ``labels``.
NumPy and the standard library only.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._validate import is_int, require_bool, require_float, require_int
from .execution.base import ChunkExecutor, ChunkOutput, DecisionRecord
from .execution.fixed import FixedHorizon
from .records import (
    canonical_json,
    episode_record,
    first_difference,
    package_versions,
    read_jsonl,
    short_json,
    trace_entry,
    write_episodes,
)
from .rule import DVAC, DVACConfig
from .rundir import (
    LOCK_FILE,
    RunDirLocked,
    UnitKey,
    check_kind,
    check_name,
    episodes_path,
    lock_run_dir,
    read_plan,
    write_plan,
)

__all__ = ["TraceRecorder", "TRACE_FINGERPRINT_VERSION"]

TRACE_FINGERPRINT_VERSION = 1
"""Bumped when the trace fingerprint's content changes (a unit recorded with another version is not appended to)."""


def _learnt_strategy(executor: ChunkExecutor) -> dict[str, Any] | None:
    """The strategy an executor reveals: a DVAC rule's config or a fixed horizon; None for any other."""
    rule = getattr(executor, "rule", None)
    if isinstance(rule, DVAC):
        return {"kind": "dvac", **rule.config.to_dict()}
    if isinstance(executor, FixedHorizon):
        return {"kind": "fixed", "n": executor.n}
    return None




def _strategy(strategy: Any) -> dict[str, Any] | None:
    """A strategy dict with a ``kind`` from a DVACConfig / DVAC / mapping (None: learnt on attach)."""
    if strategy is None:
        return None
    if isinstance(strategy, DVAC):
        strategy = strategy.config
    if isinstance(strategy, DVACConfig):
        return {"kind": "dvac", **strategy.to_dict()}
    if isinstance(strategy, Mapping):
        kind = strategy.get("kind")
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"strategy must carry a non-empty string 'kind' (e.g. 'dvac', 'fixed'), got strategy={strategy!r}")
        return dict(strategy)
    raise ValueError(f"strategy must be a dvac.DVACConfig, a dvac.DVAC, a mapping with 'kind' or None, got strategy={strategy!r}")


@dataclass
class _Call:
    step: int
    n_exec: int
    tau: float | None
    v_total: float
    variance: list[float]
    nfe: int
    latency_s: float
    call_index: int
    adopted: bool = True
    offset: int = 0


def _executed(calls: Sequence[_Call], steps: int) -> list[int]:
    """Actions executed from the chunk of each adopted call (one entry per adopted call), ``steps`` in all.

    A chunk takes over at its call's step plus its offset (under latency) and runs its ``n_exec`` actions,
    unless the next adopted chunk takes over first (a shadow oracle's replan, a latency cut) or the episode
    ends (a chunk still in flight then runs 0). A query whose chunk was not adopted has no entry.
    """
    adopted = [c for c in calls if c.adopted]
    starts = [c.step + c.offset for c in adopted] + [steps]
    return [max(0, min(c.n_exec, starts[i + 1] - starts[i], steps - starts[i])) for i, c in enumerate(adopted)]


@dataclass
class _Open:
    """One environment's episode in flight: its calls, in order."""

    env_id: int
    calls: list[_Call] = field(default_factory=list)


class _TimedPolicy:
    """The executor's chunk policy, timed: notes when ``predict_chunk`` started and the NFE it reported."""

    def __init__(self, policy: Any, recorder: TraceRecorder) -> None:
        self.policy = policy
        self._recorder = recorder

    def predict_chunk(self, obs: Any) -> ChunkOutput:
        self._recorder._call_started = time.perf_counter()
        self._recorder._call_latency = None  # set by the call's first decision
        output = self.policy.predict_chunk(obs)
        self._recorder._call_nfe = int(getattr(output, "nfe", 0) or 0)
        return output

    def __getattr__(self, name: str) -> Any:  # chunk_size, action_dim, static, ...
        if name.startswith("__") or name in ("policy", "_recorder"):
            raise AttributeError(name)
        return getattr(self.policy, name)


class TraceRecorder:
    """Write each finished episode's policy calls to ``trace_dir`` in the benchmark's episode schema.

    One recorder writes one unit ``(task, condition, method)``: one JSONL file of episodes. Recording
    again into the same directory appends: new episodes get ``seed`` numbers after the existing ones.

    One writer at a time: a recorder holds the directory's lock (:func:`dvac.rundir.lock_run_dir`) from its
    construction until :meth:`close`, the end of a ``with TraceRecorder(...) as recorder:`` block, or its
    garbage collection. A second recorder on the same directory, in this process or another, is refused
    at construction (:class:`dvac.rundir.RunDirLocked`, one line) instead of numbering its episodes from
    the same seed as the first one (the loader keeps one episode per seed, so one of them would be lost).
    Close a recorder before opening the next one on its directory; do not rely on garbage collection, since
    an attached recorder and its executor refer to each other and are only freed by Python's cycle collector.

    Refused at construction (ValueError, one line): a directory written by ``dvac bench`` or ``dvac eval``
    (or holding episode files without a ``run.json``), and an existing episode file whose records carry
    another ``fingerprint`` (another strategy, ``config``, chunk size or dvac version under the same unit
    name; checked again when :meth:`attach` learns the strategy and when the first call tells the chunk size).
    """

    def __init__(
        self,
        trace_dir: str | os.PathLike[str],
        *,
        task: str = "task",
        condition: str = "recorded",
        method: str = "recorded",
        strategy: DVACConfig | DVAC | Mapping[str, Any] | None = None,
        control_period_s: float | None = None,
        config: Mapping[str, Any] | None = None,
    ) -> None:
        """
        Args:
            trace_dir: the directory to write (created; an existing trace of the same unit is appended to
                when its records carry the same fingerprint).
            task, condition, method: the unit's names (they name the episode file; no '__' or '/').
            strategy: what decided N_exec online; default: learnt from the executor on :meth:`attach`
                (a DVAC rule's config, or ``{"kind": "fixed", "n": n}``). ``dvac analyze`` replays a
                ``"dvac"`` strategy on its own traces as a consistency check.
            control_period_s: seconds per control step (for the report's time table); None if unknown.
            config: anything else worth keeping in ``run.json`` (policy name, checkpoint, ...); it is part of
                the fingerprint, so a unit is not appended to with another one.

        Raises:
            ValueError: a bad argument, a directory of another kind, or a unit recorded with another
                fingerprint (one line naming the directory or file and what differs).
            RunDirLocked: another recorder (or dvac process) holds the directory.
        """
        self.trace_dir = Path(trace_dir)
        self.task = check_name("task", task)
        self.condition = check_name("condition", condition)
        self.method = check_name("method", method)
        self.strategy = _strategy(strategy)
        self._strategy_given = self.strategy is not None
        self.control_period_s = None if control_period_s is None else require_float(
            "control_period_s", control_period_s, positive=True)
        if config is not None and not isinstance(config, Mapping):
            raise ValueError(f"config must be a mapping or None, got config={config!r}")
        self.config = dict(config or {})
        try:
            canonical_json(self.config)
        except (TypeError, ValueError) as err:
            raise ValueError(f"config must hold JSON values only (it goes to run.json and each record's "
                             f"fingerprint), got config={self.config!r}: {err}") from err
        self.key = UnitKey(self.task, self.condition, self.method)
        self.path = episodes_path(self.trace_dir, self.key)
        self._open: dict[tuple[int, int, int], _Open] = {}  # (generation, env_id, executor episode) -> calls
        self._generation = 0
        self._executor: ChunkExecutor | None = None
        self._hooks: list[Callable[[DecisionRecord], None]] = []
        self._call_started: float | None = None
        self._call_latency: float | None = None
        self._call_nfe = 0
        self._chunk_size: int | None = None
        self.episodes_written = 0
        self._versions = {"dvac": package_versions(["dvac"])["dvac"]}
        self._lock: contextlib.ExitStack | None = contextlib.ExitStack()
        self._check_kind()  # before the lock: a directory of another kind is left untouched, .lock included
        self._acquire()
        try:
            self._check_kind()  # again, now that no other dvac writer can change it
            existing = read_jsonl(self.path)
            self.episodes_written = len(existing)
            self._next_seed = 1 + max((int(r.get("seed", -1)) for r in existing), default=-1)
            self._latencies = [float(c.get("latency_s")) for r in existing for c in r.get("trace", [])
                               if isinstance(c.get("latency_s"), int | float)]
            self._recorded: list[tuple[Any, int]] = []  # (fingerprint, episodes carrying it), distinct
            for record in existing:
                recorded = canonical_json(record.get("fingerprint"))
                for i, (known, count) in enumerate(self._recorded):
                    if known == recorded:
                        self._recorded[i] = (known, count + 1)
                        break
                else:
                    self._recorded.append((recorded, 1))
            self._check_fingerprint()
            self._write_run_json(initial=True)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------------------------------ life
    @property
    def closed(self) -> bool:
        """True once :meth:`close` released the directory (no more episodes can be written)."""
        return not hasattr(self, "_lock") or self._lock is None

    def close(self) -> None:
        """Release the directory's lock; episodes still open are dropped unwritten (idempotent).

        Decisions an attached executor makes afterwards are not recorded, and :meth:`end_episode` refuses.
        """
        lock = getattr(self, "_lock", None)
        if lock is None:
            return
        self._lock = None
        self._open.clear()
        lock.close()

    def __enter__(self) -> TraceRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    def _acquire(self) -> None:
        """Hold the directory's lock until :meth:`close` (a second holder in this process is named as such)."""
        assert self._lock is not None
        try:
            self._lock.enter_context(lock_run_dir(self.trace_dir))
        except RunDirLocked as err:
            try:
                holder = (self.trace_dir / LOCK_FILE).read_text().strip()
            except OSError:
                holder = ""
            if holder != str(os.getpid()):
                raise
            raise RunDirLocked(
                f"trace directory {str(self.trace_dir)!r} is held by another TraceRecorder of this process "
                f"(pid {holder}): close() it (or record in a 'with TraceRecorder(...)' block) before opening "
                f"another one on the same directory"
            ) from err

    def _require_open(self) -> None:
        if self.closed:
            raise ValueError(f"this TraceRecorder of {self.path} is closed: open a new one to record more")

    def _check_kind(self) -> None:
        check_kind(self.trace_dir, "trace", way_out="record into another trace_dir")

    # ------------------------------------------------------------------------------------------ fingerprint
    def _fingerprint(self, *, final: bool = False) -> dict[str, Any]:
        """What the unit's records must share; ``strategy`` / ``chunk_size`` are None until known (``final``:
        the values an episode written now records)."""
        strategy = self.strategy
        if final and strategy is None:
            strategy = {"kind": "recorded"}
        chunk_size = self._chunk_size
        if final and chunk_size is None:
            chunk_size = 1
        return canonical_json({
            "version": TRACE_FINGERPRINT_VERSION,
            "source": "dvac.recording.TraceRecorder",
            "task": self.task,
            "condition": self.condition,
            "method": self.method,
            "strategy": strategy,
            "chunk_size": chunk_size,
            "config": self.config,
            "versions": self._versions,
        })

    def _check_fingerprint(self, *, final: bool = False) -> None:
        """Refuse (ValueError, one line naming the file and the first differing field) when the unit's
        recorded episodes carry another fingerprint; fields not known yet are not compared."""
        current = {k: v for k, v in self._fingerprint(final=final).items() if v is not None}
        way_out = "record under another method name or into another trace_dir"
        for recorded, count in self._recorded:
            if not isinstance(recorded, dict):
                raise ValueError(f"{self.path} holds {count} episode(s) without a fingerprint (recorded by an "
                                 f"older dvac), which cannot be checked against this recording; {way_out}")
            difference = first_difference({k: recorded.get(k) for k in current}, current)
            if difference is not None:
                name, old, new = difference
                raise ValueError(f"{self.path} holds {count} episode(s) recorded with a different {name} "
                                 f"(recorded {short_json(old)}, now {short_json(new)}): appending would mix two "
                                 f"recordings in one unit; {way_out}")

    # ------------------------------------------------------------------------------------------ switching on
    def attach(self, executor: ChunkExecutor) -> ChunkExecutor:
        """Record every decision of ``executor`` (its ``on_decision`` hook; an existing hook still runs).

        Returns the executor. Attaching another executor later (e.g. after a batch-size change) keeps the
        episodes still open on the previous one; :meth:`end_episode` closes the oldest open one first.
        Without a ``strategy`` given at construction, the executor's (a DVAC rule's config or a fixed
        horizon) is learnt here; an executor with another strategy than one learnt before, or than the
        unit's recorded episodes carry, is refused (ValueError naming the differing field).
        """
        if not isinstance(executor, ChunkExecutor):
            raise ValueError(f"executor must be a dvac.ChunkExecutor (DVACExecutor, FixedHorizon, ...), "
                             f"got {type(executor).__name__}")
        self._require_open()
        if not self._strategy_given:
            learnt = _learnt_strategy(executor)
            if self.strategy is not None and learnt != self.strategy:
                name, old, new = first_difference(self.strategy, learnt) or ("value", self.strategy, learnt)
                name = "strategy" if name == "value" else f"strategy.{name}"
                raise ValueError(f"{self.path} is being recorded with strategy {short_json(self.strategy)}; the "
                                 f"executor attached now has a different {name} (before {short_json(old)}, now "
                                 f"{short_json(new)}): one unit holds one strategy; record it with another recorder "
                                 f"and method name")
            if learnt is not None and self.strategy is None:
                self._check_fingerprint_of(learnt)
                self.strategy = learnt
                self._write_run_json()
        previous = executor.on_decision
        if previous is not None and previous in self._hooks:
            return executor  # already attached
        if not isinstance(executor.policy, _TimedPolicy):
            executor.policy = _TimedPolicy(executor.policy, self)

        def on_decision(record: DecisionRecord, _previous: Callable[[DecisionRecord], None] | None = previous) -> None:
            self.on_decision(record)
            if _previous is not None:
                _previous(record)

        self._hooks.append(on_decision)
        executor.on_decision = on_decision
        self._generation += 1
        self._executor = executor
        return executor

    def _check_fingerprint_of(self, strategy: dict[str, Any]) -> None:
        """:meth:`_check_fingerprint` as if ``strategy`` were the recorder's (it becomes so only if it passes)."""
        before, self.strategy = self.strategy, strategy
        try:
            self._check_fingerprint()
        finally:
            self.strategy = before

    def on_decision(self, record: DecisionRecord) -> None:
        """Keep one decision (the executor's ``on_decision`` hook; :meth:`attach` installs it)."""
        if self.closed:
            return  # closed: nothing more is written (end_episode refuses)
        if record.variance is None or record.v_total is None:
            raise ValueError("a trace needs the denoising variance of every call: the policy's predict_chunk "
                             "returned ChunkOutput(variance=None, estimates=None)")
        horizon = len(record.variance)
        if self._chunk_size is None:
            self._chunk_size = horizon
            try:
                self._check_fingerprint()
            except ValueError:
                self._chunk_size = None
                raise
        elif horizon != self._chunk_size:
            raise ValueError(f"one trace holds one chunk size: got H={horizon} after H={self._chunk_size}")
        if self._call_latency is None and self._call_started is not None:
            self._call_latency = time.perf_counter() - self._call_started  # one latency per policy call
        latency = math.nan if self._call_latency is None else self._call_latency
        key = (self._generation, int(record.env_id), int(record.episode))
        episode = self._open.setdefault(key, _Open(env_id=int(record.env_id)))
        episode.calls.append(_Call(step=int(record.step), n_exec=int(record.n_exec), tau=record.tau,
                                   v_total=float(record.v_total), variance=list(record.variance),
                                   nfe=self._call_nfe, latency_s=latency, call_index=int(record.call_index),
                                   adopted=bool(record.adopted), offset=int(record.offset)))

    # ------------------------------------------------------------------------------------------- episodes
    def open_episodes(self) -> list[int]:
        """Environment ids with an episode in flight (calls recorded, not yet ended), oldest first."""
        return [episode.env_id for episode in self._open.values()]

    def end_episode(
        self,
        env_id: int = 0,
        *,
        success: bool,
        steps: int | None = None,
        steps_to_success: int | None = None,
        operating: Sequence[int | bool] | None = None,
        labels: Mapping[str, Sequence[Any]] | None = None,
        sim_time_s: float = 0.0,
        seed: int | None = None,
        **extra: Any,
    ) -> dict[str, Any]:
        """Close the oldest open episode of ``env_id`` and append it to the trace (fsynced).

        An episode opens at its first recorded policy call. Every episode that took a step has one (the
        first ``act`` after a reset finds an empty queue and queries the policy), so an ``env_id`` without
        an open episode (out of the executor's range, already ended, or never stepped since the recorder
        was attached) is refused rather than written as an episode of 0 steps that every mean would count.
        The one episode written with no call is one whose ``steps=0`` cuts every call it made.

        Args:
            env_id: the environment (row of the executor) whose episode ended.
            success: whether it succeeded.
            steps: control steps the episode took; calls planned at or after it are dropped (LeRobot's
                ``rollout`` keeps stepping finished environments). Default: the executor's own count when
                the episode is still its current one, else where the last adopted chunk's actions run out.
            steps_to_success: the step at which success was reached, if known.
            operating: optional per-step phase labels (``steps`` of them; 1/True = OPERATING).
            labels: optional other per-step labels, ``{name: steps values}``, stored under ``"labels"``.
            sim_time_s: time spent in the environment, if measured.
            seed: the episode's id in the unit (default: the next free number); it must be new.
            extra: more JSON fields for the record (e.g. ``layout=...``).

        Returns:
            The record written.

        Raises:
            ValueError: a bad argument, no open episode for ``env_id`` (naming the open ones), or a closed
                recorder.
        """
        require_int("env_id", env_id, low=0)
        success = require_bool("success", success)
        self._require_open()
        if "fingerprint" in extra:
            raise ValueError("extra must not hold 'fingerprint': the recorder writes it")
        key = next((k for k, ep in self._open.items() if ep.env_id == env_id), None)
        if key is None:
            raise ValueError(f"env_id={env_id} has no open episode (open episodes: env_ids {self.open_episodes()}): "
                             f"an episode opens at its first recorded policy call and is ended once")
        calls = self._open[key].calls
        if steps is None:
            executor = self._executor
            if (executor is not None and key[0] == self._generation
                    and env_id < executor.num_envs and int(executor.episode[env_id]) == key[2]):
                steps = int(executor.steps[env_id])
            else:  # where the last adopted chunk's actions run out
                last = next((c for c in reversed(calls) if c.adopted), calls[-1])
                steps = last.step + last.offset + last.n_exec
        steps = require_int("steps", steps, low=0)
        calls = [c for c in calls if c.step < steps]
        if steps_to_success is not None:
            steps_to_success = require_int("steps_to_success", steps_to_success, low=0, high=max(steps - 1, 0))
        if operating is None:
            phase, labelled = np.zeros(steps, dtype=np.int64), False
        else:
            phase = np.asarray(list(operating))
            if phase.shape != (steps,) or not np.all((phase == 0) | (phase == 1)):
                raise ValueError(f"operating must hold {steps} labels (one per step), each 0/1 or a bool; "
                                 f"got {phase.size} values {sorted(set(phase.tolist()))[:5]}")
            phase, labelled = phase.astype(np.int64), True
        per_step = {}
        for name, values in (labels or {}).items():
            values = list(values)
            if len(values) != steps:
                raise ValueError(f"labels[{name!r}] must hold one value per step ({steps}), got {len(values)}")
            per_step[str(name)] = values
        if seed is None:
            seed = self._next_seed
        elif not is_int(seed) or seed < self._next_seed:
            raise ValueError(f"seed must be an integer >= {self._next_seed} (earlier seeds are taken), got seed={seed!r}")
        self._check_fingerprint(final=True)
        fingerprint = self._fingerprint(final=True)
        del self._open[key]  # every check passed: the episode is written now
        self._next_seed = int(seed) + 1
        record = episode_record(
            task=self.task, condition=self.condition, method=self.method, strategy=fingerprint["strategy"],
            seed=int(seed), success=success, steps=steps, steps_to_success=steps_to_success,
            policy_calls=sum(c.adopted for c in calls), nfe=sum(c.nfe for c in calls),
            exec_lengths=_executed(calls, steps),
            inference_time_s=float(sum(c.latency_s for c in calls if math.isfinite(c.latency_s))),
            sim_time_s=require_float("sim_time_s", sim_time_s, low=0.0), chunk_size=fingerprint["chunk_size"],
            operating=phase.tolist(),
            trace=[trace_entry(step=c.step, n_exec=c.n_exec, tau=c.tau, v_total=c.v_total, variance=c.variance,
                               nfe=c.nfe, latency_s=c.latency_s if math.isfinite(c.latency_s) else None,
                               call_index=c.call_index, **({} if c.adopted else {"adopted": False}),
                               **({"offset": c.offset} if c.offset else {})) for c in calls],
            env_id=env_id, phase_labelled=labelled, **({"labels": per_step} if per_step else {}), **extra,
            fingerprint=fingerprint,
        )
        write_episodes(self.path, [record])
        self.episodes_written += 1
        if not self._recorded or self._recorded[-1][0] != fingerprint:
            self._recorded.append((fingerprint, 1))
        self._latencies += [c.latency_s for c in calls if math.isfinite(c.latency_s)]
        self._write_run_json()
        return record

    def end_episodes(self, *, success: Iterable[bool], steps: Iterable[int] | None = None,
                     discard_rest: bool = False, **kwargs: Any) -> list[dict[str, Any]]:
        """Close every open episode, oldest first, e.g. after LeRobot's ``rollout`` or ``eval_policy``.

        Episodes open in the order their first call was made: after one ``rollout`` of B environments
        that is environments 0..B-1; after ``eval_policy`` it is its ``per_episode`` order (batch by
        batch). ``success`` (and ``steps``) hold one value per open episode; ``kwargs`` go to every call.
        With ``discard_rest=True`` they may hold fewer: the oldest episodes are closed and the remaining
        open ones are dropped unwritten (``eval_policy`` discards the surplus episodes of its last batch).
        """
        success = [require_bool("success", bool(s) if isinstance(s, np.bool_) else s) for s in success]
        steps_list = [None] * len(success) if steps is None else [int(s) for s in steps]
        open_keys = list(self._open)
        if require_bool("discard_rest", discard_rest) and len(success) <= len(open_keys):
            for key in open_keys[len(success):]:
                del self._open[key]
            open_keys = open_keys[: len(success)]
        if len(success) != len(open_keys) or len(steps_list) != len(open_keys):
            raise ValueError(f"success and steps must hold one value per open episode ({len(open_keys)}), "
                             f"got {len(success)} and {len(steps_list)}")
        out = []
        for key, ok, n in zip(open_keys, success, steps_list, strict=True):
            out.append(self.end_episode(key[1], success=ok, steps=n, **kwargs))
        return out

    # ------------------------------------------------------------------------------------------ internals
    def _write_run_json(self, *, initial: bool = False) -> None:
        # Several recorders (units) may share a directory, one after the other (each holds its lock while
        # open): each keeps its own entry under config["units"]. ``initial``: at construction, only a new
        # directory or unit is written (an existing entry matches this recorder, its strategy perhaps
        # not known yet), so a recorder refused later leaves run.json as it was.
        try:
            plan = read_plan(self.trace_dir)
        except FileNotFoundError:
            units = {}
        else:
            units = plan.config.get("units", {})
            if not isinstance(units, Mapping):
                raise ValueError(f"{plan.path}: config.units must be a JSON object, got {units!r}")
            units = dict(units)
            if initial and self.key.stem in units:
                return
        units[self.key.stem] = {"strategy": self.strategy, **self.config}
        latencies = [x for x in self._latencies if math.isfinite(x)]
        write_plan(
            self.trace_dir, kind="trace", preset="trace",
            config={"source": "dvac.recording.TraceRecorder", "units": units},
            versions=package_versions(["dvac", "numpy"]),
            units=[],  # a recording plans nothing: every episode file found is loaded
            policy_latency_s=float(np.mean(latencies)) if latencies else None,
            control_period_s=self.control_period_s,
        )

    def __repr__(self) -> str:
        return (f"TraceRecorder({str(self.trace_dir)!r}, unit={self.task}__{self.condition}__{self.method}, "
                f"episodes_written={self.episodes_written}, open={len(self._open)})")
