"""DVAC execution: run the low-variance prefix of each chunk that a :class:`dvac.DVAC` rule chooses."""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import numpy as np

from ..rule import DVAC, DVACConfig
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord
from .context import DEPLOYABLE, BuildContext, Needs
from .naming import NUMBER, format_number

__all__ = ["DVACExecutor", "DVACFamily"]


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


# Name suffix -> DVACConfig field, for the parameters that differ from the paper's defaults.
_DVAC_SUFFIXES = (("L", "tail"), ("m", "window"), ("nmin", "n_min"), ("nmax", "n_max"))


class DVACFamily:
    """``dvac-alphaA`` / ``dvac-tauT``, the paper's rule (:class:`dvac.DVACConfig`)."""

    kind = "dvac"
    role = DEPLOYABLE
    syntax = ("'dvac-alphaA' (e.g. dvac-alpha2) or 'dvac-tauT' (e.g. dvac-tau0.01), "
              "optionally with -L<tail> -m<window> -nmin<n> -nmax<n>")
    examples = ("dvac-alpha2", "dvac-tau0.01", "dvac-alpha2-L3-m10-nmax8")
    _alpha = re.compile(rf"^dvac-alpha({NUMBER})$")
    _tau = re.compile(rf"^dvac-tau({NUMBER})$")

    def parse(self, name: str) -> DVACConfig | None:
        if not name.startswith("dvac-"):
            return None
        options: dict[str, Any] = {}
        for key, attr in _DVAC_SUFFIXES:
            if match := re.search(rf"-{key}(\d+)(?=-|$)", name):
                options[attr] = int(match.group(1))
        head = re.sub(r"-(L|m|nmin|nmax)\d+(?=-|$)", "", name)
        if m := self._alpha.match(head):
            return DVACConfig(alpha=float(m.group(1)), **options)
        if m := self._tau.match(head):
            return DVACConfig(tau=float(m.group(1)), **options)
        return None

    def name(self, rule: DVACConfig) -> str:
        default = DVACConfig()
        base = f"dvac-alpha{format_number(rule.alpha)}" if rule.adaptive else f"dvac-tau{format_number(rule.tau)}"
        extras = [f"{key}{getattr(rule, attr)}" for key, attr in _DVAC_SUFFIXES
                  if getattr(rule, attr) != getattr(default, attr)]
        return "-".join([base, *extras])

    def strategy(self, rule: DVACConfig, chunk_size: int) -> dict[str, Any]:
        """alpha is null under a fixed tau; N_max is resolved to H when None."""
        d = rule.to_dict()
        if not rule.adaptive:
            d["alpha"] = None
        d["n_max"] = chunk_size if d["n_max"] is None else d["n_max"]
        return {"kind": "dvac", **d}

    def check(self, rule: DVACConfig, chunk_size: int) -> None:
        if rule.n_max is not None and rule.n_max > chunk_size:
            raise ValueError(f"method {self.name(rule)!r} has N_max={rule.n_max} > the policy's chunk size H={chunk_size}")

    def needs(self, rule: DVACConfig) -> Needs:
        return Needs()

    def build(self, rule: DVACConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return DVACExecutor(policy, rule, num_envs=context.num_envs, record=context.record)
