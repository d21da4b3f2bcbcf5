"""Temporal ensembling (ACT, Zhao et al. 2023): a policy call every step, actions averaged over overlapping chunks.

At control step t every chunk c planned at step s_c with s_c <= t <= s_c + H - 1 (and already arrived, see
latency) proposes a_c[t - s_c]; the executed action is the weighted mean

    a_t = sum_i w_i a_{c_i}[t - s_{c_i}] / sum_i w_i,    w_i = exp(-m * i),

with i = 0 for the OLDEST covering chunk, as ACT and LeRobot's ACTTemporalEnsembler do (m = 0.01 there:
older predictions weigh slightly more; m = 0 is a plain mean). Every query is adopted, so ``policy_calls``
equals the steps taken; ``exec_lengths`` records 1 per call. Under latency d a chunk planned at step s > 0
joins the ensemble from step s + d (the first chunk of an episode at once: the robot waited for it).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validate import require_float
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord
from .context import DEPLOYABLE, BuildContext, Needs
from .naming import NUMBER, format_number

__all__ = ["TemporalEnsemble", "TEConfig", "TEFamily", "ensemble_weights"]


def ensemble_weights(count: int, m: float) -> np.ndarray:
    """(count,) float64 weights exp(-m * i) / sum, i = 0 for the oldest of ``count`` overlapping chunks."""
    w = np.exp(-float(m) * np.arange(count, dtype=np.float64))
    return w / w.sum()


class TemporalEnsemble(ChunkExecutor):
    """ACT temporal ensembling for B environments: query every step, execute the weighted mean of all live chunks."""

    counts_actions = True

    def __init__(self, policy: ChunkPolicy, m: float = 0.01, *, num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.m = require_float("m", m, low=0.0)
        self._buf: np.ndarray | None = None  # (B, H, H, A): slot j holds the chunk planned at a step = j mod H
        self._buf_step = np.full((num_envs, 0), -1, dtype=np.int64)  # (B, H) planning step per slot, -1 empty
        self._buf_from = np.zeros((num_envs, 0), dtype=np.int64)  # (B, H) first step the slot's chunk is live

    def _due(self) -> np.ndarray:
        return np.ones(self.num_envs, dtype=bool)

    def _execution_lengths(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> tuple[np.ndarray, None]:
        return np.ones(len(env_ids), dtype=np.int64), None

    def _adopt(self, env_ids: np.ndarray, chunks: np.ndarray, n_exec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        horizon = chunks.shape[1]
        if self._buf is None or self._buf.shape[1:] != (horizon, *chunks.shape[1:]):
            self._buf = np.zeros((self.num_envs, horizon, *chunks.shape[1:]), dtype=chunks.dtype)
            self._buf_step = np.full((self.num_envs, horizon), -1, dtype=np.int64)
            self._buf_from = np.zeros((self.num_envs, horizon), dtype=np.int64)
        steps = self.steps[env_ids]
        first = (self._buf_step[env_ids] < 0).all(axis=1)  # the episode's first chunk: no one to wait behind
        offset = np.where(first, 0, self.latency).astype(np.int64)
        slot = steps % horizon
        self._buf[env_ids, slot] = chunks
        self._buf_step[env_ids, slot] = steps
        self._buf_from[env_ids, slot] = steps + offset
        return offset, np.ones(len(env_ids), dtype=np.int64)

    def _emit(self, rows: np.ndarray) -> np.ndarray:
        horizon = self._buf.shape[1]
        t = self.steps[rows][:, None]  # (b, 1)
        planned = self._buf_step[rows]  # (b, H)
        live = (planned >= 0) & (planned <= t) & (t - planned < horizon) & (self._buf_from[rows] <= t)
        if not live.any(axis=1).all():
            raise ValueError(f"temporal ensembling has no live chunk for environments {rows[~live.any(axis=1)].tolist()}")
        # rank i of each live chunk by age: 0 = the oldest (smallest planning step)
        older = live[:, None, :] & (planned[:, None, :] < planned[:, :, None])  # (b, slot, other)
        rank = older.sum(axis=2)
        weights = np.where(live, np.exp(-self.m * rank), 0.0)
        weights /= weights.sum(axis=1, keepdims=True)
        index = np.clip(t - planned, 0, horizon - 1)  # (b, H)
        proposals = self._buf[rows[:, None], np.arange(horizon)[None, :], index]  # (b, H, A)
        actions = np.einsum("bs,bsa->ba", weights, proposals.astype(np.float64))
        return actions.astype(self._buf.dtype)

    def _reset_strategy(self, env_ids: np.ndarray) -> None:
        if self._buf_step.size:
            self._buf_step[env_ids] = -1

    def __repr__(self) -> str:
        return f"TemporalEnsemble(m={self.m}, num_envs={self.num_envs})"


@dataclass(frozen=True)
class TEConfig:
    """Temporal ensembling."""

    m: float = 0.01
    """Weight decay exp(-m * i) over the overlapping chunks, i = 0 the oldest (>= 0; LeRobot's ACT: 0.01)."""

    def __post_init__(self) -> None:
        require_float("m", self.m, low=0.0)


class TEFamily:
    """``te-m<M>``."""

    kind = "te"
    role = DEPLOYABLE
    syntax = "'te-mM' (temporal ensembling, e.g. te-m0.01)"
    examples = ("te-m0.01",)
    _pattern = re.compile(rf"^te-m({NUMBER})$")

    def parse(self, name: str) -> TEConfig | None:
        m = self._pattern.match(name)
        return TEConfig(m=float(m.group(1))) if m else None

    def name(self, config: TEConfig) -> str:
        return f"te-m{format_number(config.m)}"

    def strategy(self, config: TEConfig, chunk_size: int) -> dict[str, Any]:
        return {"kind": self.kind, "m": config.m, "query_every": 1}

    def check(self, config: TEConfig, chunk_size: int) -> None:
        return None

    def needs(self, config: TEConfig) -> Needs:
        return Needs()

    def build(self, config: TEConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return TemporalEnsemble(policy, config.m, num_envs=context.num_envs, record=context.record)
