"""Speed-based cuts (PACE-like): end each chunk at the first low-speed point of its own planned motion.

Training-free, zero extra NFE and no denoising information: it tells whether the variance adds anything
over the plan's geometry. Planned speed per chunk index k, over the first ``position_dims`` action dims:

    delta actions (MetaWorld: a[:3] is the commanded end-effector displacement per step):  s_k = ||a_k[:P]||, k < H
    absolute position actions (``-pos``: joint / pose targets):                          s_k = ||a_{k+1}[:P] - a_k[:P]||, k < H-1

The cut is the first slow index k* >= n_min - 1: s_k < threshold (``speed-thrT``) or the first strict local
minimum, s_{k-1} > s_k <= s_{k+1} (``speed-min``); the chunk runs through it, N_exec = k* + 1, and H when
there is none. The speeds of every call are recorded (signal ``speed``) so the offline replay can sweep T.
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

__all__ = ["SpeedCut", "SpeedConfig", "SpeedFamily", "planned_speed", "first_slow_index"]


def planned_speed(actions: np.ndarray, *, position_dims: int = 3, absolute: bool = False) -> np.ndarray:
    """Planned speed per chunk index: (b, H, A) -> (b, H) for delta actions, (b, H-1) for absolute positions."""
    pos = np.asarray(actions, dtype=np.float64)[..., : min(position_dims, actions.shape[-1])]
    if absolute:
        return np.linalg.norm(np.diff(pos, axis=-2), axis=-1)
    return np.linalg.norm(pos, axis=-1)


def first_slow_index(speed: np.ndarray, *, threshold: float | None, start: int = 0) -> np.ndarray:
    """(b,) int64: the first index k >= start with speed[k] < threshold (threshold None: the first strict local
    minimum speed[k-1] > speed[k] <= speed[k+1], 1 <= k <= K-2); -1 where there is none. ``speed``: (b, K)."""
    b, length = speed.shape
    if threshold is not None:
        slow = speed < threshold
    else:
        slow = np.zeros((b, length), dtype=bool)
        if length >= 3:
            slow[:, 1:-1] = (speed[:, :-2] > speed[:, 1:-1]) & (speed[:, 1:-1] <= speed[:, 2:])
    slow[:, : max(start, 0)] = False
    return np.where(slow.any(axis=1), slow.argmax(axis=1), -1).astype(np.int64)


class SpeedCut(ChunkExecutor):
    """Cut each chunk at the first low-speed point of its planned motion (see the module docstring)."""

    def __init__(self, policy: ChunkPolicy, threshold: float | None = None, *, absolute: bool = False,
                 position_dims: int = 3, n_min: int = 1, num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.threshold = None if threshold is None else require_float("threshold", threshold, positive=True)
        self.absolute = bool(absolute)
        self.position_dims = require_int("position_dims", position_dims, low=1)
        self.n_min = require_int("n_min", n_min, low=1)

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        actions = to_numpy(output.actions)
        horizon = actions.shape[1]
        if self.n_min > horizon:
            raise ValueError(f"n_min must be <= the chunk size H={horizon}, got n_min={self.n_min}")
        speed = planned_speed(actions, position_dims=self.position_dims, absolute=self.absolute)
        k = first_slow_index(speed, threshold=self.threshold, start=self.n_min - 1)
        n_exec = np.where(k >= 0, np.clip(k + 1, self.n_min, horizon), horizon).astype(np.int64)
        return Plan(n_exec=n_exec, tau=None if self.threshold is None else np.full(len(env_ids), self.threshold),
                    signals={"speed": speed})

    def __repr__(self) -> str:
        how = "local-min" if self.threshold is None else f"threshold={self.threshold}"
        return f"SpeedCut({how}, absolute={self.absolute}, n_min={self.n_min}, num_envs={self.num_envs})"


@dataclass(frozen=True)
class SpeedConfig:
    """A speed-based cut."""

    threshold: float | None = None
    """Cut at the first planned speed below this (> 0); None cuts at the first local minimum of speed."""
    absolute: bool = False
    """True for absolute position actions (speed = ||a_{k+1} - a_k||); False for delta actions (speed = ||a_k||)."""
    position_dims: int = 3
    """P, the leading action dimensions that are positions (MetaWorld: xyz; the gripper is excluded)."""
    n_min: int = 1
    """Minimum executed actions."""

    def __post_init__(self) -> None:
        if self.threshold is not None:
            require_float("threshold", self.threshold, positive=True)
        if not isinstance(self.absolute, bool):
            raise ValueError(f"absolute must be True or False, got absolute={self.absolute!r}")
        for name in ("position_dims", "n_min"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {name}={getattr(self, name)!r}")


class SpeedFamily:
    """``speed-thr<T>`` / ``speed-min``."""

    kind = "speed"
    role = DEPLOYABLE
    syntax = "'speed-thrT' or 'speed-min' (e.g. speed-thr0.05), optionally with -pos -dims<P> -nmin<n>"
    examples = ("speed-min", "speed-thr0.05", "speed-thr0.1-pos-dims7-nmin2")
    _head = re.compile(rf"^speed-(?:thr({NUMBER})|min)$")

    def parse(self, name: str) -> SpeedConfig | None:
        if not name.startswith("speed-"):
            return None
        options: dict[str, Any] = {}
        if m := re.search(r"-dims(\d+)(?=-|$)", name):
            options["position_dims"] = int(m.group(1))
        if m := re.search(r"-nmin(\d+)(?=-|$)", name):
            options["n_min"] = int(m.group(1))
        if re.search(r"-pos(?=-|$)", name):
            options["absolute"] = True
        head = re.sub(r"-(dims\d+|nmin\d+|pos)(?=-|$)", "", name)
        m = self._head.match(head)
        if not m:
            return None
        return SpeedConfig(threshold=None if m.group(1) is None else float(m.group(1)), **options)

    def name(self, config: SpeedConfig) -> str:
        parts = ["speed-min" if config.threshold is None else f"speed-thr{format_number(config.threshold)}"]
        if config.absolute:
            parts.append("pos")
        if config.position_dims != 3:
            parts.append(f"dims{config.position_dims}")
        if config.n_min != 1:
            parts.append(f"nmin{config.n_min}")
        return "-".join(parts)

    def strategy(self, config: SpeedConfig, chunk_size: int) -> dict[str, Any]:
        return {"kind": self.kind, "threshold": config.threshold, "local_min": config.threshold is None,
                "absolute": config.absolute, "position_dims": config.position_dims, "n_min": config.n_min}

    def check(self, config: SpeedConfig, chunk_size: int) -> None:
        if config.n_min > chunk_size:
            raise ValueError(f"method {self.name(config)!r} has n_min={config.n_min} > the policy's chunk size H={chunk_size}")

    def needs(self, config: SpeedConfig) -> Needs:
        return Needs()

    def build(self, config: SpeedConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return SpeedCut(policy, config.threshold, absolute=config.absolute, position_dims=config.position_dims,
                        n_min=config.n_min, num_envs=context.num_envs, record=context.record)
