"""The shared machinery of every execution strategy: per-environment action queues behind ``act`` / ``reset``.

An executor wraps a chunk policy (anything with ``predict_chunk(obs) -> ChunkOutput``) and turns it into
a per-step policy for B independent environments, in the manner of openpi-client's ActionChunkBroker:

    act(obs (B, O) or dict of (B, ...)) -> actions (B, A)      one action per environment per control step
    reset(env_ids=None, seeds=None)                             new episode(s): clear queues and strategy state

Each environment keeps its own action queue. The environments that call the policy at an ``act``
(:attr:`ChunkExecutor.calls_policy`) are called as one sub-batch of exactly their observations (never all B
with the rest thrown away), and each of them executes its own N_exec. Timing, for one environment, H = 8:

    control step:  0   1   2   3   4   5   6   7   8   9  10  11
    call 0 (t=0):  a0  a1  a2  a3  a4  a5  a6  a7                  chunk of H=8 planned at step 0
                   |<- N_exec=3 ->|  x   x   x   x   x             DVAC: V(3) > tau, the rest is dropped
    call 1 (t=3):              a0  a1  a2  a3  a4  a5  a6  a7      replanned from the observation at step 3
                               |<-------- N_exec=8 -------->|      low variance: the whole chunk runs
    call 2 (t=11):                                             a0  ...

Extension points for strategies (see each method's docstring): ``_due`` (which rows call the policy),
``_plan`` / ``_execution_lengths`` (what to do with a new chunk: its length, whether to adopt it, signals to
record), ``_adopt`` and ``_emit`` (how chunks are queued and how the next action is formed), ``noise_step``
and ``num_samples`` (what the rollout supplies). Inference delay: with ``latency = d`` a chunk planned from
the observation at step t takes over at step t + d at its index d (the call is made when d actions remain).

Counters per environment and episode: ``policy_calls`` (chunks adopted), ``queries`` (policy invocations,
shadow calls included), ``samples`` (chunks sampled), ``nfe`` (network evaluations of every query),
``exec_lengths`` (actions executed from each adopted chunk). Every query can be recorded (:class:`DecisionRecord`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from .._array import is_array, to_numpy
from .._validate import check_env_ids, is_int, require_int
from ..maths import tail_variance
from .protocol import ChunkOutput, ChunkPolicy, DecisionRecord, Plan, batch_size, take_rows

__all__ = ["ChunkOutput", "ChunkPolicy", "DecisionRecord", "Plan", "ChunkExecutor", "take_rows", "batch_size"]


class ChunkExecutor:
    """Base receding-horizon executor; subclasses choose how many actions of each chunk to execute."""

    counts_actions: ClassVar[bool] = False
    """How ``Plan.n_exec`` reads under latency: False, an end index (cut rules: DVAC, speed); True, a count of
    actions from the chunk's first live index (fixed horizons, random lengths)."""
    needs_estimates: ClassVar[bool] = False
    """True when the strategy needs ``ChunkOutput.estimates`` (e.g. per-dimension variance weights)."""

    def __init__(
        self,
        policy: ChunkPolicy,
        *,
        num_envs: int = 1,
        record: bool = False,
        on_decision: Callable[[DecisionRecord], None] | None = None,
    ) -> None:
        if not hasattr(policy, "predict_chunk"):
            raise ValueError(f"policy must have a predict_chunk(obs) method, got {type(policy).__name__}")
        num_envs = require_int("num_envs", num_envs, low=1)
        self.policy = policy
        self.num_envs = num_envs
        self.record = record
        self.on_decision = on_decision
        self.records: list[DecisionRecord] = []
        self.num_samples = 1  # chunks drawn per query; strategies with S > 1 set it in their __init__
        self._latency = 0
        self._chunks: np.ndarray | None = None  # (B, H, A) the current chunk per environment
        self._pos = np.zeros(num_envs, dtype=np.int64)  # next index into the chunk
        self._remaining = np.zeros(num_envs, dtype=np.int64)  # actions left to execute from the chunk
        self._next: np.ndarray | None = None  # (B, H, A) adopted chunk still in flight (latency > 0)
        self._next_pos = np.zeros(num_envs, dtype=np.int64)
        self._next_count = np.zeros(num_envs, dtype=np.int64)
        self._in_flight = np.zeros(num_envs, dtype=bool)
        self.episode = np.zeros(num_envs, dtype=np.int64)
        self.seeds = np.full(num_envs, -1, dtype=np.int64)  # per-episode seed given to reset (-1: none)
        self.steps = np.zeros(num_envs, dtype=np.int64)  # control steps in the current episode
        self.last_query_step = np.full(num_envs, -1, dtype=np.int64)  # step of the last query (-1: none yet)
        self.chunk_step = np.full(num_envs, -1, dtype=np.int64)  # step the latest adopted chunk was planned at
        self.policy_calls = np.zeros(num_envs, dtype=np.int64)  # chunks adopted (replans) in the current episode
        self.queries = np.zeros(num_envs, dtype=np.int64)  # policy queries, shadow ones included
        self.samples = np.zeros(num_envs, dtype=np.int64)  # chunks sampled (num_samples per query)
        self.nfe = np.zeros(num_envs, dtype=np.int64)  # network evaluations in the current episode
        self.exec_lengths: list[list[int]] = [[] for _ in range(num_envs)]  # executed per adopted chunk, per episode

    # ----------------------------------------------------------------------------------------- interface
    def act(self, obs: Any, env_ids: Any = None) -> np.ndarray:
        """One action per environment: (b, A), always a host NumPy array (environments step on the host),
        whatever framework the policy's chunks come in. Queries the policy for the rows in :attr:`calls_policy`.

        Args:
            obs: observations of all B environments, or of the rows ``env_ids`` only (batch first).
            env_ids: the environments stepping now (default: all). Others are paused: their queues and
                counters stay as they are (an evaluation whose episodes end at different times).
        """
        rows = np.arange(self.num_envs) if env_ids is None else self._rows(env_ids)
        b = batch_size(obs)
        if b != len(rows):
            expected = f"num_envs={self.num_envs}" if env_ids is None else f"{len(rows)} env_ids"
            raise ValueError(f"obs has a batch of {b} but the executor expects {expected}")
        due = self.calls_policy[rows]
        if due.any():
            local = np.flatnonzero(due)
            self._query(obs if local.size == len(rows) else take_rows(obs, local), rows[local])
        actions = self._emit(rows)
        self._promote(rows)  # an in-flight chunk whose old queue just ran out takes over now, so that
        self.steps[rows] += 1  # calls_policy, read before the next act, already sees it
        return actions

    def reset(self, env_ids: Any = None, *, seeds: Any = None) -> None:
        """Start new episodes: clear the queues, per-episode counters and strategy state of ``env_ids``.

        ``seeds`` (one int >= 0 per reset row) keys the strategy's own randomness (random lengths) to the
        episode rather than to the slot, so an outcome does not depend on which slot ran it.
        """
        rows = self._rows(env_ids)
        if seeds is not None:
            seeds = np.asarray(seeds).reshape(-1)
            if len(seeds) != len(rows) or not all(int(s) == s and s >= 0 for s in seeds):
                raise ValueError(f"seeds must be one integer >= 0 per reset environment ({len(rows)}), got seeds={seeds.tolist()}")
            self.seeds[rows] = seeds.astype(np.int64)
        else:
            self.seeds[rows] = -1
        self._remaining[rows] = 0
        self._pos[rows] = 0
        self._in_flight[rows] = False
        self.steps[rows] = 0
        self.last_query_step[rows] = -1
        self.chunk_step[rows] = -1
        for counter in (self.policy_calls, self.queries, self.samples, self.nfe):
            counter[rows] = 0
        for r in rows:
            self.exec_lengths[r] = []
        self.episode[rows] += 1
        self._reset_strategy(rows)

    @property
    def calls_policy(self) -> np.ndarray:
        """(B,) bool: environments whose next ``act`` queries the policy (the rollout supplies noise for these)."""
        return self._due() & ~self._in_flight

    @property
    def noise_step(self) -> np.ndarray:
        """(B,) int64: the control step whose flow noise each row's next query uses (default: its current step).
        A strategy that wants common random numbers across queries (a shadow oracle) overrides it."""
        return self.steps.copy()

    @property
    def latency(self) -> int:
        """d, control steps between an observation and the arrival of the chunk planned from it (default 0)."""
        return self._latency

    @latency.setter
    def latency(self, d: int) -> None:
        d = require_int("latency", d, low=0)
        if (self._remaining > 0).any() or self._in_flight.any():
            raise ValueError("latency can only be set between episodes (reset() every environment first)")
        horizon = getattr(self.policy, "chunk_size", None)
        if d and isinstance(horizon, int) and 2 * d > horizon:
            raise ValueError(f"latency must be <= H/2={horizon // 2} (each chunk runs >= d actions from index d), got latency={d}")
        self._check_latency(d, horizon if isinstance(horizon, int) else None)
        self._latency = d

    def pop_records(self, env_id: int) -> list[DecisionRecord]:
        """Remove and return the recorded decisions of one environment (e.g. at the end of its episode)."""
        mine = [r for r in self.records if r.env_id == env_id]
        self.records = [r for r in self.records if r.env_id != env_id]
        return mine

    # ------------------------------------------------------------------------------------- for subclasses
    def _execution_lengths(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """N_exec (b,) int64 and the threshold used per row (b,) float64 or None (see :attr:`Plan.n_exec`)."""
        raise NotImplementedError

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        """What to do with a query's chunks (default: adopt all, N_exec from :meth:`_execution_lengths`)."""
        n_exec, tau = self._execution_lengths(output, variance, env_ids)
        return Plan(n_exec=n_exec, tau=tau)

    def _due(self) -> np.ndarray:
        """(B,) bool, rows that want a query (default: no more than ``latency`` actions left in the queue).
        Rows with a chunk in flight are excluded by :attr:`calls_policy`."""
        return self._remaining <= self._latency

    def _check_latency(self, d: int, horizon: int | None) -> None:
        """Raise ValueError when the strategy cannot run with latency d (e.g. fixed-n with n < d)."""

    def _reset_strategy(self, env_ids: np.ndarray) -> None:
        """Clear strategy state of the given environments."""

    def _variance(self, output: ChunkOutput) -> Any | None:
        if output.variance is not None:
            return output.variance
        if output.estimates is not None:
            return tail_variance(output.estimates, self._variance_tail(output.estimates.shape[1]))
        return None

    def _variance_tail(self, num_estimates: int) -> int:
        """L used when the policy returns estimates rather than variance: all of them by default."""
        return num_estimates

    def _unexecuted(self, env: int) -> np.ndarray:
        """(r, A) the current chunk's actions not executed yet, queued or dropped (index ``_pos`` .. H-1);
        (0, A) before the first chunk. Read it before ``_adopt`` replaces the chunk (i.e. in ``_plan``)."""
        if self._chunks is None:
            return np.zeros((0, 0))
        return self._chunks[env, self._pos[env]:].copy()

    def _episode_key(self, env: int) -> tuple[int, ...]:
        """Entropy for strategy randomness of env's episode: its reset seed, else (env id, episode counter)."""
        seed = int(self.seeds[env])
        return (0, seed) if seed >= 0 else (1, int(env), int(self.episode[env]))

    def _promote(self, rows: np.ndarray) -> None:
        """An in-flight chunk takes over a row whose old queue ran out."""
        arrived = rows[(self._remaining[rows] == 0) & self._in_flight[rows]]
        if arrived.size:
            self._chunks[arrived] = self._next[arrived]
            self._pos[arrived] = self._next_pos[arrived]
            self._remaining[arrived] = self._next_count[arrived]
            self._in_flight[arrived] = False

    def _emit(self, rows: np.ndarray) -> np.ndarray:
        """The next action of each row (b, A); default: pop the queue."""
        if (self._remaining[rows] == 0).any():
            empty = rows[self._remaining[rows] == 0].tolist()
            raise ValueError(f"{type(self).__name__} left environments {empty} with an empty queue and no query")
        actions = self._chunks[rows, self._pos[rows]].copy()
        self._pos[rows] += 1
        self._remaining[rows] -= 1
        return actions

    def _adopt(self, env_ids: np.ndarray, chunks: np.ndarray, n_exec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Queue adopted chunks (b, H, A); returns (offset, count) per row: first executed index, actions run.

        With latency d the chunk starts at index offset = min(d, actions left in the old queue), after those
        offset old actions; a longer old queue is cut there. Every chunk runs at least max(1, d) actions, the
        first one of an episode d + 1 (counting strategies must choose so, cut strategies are clipped).
        """
        horizon = chunks.shape[1]
        d = self._latency
        if (n_exec < 1).any() or (n_exec > horizon).any():
            raise ValueError(f"{type(self).__name__} chose N_exec={n_exec.tolist()} outside [1, H={horizon}]")
        remaining = self._remaining[env_ids]
        offset = np.minimum(remaining, d)
        # >= d actions while the next chunk is in flight; the episode's first chunk (offset 0) d + 1, so that
        # the next query comes at a later step than the one the robot waited at
        low = np.where((offset == 0) & (d > 0), d + 1, max(1, d))
        if self.counts_actions:
            count = n_exec.copy()
            bad = (count < low) | (offset + count > horizon)
            if bad.any():
                raise ValueError(f"{type(self).__name__} executes N_exec={count[bad].tolist()} actions but with latency={d} "
                                 f"a chunk must run >= {low[bad].tolist()} actions from index {offset[bad].tolist()} "
                                 f"within H={horizon}")
        else:
            count = np.clip(n_exec - offset, low, horizon - offset)
        for j in np.flatnonzero(remaining > offset):
            self._truncate(int(env_ids[j]), int(remaining[j] - offset[j]))
        self._remaining[env_ids] = offset
        now, later = env_ids[offset == 0], env_ids[offset > 0]
        self._chunks[now] = chunks[offset == 0]
        self._pos[now] = 0
        self._remaining[now] = count[offset == 0]
        if later.size:
            self._next[later] = chunks[offset > 0]
            self._next_pos[later] = offset[offset > 0]
            self._next_count[later] = count[offset > 0]
            self._in_flight[later] = True
        return offset, count

    # ------------------------------------------------------------------------------------------ internals
    def _predict(self, obs: Any, env_ids: np.ndarray) -> tuple[ChunkOutput, np.ndarray]:
        b = len(env_ids)
        if self.num_samples == 1:
            output = self.policy.predict_chunk(obs)
        else:
            output = self.policy.predict_chunk(obs, num_samples=self.num_samples)
        actions = to_numpy(output.actions)
        if actions.ndim != 3 or actions.shape[0] != b:
            raise ValueError(f"policy.predict_chunk must return actions of shape ({b}, H, A), got {actions.shape}")
        _check_finite_actions(actions, env_ids, "action")
        if not is_int(output.nfe) or output.nfe < 0:  # checked before any counter or queue changes
            raise ValueError(f"policy.predict_chunk must return ChunkOutput.nfe as an integer >= 0 (network "
                             f"evaluations per environment), got nfe={output.nfe!r}")
        if self.num_samples > 1:
            expected = (b, self.num_samples, *actions.shape[1:])
            if output.samples is None or tuple(output.samples.shape) != expected:
                got = None if output.samples is None else tuple(output.samples.shape)
                raise ValueError(f"predict_chunk(obs, num_samples={self.num_samples}) must return samples of shape {expected}, got {got}")
        return output, actions

    def _query(self, obs: Any, env_ids: np.ndarray) -> None:
        output, actions = self._predict(obs, env_ids)
        b, horizon = len(env_ids), actions.shape[1]
        if self._chunks is None or self._chunks.shape[1:] != actions.shape[1:]:
            if self._chunks is not None and ((self._remaining > 0).any() or self._in_flight.any()):
                raise ValueError(f"the policy changed its chunk shape mid-episode: {self._chunks.shape[1:]} -> {actions.shape[1:]}")
            self._chunks = np.zeros((self.num_envs, *actions.shape[1:]), dtype=actions.dtype)
            self._next = np.zeros_like(self._chunks)
        variance = self._variance(output)
        if variance is not None and (variance.ndim != 2 or tuple(variance.shape) != (b, horizon)):
            raise ValueError(f"policy variance must have shape ({b}, {horizon}), got {tuple(variance.shape)}")
        plan = self._plan(output, variance, env_ids)
        adopt = np.ones(b, dtype=bool) if plan.adopt is None else np.asarray(plan.adopt, dtype=bool).reshape(b)
        must = (self._remaining[env_ids] == 0) & ~self._in_flight[env_ids]
        if (must & ~adopt).any():
            raise ValueError(f"{type(self).__name__} declined the chunk of environments "
                             f"{env_ids[must & ~adopt].tolist()} whose queue is empty; they must adopt it")
        chunks = actions
        if plan.chunks is not None:
            chunks = to_numpy(plan.chunks)
            if chunks.shape != actions.shape:
                raise ValueError(f"Plan.chunks must have shape {actions.shape}, got {chunks.shape}")
            _check_finite_actions(chunks, env_ids, "selected action")
        n_exec = np.asarray(plan.n_exec, dtype=np.int64).reshape(b)
        offset, count = np.zeros(b, dtype=np.int64), np.zeros(b, dtype=np.int64)
        if adopt.any():
            offset[adopt], count[adopt] = self._adopt(env_ids[adopt], chunks[adopt], n_exec[adopt])
        if self.record or self.on_decision is not None:
            self._record(env_ids, plan, variance, adopt, offset, count)
        self.last_query_step[env_ids] = self.steps[env_ids]
        self.queries[env_ids] += 1
        self.samples[env_ids] += self.num_samples
        self.nfe[env_ids] += int(output.nfe)
        self.policy_calls[env_ids[adopt]] += 1
        self.chunk_step[env_ids[adopt]] = self.steps[env_ids[adopt]]
        for j in np.flatnonzero(adopt):
            self.exec_lengths[env_ids[j]].append(int(count[j]))

    def _record(self, env_ids: np.ndarray, plan: Plan, variance: Any, adopt: np.ndarray,
                offset: np.ndarray, count: np.ndarray) -> None:
        v_host = to_numpy(variance).astype(np.float64) if variance is not None else None
        tau = None if plan.tau is None else np.asarray(to_numpy(plan.tau), dtype=np.float64).reshape(-1)
        signals = dict(plan.signals or {})
        for j, env in enumerate(env_ids):
            row = {k: (None if v is None else _plain(v[j])) for k, v in signals.items()}
            rec = DecisionRecord(
                env_id=int(env),
                episode=int(self.episode[env]),
                call_index=int(self.policy_calls[env]),
                step=int(self.steps[env]),
                n_exec=int(count[j]),
                tau=None if tau is None else float(tau[j]),
                v_total=None if v_host is None else float(v_host[j].sum()),
                variance=None if v_host is None else v_host[j].tolist(),
                adopted=bool(adopt[j]),
                offset=int(offset[j]),
                signals=row,
            )
            if self.record:
                self.records.append(rec)
            if self.on_decision is not None:
                self.on_decision(rec)

    def _truncate(self, env: int, cut: int) -> None:
        """The current chunk of env is replaced with ``cut`` of its actions unexecuted: fix its counts."""
        if self.exec_lengths[env]:
            self.exec_lengths[env][-1] -= cut
        for i in range(len(self.records) - 1, -1, -1):
            rec = self.records[i]
            if rec.env_id == env and rec.adopted:
                self.records[i] = dataclasses.replace(rec, n_exec=rec.n_exec - cut)
                break

    def _rows(self, env_ids: Any) -> np.ndarray:
        return check_env_ids(env_ids, self.num_envs)


def _check_finite_actions(actions: np.ndarray, env_ids: np.ndarray, what: str) -> None:
    if not np.isfinite(actions).all():
        row, k, dim = (int(i) for i in np.argwhere(~np.isfinite(actions))[0])
        raise ValueError(
            f"policy.predict_chunk returned a non-finite {what} {float(actions[row, k, dim])} for environment "
            f"{int(env_ids[row])} at chunk index k={k}, action dimension {dim}; it is never sent to an environment"
        )


def _plain(value: Any) -> Any:
    """A host, JSON-friendly copy of one row's signal."""
    if isinstance(value, np.generic):
        return value.item()
    if is_array(value) or isinstance(value, np.ndarray):
        return to_numpy(value).tolist()
    return value
