"""BID, bidirectional decoding (Liu et al. 2024): of N sampled chunks, run the one that best continues the old plan.

Each query draws N chunks in one batched call (N x NFE) and executes a fixed n actions of the chosen one
(``bid-N4-n4``: N = 4 samples, fixed-4-like execution). The choice minimises

    backward coherence   B_s = sum_{k < r} w_k ||x_{s,k} - p_k||,   w_k = beta^k / sum_{j<r} beta^j
                         (p: the previous chunk's not-yet-executed actions, planned for the same steps t, t+1, ..;
                          r = min(H, len p); beta = ``decay``, BID's 0.99)
  + forward contrast     F_s = mean of the K smallest d(x_s, x_j), j != s  -  mean of the K smallest d(x_s, y_j)
                         (``-fwd`` only; y: N chunks of a weaker policy, an early checkpoint of the same training
                          run; d(x, y) = mean_k ||x_k - y_k||; K = max(1, N // 2))

Distances are Euclidean over the action dimensions, in environment units. Without a previous chunk (an
episode's first query) B_s = 0, so the backward-only variant runs sample 0 (= the single-sample chunk of the
same noise). Departures from the reference implementation, stated: no "mode" pre-filtering of the N samples
(with N = 4 it would keep one), and the weak policy is queried with the *same* noise as the strong one
(common random numbers: the contrast then reflects the two models, not two noise draws).

Cost: N x NFE per query (+ N x the weak model's NFE with ``-fwd``), all counted in ``nfe``; ``samples``
counts both models' chunks. Signals recorded per query: ``coherence`` (B_s), ``contrast`` (F_s, -fwd) and
``chosen`` (the sample index run).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._array import to_numpy
from .._validate import require_bool, require_float, require_int
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord, Plan
from .context import DEPLOYABLE, BuildContext, Needs
from .naming import NUMBER, format_number

__all__ = ["BIDConfig", "BIDExecutor", "BIDFamily", "backward_coherence", "forward_contrast"]


def backward_coherence(samples: np.ndarray, rest: np.ndarray, decay: float) -> np.ndarray:
    """B_s: samples (N, H, A), rest (r, A) -> (N,) float64; zeros when r = 0."""
    samples = np.asarray(samples, dtype=np.float64)
    n = min(samples.shape[1], len(rest))
    if n == 0:
        return np.zeros(samples.shape[0])
    weights = decay ** np.arange(n, dtype=np.float64)
    weights /= weights.sum()
    distance = np.linalg.norm(samples[:, :n] - np.asarray(rest[:n], dtype=np.float64)[None], axis=-1)  # (N, n)
    return distance @ weights


def _chunk_distance(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """d(x_i, y_j) = mean_k ||x_ik - y_jk||: x (N, H, A), y (M, H, A) -> (N, M)."""
    return np.linalg.norm(x[:, None] - y[None], axis=-1).mean(axis=-1)


def forward_contrast(strong: np.ndarray, weak: np.ndarray) -> np.ndarray:
    """F_s: strong (N, H, A), weak (N', H, A) -> (N,) float64 (see the module docstring), N >= 2."""
    strong = np.asarray(strong, dtype=np.float64)
    weak = np.asarray(weak, dtype=np.float64)
    n = strong.shape[0]
    k = max(1, n // 2)
    positive = _chunk_distance(strong, strong)
    positive[np.arange(n), np.arange(n)] = np.inf  # never one's own zero distance
    negative = _chunk_distance(strong, weak)
    return (np.sort(positive, axis=1)[:, :k].mean(axis=1)
            - np.sort(negative, axis=1)[:, :min(k, weak.shape[0])].mean(axis=1))


@dataclass(frozen=True)
class BIDConfig:
    """Bidirectional decoding."""

    samples: int
    """N, chunks sampled per query (>= 2)."""
    n: int = 4
    """Actions executed from the chosen chunk (a fixed horizon, >= 1, <= H)."""
    forward: bool = False
    """Add the forward contrast against a weak policy (the policy's ``weak_policy``)."""
    decay: float = 0.99
    """beta, the per-index decay of the backward-coherence weights, in (0, 1]."""

    def __post_init__(self) -> None:
        require_int("samples", self.samples, low=2)
        require_int("n", self.n, low=1)
        require_bool("forward", self.forward)
        require_float("decay", self.decay, positive=True, high=1.0)


class BIDExecutor(ChunkExecutor):
    """Run n actions of the most coherent of N samples (see the module docstring)."""

    counts_actions = True

    def __init__(self, policy: ChunkPolicy, config: BIDConfig, *, weak_policy: ChunkPolicy | None = None,
                 num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        if not isinstance(config, BIDConfig):
            raise ValueError(f"config must be a BIDConfig, got {type(config).__name__}")
        if config.forward and (weak_policy is None or not hasattr(weak_policy, "predict_chunk")):
            raise ValueError("BID with the forward contrast needs weak_policy, a chunk policy (an early checkpoint "
                             f"of the same training run), got {type(weak_policy).__name__}")
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.config = config
        self.num_samples = config.samples
        self.weak_policy = weak_policy if config.forward else None
        self._obs: Any = None

    def _check_latency(self, d: int, horizon: int | None) -> None:
        if self.config.n < d or (horizon is not None and self.config.n + d > horizon):
            raise ValueError(f"BID executes n={self.config.n} actions; with latency={d} it needs n >= d and n + d <= H")

    def _query(self, obs: Any, env_ids: np.ndarray) -> None:
        self._obs = obs  # the weak policy is queried on the same observations (and noise)
        try:
            super()._query(obs, env_ids)
        finally:
            self._obs = None

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        samples = np.asarray(to_numpy(output.samples))  # (b, N, H, A)
        b, n_samples, horizon = samples.shape[:3]
        if self.config.n > horizon:
            raise ValueError(f"n must be <= the chunk size H={horizon}, got n={self.config.n}")
        coherence = np.zeros((b, n_samples))
        for j, env in enumerate(env_ids):
            if self.policy_calls[env] > 0:
                coherence[j] = backward_coherence(samples[j], self._unexecuted(int(env)), self.config.decay)
        score = coherence.copy()
        signals: dict[str, Any] = {"coherence": coherence}
        if self.weak_policy is not None:
            weak_output = self.weak_policy.predict_chunk(self._obs, num_samples=n_samples)
            weak = np.asarray(to_numpy(weak_output.samples))
            if weak.shape != samples.shape:
                raise ValueError(f"weak_policy samples must have shape {samples.shape}, got {weak.shape}")
            contrast = np.stack([forward_contrast(samples[j], weak[j]) for j in range(b)])
            score += contrast
            signals["contrast"] = contrast
            self.nfe[env_ids] += int(weak_output.nfe)
            self.samples[env_ids] += n_samples
        chosen = np.argmin(score, axis=1)  # first on ties: sample 0 when nothing tells them apart
        signals["chosen"] = chosen
        return Plan(n_exec=np.full(b, self.config.n, dtype=np.int64), chunks=samples[np.arange(b), chosen],
                    signals=signals)

    def __repr__(self) -> str:
        return f"BIDExecutor({self.config}, num_envs={self.num_envs})"


class BIDFamily:
    """``bid-N<N>[-n<n>][-fwd][-decay<beta>]`` (canonical: ``bid-N4-n4``, ``bid-N4-n4-fwd``)."""

    kind = "bid"
    role = DEPLOYABLE
    examples = ("bid-N4-n4", "bid-N4-n4-fwd", "bid-N2-n8-decay0.9")
    syntax = "'bid-N<N>-n<n>' or 'bid-N<N>-n<n>-fwd' (e.g. bid-N4-n4), optionally -decay<beta>"
    _pattern = re.compile(rf"^bid-N(\d+)(?:-n(?P<n>\d+))?(?P<fwd>-fwd)?(?:-decay(?P<decay>{NUMBER}))?$")

    def parse(self, name: str) -> BIDConfig | None:
        m = self._pattern.match(name)
        if not m:
            return None
        return BIDConfig(samples=int(m.group(1)), n=int(m["n"]) if m["n"] else 4, forward=bool(m["fwd"]),
                         decay=float(m["decay"]) if m["decay"] else 0.99)

    def name(self, config: BIDConfig) -> str:
        parts = [f"bid-N{config.samples}", f"n{config.n}"]
        if config.forward:
            parts.append("fwd")
        if config.decay != 0.99:
            parts.append(f"decay{format_number(config.decay)}")
        return "-".join(parts)

    def strategy(self, config: BIDConfig, chunk_size: int) -> dict[str, Any]:
        return {"kind": "bid", "samples": config.samples, "n": config.n, "forward": config.forward,
                "decay": config.decay, "distance_space": "environment actions",
                "weak_policy": "early EMA checkpoint (<checkpoint>/weak), same noise" if config.forward else None,
                "cost": {"samples_per_query": config.samples * (2 if config.forward else 1),
                         "nfe_per_query": f"{config.samples} * M" + (f" + {config.samples} * M_weak" if config.forward else "")}}

    def check(self, config: BIDConfig, chunk_size: int) -> None:
        if config.n > chunk_size:
            raise ValueError(f"method {self.name(config)!r} executes n={config.n} > the policy's chunk size H={chunk_size}")

    def needs(self, config: BIDConfig) -> Needs:
        """The forward contrast needs the weak policy (the benchmark loads <checkpoint>/weak, saved with
        TrainConfig.weak_checkpoint_at)."""
        return Needs(weak_policy=config.forward, samples=config.samples)

    def build(self, config: BIDConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return BIDExecutor(policy, config, weak_policy=context.weak_policy, num_envs=context.num_envs,
                           record=context.record)
