"""Decision features at zero extra NFE: what a deployed policy has when it decides how much of a chunk to run.

Everything here is computed from the committed query's own output (its actions and V(k) profile) and from
the executor's own state (the rolling window of past V profiles, the previous plan's unexecuted remainder,
the episode step, the previous N_exec): no simulator, no extra network evaluation, no future. The same
functions feed the oracle-labelled decisions (``dvac.bench.decisions``) and the learned gate
(``dvac.execution.gate``), so the gate is fitted on exactly what it reads when deployed.

Vocabulary: b queried rows, chunk_size H, action dimension A. The window statistics follow the DVAC rule
(:mod:`dvac.rule`): mu and sigma of every scalar V(k) of the row's last ``window`` chunks, taken *before* the
current chunk joins; an empty window (the episode's first query) uses the current chunk's own values.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validate import require_float, require_int
from .speed import first_slow_index, planned_speed

__all__ = ["FEATURE_NAMES", "FeatureConfig", "decision_features", "window_stats", "FeatureTracker", "previous_remainders"]

FEATURE_NAMES = (
    "v_max", "v_argmax", "v_first_cross", "v_total", "v_max_z", "v_mean_z", "v_head4", "v_tail8",
    "speed_first_slow", "speed_mean", "gripper_flip", "plan_disagreement", "has_previous_plan", "step",
    "prev_n_exec",
)
"""Column order of :func:`decision_features`. Indices (``v_argmax``, ``v_first_cross``, ``speed_first_slow``,
``gripper_flip``) are chunk indices in [0, H]; H means "none in this chunk"."""

_SIGMA_FLOOR = 1e-12
"""sigma below this counts as this (a window of identical values): z-scores stay finite."""


@dataclass(frozen=True)
class FeatureConfig:
    """How the features read a chunk (the defaults match DVAC's paper rule and MetaWorld's action layout)."""

    alpha: float = 2.0
    """tau = mu + alpha * sigma of the window, for ``v_first_cross`` (DVAC's own default, >= 0)."""
    window: int = 5
    """m, past chunks whose V(k) form the window (>= 1)."""
    position_dims: int = 3
    """Leading action dims that are the commanded end-effector motion (the planned speed, >= 1)."""
    gripper_dim: int = -1
    """Action dim of the gripper command (its sign flip is ``gripper_flip``); -1 is the last."""

    def __post_init__(self) -> None:
        require_float("alpha", self.alpha, low=0.0)
        require_int("window", self.window, low=1)
        require_int("position_dims", self.position_dims, low=1)
        require_int("gripper_dim", self.gripper_dim, low=-1)

    def to_dict(self) -> dict[str, float | int]:
        return {"alpha": self.alpha, "window": self.window, "position_dims": self.position_dims,
                "gripper_dim": self.gripper_dim}


def window_stats(window_values: list[np.ndarray], current: np.ndarray) -> tuple[float, float]:
    """(mu, sigma) of every scalar of the window's V profiles (population std); the current (H,) profile's own
    when the window is empty."""
    values = np.concatenate([np.ravel(v) for v in window_values]) if window_values else np.ravel(current)
    return float(values.mean()), float(values.std())


def decision_features(actions: np.ndarray, variance: np.ndarray, *, window_mean: np.ndarray,
                      window_std: np.ndarray, previous: np.ndarray, previous_len: np.ndarray, step: np.ndarray,
                      prev_n_exec: np.ndarray, config: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """The features of b decisions, float64 (b, F) in :data:`FEATURE_NAMES` order.

    Args:
        actions: (b, H, A) the new chunk (environment units).
        variance: (b, H) its V(k) (the policy's normalized space).
        window_mean, window_std: (b,) mu and sigma of the row's window (:func:`window_stats`).
        previous: (b, H, A) the previous plan's unexecuted remainder, left-aligned (row i's first
            ``previous_len[i]`` entries are valid; the rest is ignored).
        previous_len: (b,) ints in [0, H]: 0 where there is no previous plan (the episode's first query, or
            a plan that ran out).
        step: (b,) control step of the decision in its episode. prev_n_exec: (b,) the previous chunk's N_exec
            (0 at the first query).
        config: :class:`FeatureConfig`.

    ``plan_disagreement`` is the mean over the overlap k < previous_len of ||new[k] - previous[k]|| (0 where
    there is no previous plan, with ``has_previous_plan`` 0). ``v_first_cross`` is the first k with
    V(k) > mu + alpha * sigma (DVAC executes k actions there). ``speed_first_slow`` is the first strict local
    minimum of the planned speed (:func:`dvac.execution.speed.first_slow_index`). ``gripper_flip`` is the first
    k whose gripper command has the other sign than k = 0 (0 counts as its own sign).
    """
    a = np.asarray(actions, dtype=np.float64)
    v = np.asarray(variance, dtype=np.float64)
    if a.ndim != 3 or v.shape != a.shape[:2]:
        raise ValueError(f"actions must be (b, H, A) and variance (b, H), got actions {a.shape}, variance {v.shape}")
    b, horizon, _ = a.shape
    prev = np.asarray(previous, dtype=np.float64)
    if prev.shape != a.shape:
        raise ValueError(f"previous must have the shape of actions {a.shape}, got {prev.shape}")
    cols = {}
    for name, x in (("window_mean", window_mean), ("window_std", window_std), ("previous_len", previous_len),
                    ("step", step), ("prev_n_exec", prev_n_exec)):
        cols[name] = np.asarray(x, dtype=np.float64).reshape(-1)
        if cols[name].shape != (b,):
            raise ValueError(f"{name} must have shape ({b},), got {np.shape(x)}")
    n_prev = cols["previous_len"].astype(np.int64)
    if (n_prev < 0).any() or (n_prev > horizon).any():
        raise ValueError(f"previous_len must be in [0, H={horizon}], got previous_len={n_prev.tolist()}")
    mu, sigma = cols["window_mean"], np.maximum(cols["window_std"], _SIGMA_FLOOR)
    tau = mu + config.alpha * cols["window_std"]
    above = v > tau[:, None]
    first_cross = np.where(above.any(axis=1), above.argmax(axis=1), horizon)
    speed = planned_speed(a, position_dims=config.position_dims)
    slow = first_slow_index(speed, threshold=None)
    grip = np.sign(a[:, :, config.gripper_dim])
    grip = np.where(grip == 0, 1.0, grip)
    flipped = grip != grip[:, :1]
    flip = np.where(flipped.any(axis=1), flipped.argmax(axis=1), horizon)
    overlap = np.arange(horizon)[None, :] < n_prev[:, None]  # (b, H)
    dist = np.linalg.norm(a - prev, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        disagreement = np.where(n_prev > 0, np.where(overlap, dist, 0.0).sum(axis=1) / np.maximum(n_prev, 1), 0.0)
    out = np.stack([
        v.max(axis=1), v.argmax(axis=1), first_cross, v.sum(axis=1), (v.max(axis=1) - mu) / sigma,
        (v.mean(axis=1) - mu) / sigma, v[:, :4].mean(axis=1), v[:, -8:].mean(axis=1),
        np.where(slow < 0, horizon, slow), speed.mean(axis=1), flip, disagreement, (n_prev > 0).astype(np.float64),
        cols["step"], cols["prev_n_exec"],
    ], axis=1).astype(np.float64)
    return out


class FeatureTracker:
    """The executor-side state the features read, per environment: the window of past V profiles and the
    previous N_exec. An executor calls :meth:`features` in its ``_plan`` (before the new chunk is adopted,
    so ``remainders`` is still the old plan's), then :meth:`commit` with the N_exec it chose, and
    :meth:`reset` at a new episode."""

    def __init__(self, num_envs: int, config: FeatureConfig = FeatureConfig()) -> None:
        self.num_envs = require_int("num_envs", num_envs, low=1)
        if not isinstance(config, FeatureConfig):
            raise ValueError(f"config must be a FeatureConfig, got {type(config).__name__}")
        self.config = config
        self._window: list[deque[np.ndarray]] = [deque(maxlen=config.window) for _ in range(num_envs)]
        self._prev_n = np.zeros(num_envs, dtype=np.int64)
        self._pending: dict[int, np.ndarray] = {}

    def reset(self, env_ids: np.ndarray) -> None:
        for env in np.asarray(env_ids, dtype=np.int64).reshape(-1):
            self._window[int(env)].clear()
            self._prev_n[int(env)] = 0
            self._pending.pop(int(env), None)

    def features(self, actions: np.ndarray, variance: np.ndarray, env_ids: np.ndarray,
                 remainders: list[np.ndarray], steps: np.ndarray) -> np.ndarray:
        """(b, F) features of the queried rows; ``remainders[j]``: (r_j, A) the old plan's unexecuted actions."""
        a = np.asarray(actions, dtype=np.float64)
        v = np.asarray(variance, dtype=np.float64)
        b, horizon, dim = a.shape
        mu, sigma = np.zeros(b), np.zeros(b)
        previous, n_prev = np.zeros_like(a), np.zeros(b, dtype=np.int64)
        for j, env in enumerate(np.asarray(env_ids, dtype=np.int64)):
            mu[j], sigma[j] = window_stats(list(self._window[int(env)]), v[j])
            r = np.asarray(remainders[j], dtype=np.float64).reshape(-1, dim) if np.size(remainders[j]) else np.zeros((0, dim))
            n_prev[j] = min(len(r), horizon)
            previous[j, :n_prev[j]] = r[:n_prev[j]]
            self._pending[int(env)] = v[j].copy()
        return decision_features(a, v, window_mean=mu, window_std=sigma, previous=previous, previous_len=n_prev,
                                 step=np.asarray(steps), prev_n_exec=self._prev_n[np.asarray(env_ids, dtype=np.int64)],
                                 config=self.config)

    def commit(self, env_ids: np.ndarray, n_exec: np.ndarray) -> None:
        """The rows' new chunks join their windows; their N_exec becomes the next decision's ``prev_n_exec``."""
        for env, n in zip(np.asarray(env_ids, dtype=np.int64), np.asarray(n_exec).reshape(-1), strict=True):
            self._window[int(env)].append(self._pending.pop(int(env)))
            self._prev_n[int(env)] = int(n)


def previous_remainders(executor: Any, env_ids: np.ndarray) -> list[np.ndarray]:
    """Per row of a :class:`~dvac.execution.ChunkExecutor` ``executor``, the unexecuted rest of the episode's previous plan, (r, A) ((0, A) before the episode's first
    adopted chunk: the queue then holds a stale or empty buffer, not a plan). Read it in ``_plan``, before the
    new chunk is adopted."""
    out = []
    for env in np.asarray(env_ids, dtype=np.int64):
        rest = executor._unexecuted(int(env))
        out.append(rest if executor.chunk_step[env] >= 0 else rest[:0])
    return out
