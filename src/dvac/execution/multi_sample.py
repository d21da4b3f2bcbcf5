"""Multi-sample spread (the "uncertainty" baseline of AutoHorizon, AAC's entropy idea): cut where S samples disagree.

Each query draws S independent chunks from the same observation in one batched policy call (S x NFE). Their
per-index spread, the across-sample population variance summed over action dimensions,

    U(k) = sum_a (1/S) sum_s (x_{s,k,a} - mean_s x_{s,k,a})^2           x: (S, H, A), environment units

plays the role of DVAC's V(k):

* ``spread-S4-tau0.01``: a fixed threshold, N_exec = the first k with U(k) > tau (at least n_min), else N_max
  (exactly :func:`dvac.execution_length`);
* ``spread-S4-alpha2`` (optionally ``-m<window>``): tau = mu + alpha * sigma of the environment's last m
  spread sequences, DVAC's scale-adaptive rule applied to U instead of V (a :class:`dvac.DVAC` rule does it);
* ``spread-S4-elbow``: AAC-style, the elbow of the cumulative spread C_i = U(0) + ... + U(i-1), i = 0..H: the
  point i* of the largest gap below its chord (Kneedle); indices 0..i*-1 run (at least n_min), N_max when C
  is flat or nowhere convex (no gap > 0). See :func:`elbow_length`.

The chunk executed is sample 0, so with the benchmark's noise (sample 0 = the single-sample noise) it is the
chunk a single-sample method would run from the same state. Every query records ``spread`` (U, H floats).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import to_numpy
from .._validate import require_int
from ..rule import DVAC, DVACConfig
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord, Plan
from .context import DEPLOYABLE, BuildContext, Needs
from .naming import NUMBER, format_number

__all__ = ["SpreadConfig", "SpreadExecutor", "SpreadFamily", "elbow_length", "sample_spread"]


def sample_spread(samples: Any) -> np.ndarray:
    """U(k): samples (b, S, H, A) -> (b, H) float64, population variance over S summed over A."""
    x = np.asarray(to_numpy(samples), dtype=np.float64)
    if x.ndim != 4 or x.shape[1] < 2:
        raise ValueError(f"samples must have shape (b, S>=2, H, A), got {x.shape}")
    return x.var(axis=1).sum(axis=-1)


def elbow_length(spread: Any, *, n_min: int, n_max: int) -> np.ndarray:
    """N_exec at the elbow of the cumulative spread: spread (b, H) -> (b,) int64.

    The cumulative spread over points i = 0..H is C_0 = 0, C_i = U(0) + ... + U(i-1). With x_i = i / H and
    y_i = C_i / C_H, the elbow is i* = argmax_i (x_i - y_i) (first on ties), the point farthest below the chord
    of a convex, rising curve: the increments of y are U(k) / sum U, so the gap grows while U(k) stays below
    its chunk mean and i* is the first index k whose U(k) rises above it. Indices 0..i*-1 run:
    N_exec = clip(i*, n_min, n_max); N_max when no gap is > 0 (U flat, decreasing, or all zero).
    """
    u = np.asarray(to_numpy(spread), dtype=np.float64)
    if u.ndim != 2:
        raise ValueError(f"spread must have shape (b, H), got {u.shape}")
    b, horizon = u.shape
    if not 1 <= n_min <= n_max <= horizon:
        raise ValueError(f"need 1 <= n_min <= n_max <= H={horizon}, got n_min={n_min}, n_max={n_max}")
    out = np.full(b, n_max, dtype=np.int64)
    c = np.concatenate([np.zeros((b, 1)), np.cumsum(u, axis=1)], axis=1)  # (b, H + 1)
    x = np.arange(horizon + 1) / horizon
    for j in np.flatnonzero(c[:, -1] > 0):
        gap = x - c[j] / c[j, -1]
        i = int(np.argmax(gap))
        if gap[i] > 0:
            out[j] = min(max(i, n_min), n_max)
    return out


@dataclass(frozen=True)
class SpreadConfig:
    """A multi-sample spread strategy."""

    samples: int
    """S, chunks sampled per query (>= 2); the query costs S x NFE."""
    mode: str
    """``"tau"`` (fixed threshold), ``"alpha"`` (mu + alpha sigma over a rolling window) or ``"elbow"``."""
    tau: float | None = None
    """The fixed threshold on U(k) (mode ``"tau"``), environment units squared, > 0."""
    alpha: float | None = None
    """Tolerance in window standard deviations (mode ``"alpha"``), >= 0."""
    window: int = 5
    """m, previous spread sequences in the rolling window (mode ``"alpha"``)."""
    n_min: int = 1
    """Minimum executed actions per query."""
    n_max: int | None = None
    """Maximum executed actions per query; None: H."""

    def __post_init__(self) -> None:
        require_int("samples", self.samples, low=2)
        if self.mode not in ("tau", "alpha", "elbow"):
            raise ValueError(f"mode must be 'tau', 'alpha' or 'elbow', got mode={self.mode!r}")
        if (self.mode == "tau") != (self.tau is not None) or (self.mode == "alpha") != (self.alpha is not None):
            raise ValueError(f"mode={self.mode!r} takes tau only with 'tau' and alpha only with 'alpha', "
                             f"got tau={self.tau!r}, alpha={self.alpha!r}")
        require_int("window", self.window, low=1)
        require_int("n_min", self.n_min, low=1)
        if self.n_max is not None:
            require_int("n_max", self.n_max, low=self.n_min)
        if self.mode != "elbow":  # DVACConfig validates tau > 0 / alpha >= 0, naming the field
            DVACConfig(**self.rule_config())

    def rule_config(self) -> dict[str, Any]:
        """The :class:`dvac.DVAC` fields of the thresholding modes."""
        return {"alpha": 2.0 if self.alpha is None else self.alpha, "tau": self.tau, "window": self.window,
                "n_min": self.n_min, "n_max": self.n_max}


class SpreadExecutor(ChunkExecutor):
    """Cut each chunk where S independent samples start to disagree (see the module docstring)."""

    def __init__(self, policy: ChunkPolicy, config: SpreadConfig, *, num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        if not isinstance(config, SpreadConfig):
            raise ValueError(f"config must be a SpreadConfig, got {type(config).__name__}")
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.config = config
        self.num_samples = config.samples
        self.rule = None if config.mode == "elbow" else DVAC(**config.rule_config(), num_envs=num_envs)

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        spread = sample_spread(output.samples)  # (b, H)
        horizon = spread.shape[1]
        n_max = horizon if self.config.n_max is None else self.config.n_max
        if n_max > horizon:
            raise ValueError(f"n_max must be <= the chunk size H={horizon}, got n_max={n_max}")
        if self.rule is None:
            n_exec, tau = elbow_length(spread, n_min=self.config.n_min, n_max=n_max), None
        else:
            decision = self.rule.decide_detailed(spread, env_ids)
            n_exec, tau = decision.n_exec, decision.tau
        return Plan(n_exec=n_exec, tau=tau, signals={"spread": spread})

    def _reset_strategy(self, env_ids: np.ndarray) -> None:
        if self.rule is not None:
            self.rule.reset(env_ids)

    def __repr__(self) -> str:
        return f"SpreadExecutor({self.config}, num_envs={self.num_envs})"


class SpreadFamily:
    """``spread-S<S>-tau<T>``, ``spread-S<S>-alpha<A>[-m<m>]``, ``spread-S<S>-elbow``, each with optional
    ``-nmin<n>`` / ``-nmax<n>``."""

    kind = "spread"
    role = DEPLOYABLE
    examples = ("spread-S4-tau0.01", "spread-S4-alpha2", "spread-S4-elbow", "spread-S8-alpha1-m3-nmin2-nmax12")
    syntax = ("'spread-S<S>-tau<T>', 'spread-S<S>-alpha<A>[-m<window>]' or 'spread-S<S>-elbow' "
              "(e.g. spread-S4-tau0.01), optionally -nmin<n> -nmax<n>")
    _pattern = re.compile(
        rf"^spread-S(\d+)-(?:tau(?P<tau>{NUMBER})|alpha(?P<alpha>{NUMBER})(?:-m(?P<m>\d+))?|(?P<elbow>elbow))"
        r"(?:-nmin(?P<nmin>\d+))?(?:-nmax(?P<nmax>\d+))?$"
    )

    def parse(self, name: str) -> SpreadConfig | None:
        m = self._pattern.match(name)
        if not m:
            return None
        mode = "tau" if m["tau"] else "alpha" if m["alpha"] else "elbow"
        return SpreadConfig(
            samples=int(m.group(1)), mode=mode,
            tau=float(m["tau"]) if m["tau"] else None,
            alpha=float(m["alpha"]) if m["alpha"] else None,
            window=int(m["m"]) if m["m"] else 5,
            n_min=int(m["nmin"]) if m["nmin"] else 1,
            n_max=int(m["nmax"]) if m["nmax"] else None,
        )

    def name(self, config: SpreadConfig) -> str:
        parts = [f"spread-S{config.samples}"]
        if config.mode == "tau":
            parts.append(f"tau{format_number(config.tau)}")
        elif config.mode == "alpha":
            parts.append(f"alpha{format_number(config.alpha)}")
            if config.window != 5:
                parts.append(f"m{config.window}")
        else:
            parts.append("elbow")
        if config.n_min != 1:
            parts.append(f"nmin{config.n_min}")
        if config.n_max is not None:
            parts.append(f"nmax{config.n_max}")
        return "-".join(parts)

    def strategy(self, config: SpreadConfig, chunk_size: int) -> dict[str, Any]:
        return {"kind": "spread", "samples": config.samples, "mode": config.mode, "tau": config.tau,
                "alpha": config.alpha, "window": config.window if config.mode == "alpha" else None,
                "n_min": config.n_min, "n_max": chunk_size if config.n_max is None else config.n_max,
                "executed_sample": 0, "spread_space": "environment actions",
                "cost": {"samples_per_query": config.samples, "nfe_per_query": f"{config.samples} * M"}}

    def check(self, config: SpreadConfig, chunk_size: int) -> None:
        if config.n_max is not None and config.n_max > chunk_size:
            raise ValueError(f"method {self.name(config)!r} has N_max={config.n_max} > the policy's chunk size H={chunk_size}")
        if config.n_min > chunk_size:
            raise ValueError(f"method {self.name(config)!r} has N_min={config.n_min} > the policy's chunk size H={chunk_size}")

    def needs(self, config: SpreadConfig) -> Needs:
        return Needs(samples=config.samples)

    def build(self, config: SpreadConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return SpreadExecutor(policy, config, num_envs=context.num_envs, record=context.record)
