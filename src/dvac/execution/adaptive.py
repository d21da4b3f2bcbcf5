"""DVAC execution: run the low-variance prefix of each chunk that a :class:`dvac.DVAC` rule chooses."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..rule import DVAC, DVACConfig
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord

__all__ = ["DVACExecutor"]


class DVACExecutor(ChunkExecutor):
    """Execute the low-variance prefix of each chunk chosen by a :class:`dvac.DVAC` rule, per environment."""

    def __init__(self, policy: ChunkPolicy, rule: DVAC | DVACConfig | None = None, *, num_envs: int = 1,
                 record: bool = False, on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        if rule is None:
            rule = DVACConfig()
        if isinstance(rule, DVACConfig):
            rule = DVAC.from_config(rule, num_envs=num_envs)
        elif not isinstance(rule, DVAC):
            raise ValueError(f"rule must be a dvac.DVAC, a dvac.DVACConfig or None, got {type(rule).__name__}")
        elif rule.num_envs is not None and rule.num_envs != num_envs:
            raise ValueError(f"rule was built for num_envs={rule.num_envs} but the executor runs num_envs={num_envs}")
        # the caller's own object, so rule.reset() on it acts on this executor; claimed, so that no second
        # executor feeds the same windows
        self.rule = rule.bind(num_envs, owner=self)

    def _execution_lengths(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if variance is None:
            raise ValueError(
                "DVACExecutor needs the policy's denoising variance: predict_chunk must return "
                "ChunkOutput(variance=...) or ChunkOutput(estimates=...); got neither"
            )
        decision = self.rule.decide_detailed(variance, env_ids)
        return decision.n_exec, decision.tau

    def _reset_strategy(self, env_ids: np.ndarray) -> None:
        self.rule.reset(env_ids)

    def _variance_tail(self, num_estimates: int) -> int:
        return self.rule.tail

    def __repr__(self) -> str:
        return f"DVACExecutor({self.rule!r})"
