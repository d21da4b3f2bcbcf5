"""Chunk disagreement (similarity-based updates, So et al. 2025): compare a new chunk with the old plan's rest.

At a query at step t the previous chunk's not-yet-executed actions r_0, r_1, ... (queued or dropped, planned
for steps t, t+1, ...) are compared index by index with the new chunk's a_0, a_1, ...:

    D_k = ||a_k - r_k||  (Euclidean over all action dimensions, environment units; k < overlap)

* ``disagree-epsE`` (a query whenever the queue is empty): the new chunk runs while it agrees with the old
  plan, N_exec = the first k with D_k > E (at least 1), the whole overlap when they agree on all of it, and
  ``n_first`` (default H // 2) when there is nothing to compare (first call, or the old chunk ran to H).
* ``disagree-sS-epsE`` (a query every S steps, or when the queue runs out): the new chunk replaces the queue
  only when the mean of D_k over the overlap exceeds E (a committed call); otherwise the old queue continues
  (a shadow call: NFE counted, no replan). An adopted chunk runs to H unless a later query replaces it.

D_k of every query is recorded (signal ``disagreement``) for the offline replay.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import to_numpy
from .._validate import is_int, require_float, require_int
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord, Plan
from .context import DEPLOYABLE, BuildContext, Needs
from .naming import NUMBER, format_number

__all__ = ["Disagreement", "DisagreeConfig", "DisagreeFamily", "chunk_disagreement"]


def chunk_disagreement(new: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """D_k = ||new[k] - rest[k]|| over the overlap: new (H, A), rest (r, A) -> (min(H, r),) float64."""
    n = min(len(new), len(rest))
    return np.linalg.norm(np.asarray(new[:n], np.float64) - np.asarray(rest[:n], np.float64), axis=-1)


class Disagreement(ChunkExecutor):
    """Replan by agreement between the new chunk and the old plan's remainder (see the module docstring)."""

    def __init__(self, policy: ChunkPolicy, eps: float, *, period: int | None = None, n_first: int | None = None,
                 num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.eps = require_float("eps", eps, positive=True)
        self.period = None if period is None else require_int("period", period, low=1)
        self.n_first = None if n_first is None else require_int("n_first", n_first, low=1)

    def _due(self) -> np.ndarray:
        due = super()._due()
        if self.period is not None:
            due |= (self.last_query_step >= 0) & (self.steps - self.last_query_step >= self.period)
        return due

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        actions = to_numpy(output.actions)
        b, horizon = actions.shape[:2]
        n_first = horizon // 2 if self.n_first is None else min(self.n_first, horizon)
        n_exec = np.full(b, horizon, dtype=np.int64)
        adopt = np.ones(b, dtype=bool)
        distances, mean = [], np.full(b, np.nan)
        for j, env in enumerate(env_ids):
            rest = self._unexecuted(int(env)) if self.policy_calls[env] > 0 else np.zeros((0, actions.shape[2]))
            d = chunk_disagreement(actions[j], rest)
            distances.append(d)
            if d.size:
                mean[j] = d.mean()
            empty = self._remaining[env] == 0 and not self._in_flight[env]
            if self.period is None:
                above = np.flatnonzero(d > self.eps)
                n_exec[j] = n_first if d.size == 0 else max(1, int(above[0]) if above.size else d.size)
            else:
                adopt[j] = empty or (d.size > 0 and mean[j] > self.eps) or d.size == 0
        return Plan(n_exec=n_exec, tau=np.full(b, self.eps), adopt=adopt,
                    signals={"disagreement": distances, "disagreement_mean": mean})

    def __repr__(self) -> str:
        every = "" if self.period is None else f"period={self.period}, "
        return f"Disagreement({every}eps={self.eps}, num_envs={self.num_envs})"


@dataclass(frozen=True)
class DisagreeConfig:
    """A chunk-disagreement rule."""

    eps: float
    """Disagreement threshold E (> 0), in environment action units (Euclidean over the action dims)."""
    period: int | None = None
    """S: query every S steps and switch only on disagreement; None: query when the queue is empty and cut."""
    n_first: int | None = None
    """N_exec when there is no old plan to compare with (cut variant); None: H // 2."""

    def __post_init__(self) -> None:
        require_float("eps", self.eps, positive=True)
        for name in ("period", "n_first"):
            value = getattr(self, name)
            if value is not None and (not is_int(value) or value < 1):
                raise ValueError(f"{name} must be None or an integer >= 1, got {name}={value!r}")


class DisagreeFamily:
    """``disagree-eps<E>`` / ``disagree-s<S>-eps<E>``."""

    kind = "disagree"
    role = DEPLOYABLE
    examples = ("disagree-eps0.05", "disagree-s4-eps0.05", "disagree-eps0.1-n4")
    syntax = "'disagree-epsE' or 'disagree-sS-epsE' (e.g. disagree-eps0.05, disagree-s4-eps0.05), optionally -n<first>"
    _pattern = re.compile(rf"^disagree-(?:s(\d+)-)?eps({NUMBER})(?:-n(\d+))?$")

    def parse(self, name: str) -> DisagreeConfig | None:
        m = self._pattern.match(name)
        if not m:
            return None
        return DisagreeConfig(eps=float(m.group(2)), period=None if m.group(1) is None else int(m.group(1)),
                              n_first=None if m.group(3) is None else int(m.group(3)))

    def name(self, config: DisagreeConfig) -> str:
        every = "" if config.period is None else f"s{config.period}-"
        first = "" if config.n_first is None else f"-n{config.n_first}"
        return f"disagree-{every}eps{format_number(config.eps)}{first}"

    def strategy(self, config: DisagreeConfig, chunk_size: int) -> dict[str, Any]:
        return {"kind": self.kind, "eps": config.eps, "period": config.period,
                "n_first": chunk_size // 2 if config.n_first is None else config.n_first}

    def check(self, config: DisagreeConfig, chunk_size: int) -> None:
        for what, value in (("period", config.period), ("n_first", config.n_first)):
            if value is not None and value > chunk_size:
                raise ValueError(f"method {self.name(config)!r} has {what}={value} > the policy's chunk size H={chunk_size}")

    def needs(self, config: DisagreeConfig) -> Needs:
        return Needs()

    def build(self, config: DisagreeConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return Disagreement(policy, config.eps, period=config.period, n_first=config.n_first,
                            num_envs=context.num_envs, record=context.record)
