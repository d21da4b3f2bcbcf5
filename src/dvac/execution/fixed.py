"""Fixed receding horizon: execute the first ``n`` actions of every chunk, then replan."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validate import is_int, require_int
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord
from .context import FIXED, BuildContext, Needs

__all__ = ["FixedConfig", "FixedFamily", "FixedHorizon"]


class FixedHorizon(ChunkExecutor):
    """Execute the first ``n`` actions of every chunk, then replan (the standard receding horizon).

    Under latency d each chunk runs its actions d .. d+n-1 (n per chunk, a query every n steps; needs d < n, n + d <= H).
    """

    counts_actions = True

    def __init__(self, policy: ChunkPolicy, n: int, *, num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        n = require_int("n", n, low=1)
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.n = n

    def _execution_lengths(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> tuple[np.ndarray, None]:
        horizon = output.actions.shape[1]
        if self.n > horizon:
            raise ValueError(f"n must be <= the chunk size H={horizon}, got n={self.n}")
        return np.full(len(env_ids), self.n, dtype=np.int64), None

    def _check_latency(self, d: int, horizon: int | None) -> None:
        if d and (self.n <= d or (horizon is not None and self.n + d > horizon)):
            raise ValueError(f"fixed-{self.n} cannot run with latency={d}: it needs latency < n and n + latency <= H={horizon}")

    def __repr__(self) -> str:
        return f"FixedHorizon(n={self.n}, num_envs={self.num_envs})"


@dataclass(frozen=True)
class FixedConfig:
    """A fixed receding horizon."""

    n: int
    """Actions executed from every chunk (>= 1, <= H)."""

    def __post_init__(self) -> None:
        if not is_int(self.n) or self.n < 1:
            raise ValueError(f"a fixed method needs n >= 1, got n={self.n!r}")


class FixedFamily:
    """``fixed-N``."""

    kind = "fixed"
    role = FIXED
    syntax = "'fixed-N' (e.g. fixed-8)"
    examples = ("fixed-8",)
    _pattern = re.compile(r"^fixed-(\d+)$")

    def parse(self, name: str) -> FixedConfig | None:
        m = self._pattern.match(name)
        return FixedConfig(n=int(m.group(1))) if m else None

    def name(self, config: FixedConfig) -> str:
        return f"fixed-{config.n}"

    def strategy(self, config: FixedConfig, chunk_size: int) -> dict[str, Any]:
        return {"kind": "fixed", "n": config.n}

    def check(self, config: FixedConfig, chunk_size: int) -> None:
        if config.n > chunk_size:
            raise ValueError(f"method {self.name(config)!r} executes n={config.n} > the policy's chunk size H={chunk_size}")

    def needs(self, config: FixedConfig) -> Needs:
        return Needs()

    def build(self, config: FixedConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return FixedHorizon(policy, config.n, num_envs=context.num_envs, record=context.record)
