"""Calibrate DVAC from recorded traces: the alpha (or fixed tau) whose replayed mean N_exec meets a target.

``dvac calibrate TRACE_DIR --target-exec-len K`` (or ``--target-replans N``) replays candidate settings
offline (:func:`~dvac.bench.analysis.offline_replay.replay`: per episode a fresh :class:`dvac.DVAC`
decides on every recorded call's V(0..H-1) in order) and picks the one whose mean executed length is
closest to the target. The search is exact on the replay: for a fixed window the threshold of every
call grows with alpha (tau = mu + alpha * sigma, sigma >= 0) and N_exec grows with tau, and the window
holds recorded variances, not decisions, so the replayed mean N_exec is a non-decreasing step function
of alpha (of tau) and bisection finds the step nearest the target.

Replans per episode are estimated as an episode's recorded steps over its replayed mean N_exec (the
calls the setting would need to cover the same steps), averaged over episodes.

CAVEAT (also in every result): offline replay decides at the RECORDED states. Online, the executed
lengths decide which states get a call, so a setting run online reaches other states and, in general,
another mean N_exec; treat the calibrated value as a starting point and check it online.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvac.bench.analysis.offline_replay import ReplaySettings, replay
from dvac.bench.analysis.run import Episode, Run, select_episodes, unique
from dvac.rule import DVACConfig

__all__ = ["CALIBRATION_NOTE", "CalibrationPoint", "Calibration", "calibrate", "format_curve"]

CALIBRATION_NOTE = (
    "Offline replay decides at the recorded states: online, the executed lengths decide which states get "
    "a call, so the calibrated setting reaches other states there and its mean N_exec may differ. "
    "Replans per episode = recorded steps / replayed mean N_exec. Check the setting online."
)

MODES = ("alpha", "tau")
ALPHA_CURVE = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 7.0, 10.0, 14.0, 20.0)
"""The alpha grid of the curve (searched in [0, 20]: past ~20 window standard deviations nothing is cut)."""
CURVE_POINTS = 15
"""Fixed-tau grid points, log-spaced from half the smallest to twice the largest recorded V(k) > 0."""
BISECTION_STEPS = 40


@dataclass(frozen=True)
class CalibrationPoint:
    """One replayed setting: its value and what it executes on the traces."""

    value: float
    """alpha (adaptive mode) or tau (fixed mode)."""
    mean_n_exec: float
    """Mean replayed N_exec over every recorded call."""
    replans_per_episode: float
    """Mean over episodes of recorded steps / the episode's replayed mean N_exec."""


@dataclass(frozen=True)
class Calibration:
    """The chosen setting, the curve it was chosen from, and what the traces were."""

    mode: str
    """"alpha" (adaptive threshold) or "tau" (fixed threshold)."""
    target: str
    """"exec_len" or "replans"."""
    target_value: float
    config: DVACConfig
    """The chosen setting: ``dvac.DVACConfig(**config.to_dict())`` is the rule to run."""
    chosen: CalibrationPoint
    curve: tuple[CalibrationPoint, ...]
    """Settings on a grid over the searched range (for printing), sorted by value."""
    reachable: tuple[float, float]
    """The smallest and largest target quantity any setting of the range gives on these traces."""
    episodes: int
    calls: int
    methods: tuple[str, ...]
    note: str = CALIBRATION_NOTE

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode, "target": self.target, "target_value": self.target_value,
            "config": self.config.to_dict(), "chosen": vars(self.chosen),
            "curve": [vars(p) for p in self.curve], "reachable": list(self.reachable),
            "episodes": self.episodes, "calls": self.calls, "methods": list(self.methods), "note": self.note,
        }


def _evaluate(episodes: Sequence[Episode], settings: ReplaySettings) -> CalibrationPoint:
    result = replay(episodes, settings)
    pooled = np.concatenate(result.n_exec) if result.n_exec else np.zeros(0)
    per_episode = [ep.steps / float(n.mean()) for ep, n in zip(episodes, result.n_exec, strict=True) if n.size]
    return CalibrationPoint(
        value=float(settings.alpha if settings.adaptive else settings.tau),
        mean_n_exec=float(pooled.mean()) if pooled.size else math.nan,
        replans_per_episode=float(np.mean(per_episode)) if per_episode else math.nan,
    )


def _round(value: float, digits: int) -> tuple[float, float]:
    """``value`` rounded down and up to ``digits`` significant digits."""
    if value == 0 or not math.isfinite(value):
        return (value, value)
    scale = 10.0 ** (math.floor(math.log10(abs(value))) - digits + 1)
    return (float(f"{math.floor(value / scale) * scale:.{digits}g}"), float(f"{math.ceil(value / scale) * scale:.{digits}g}"))


def calibrate(
    run: Run | Sequence[Episode],
    *,
    target_exec_len: float | None = None,
    target_replans: float | None = None,
    mode: str = "alpha",
    methods: Sequence[str] | None = None,
    base: Mapping[str, Any] | None = None,
) -> Calibration:
    """Choose alpha (``mode="alpha"``) or tau (``mode="tau"``) whose replayed mean N_exec meets the target.

    Args:
        run: a loaded run / trace directory, or its episodes.
        target_exec_len: the mean executed length K wanted (1 <= K <= the largest chunk size H).
        target_replans: the policy calls per episode N wanted (> 0); give exactly one of the two targets.
        mode: "alpha" (the scale-adaptive threshold) or "tau" (a fixed threshold).
        methods: whose traces to use (with a ``Run``); default as ``dvac analyze``: the fixed-horizon
            traces if any, else every trace.
        base: the other DVAC fields (``tail``, ``window``, ``n_min``, ``n_max``); default: the traces'
            own DVAC strategy where all of them agree on it, else the paper's.

    Returns:
        A :class:`Calibration`; its ``config`` is the chosen :class:`dvac.DVACConfig` (the value with the
        fewest significant digits, 2 to 9, among the closest to the target; the numbers reported are
        that value's own).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}, got mode={mode!r}")
    if (target_exec_len is None) == (target_replans is None):
        raise ValueError("give exactly one of target_exec_len and target_replans, got "
                         f"target_exec_len={target_exec_len!r}, target_replans={target_replans!r}")
    episodes = _calibration_episodes(run, methods)
    target_name, target = _checked_target(target_exec_len, target_replans, max(ep.chunk_size for ep in episodes))
    fields = dict(_base_fields(episodes) if base is None else base)
    unknown = sorted(set(fields) - {"tail", "window", "n_min", "n_max"})
    if unknown:
        raise ValueError(f"base may set tail, window, n_min and n_max only, got {unknown}")
    search = _Search(episodes, mode, fields, target_name)
    goal = target if target_name == "exec_len" else -target
    grid = search.grid()
    curve = [search.evaluate(v) for v in grid]
    lo_x, hi_x = search.bracket(grid, [search.score(p) for p in curve], goal)
    value, chosen = search.shortest_closest(lo_x, hi_x, goal)
    return Calibration(
        mode=mode, target=target_name, target_value=target, config=DVACConfig(**search.settings(value).to_dict()),
        chosen=chosen,
        curve=tuple(sorted([p for p in curve if p.value != chosen.value] + [chosen], key=lambda p: p.value)),
        reachable=_reachable(curve, target_name), episodes=len(episodes),
        calls=int(sum(ep.n_exec.size for ep in episodes)), methods=tuple(unique(ep.method for ep in episodes)),
    )


def _calibration_episodes(run: Run | Sequence[Episode], methods: Sequence[str] | None) -> tuple[Episode, ...]:
    """The episodes to calibrate on: those of ``methods`` (see :func:`calibrate`) with a recorded call."""
    episodes = tuple(select_episodes(run, methods) if isinstance(run, Run) else run)
    episodes = tuple(ep for ep in episodes if ep.n_exec.size)
    if not episodes:
        where = f" at {str(run.run_dir)!r}" if isinstance(run, Run) else ""
        raise ValueError(f"nothing to calibrate on: the traces{where} hold no episode with a recorded policy call")
    return episodes


def _checked_target(target_exec_len: float | None, target_replans: float | None, horizon: int) -> tuple[str, float]:
    """``("exec_len" | "replans", target)`` from the one target given, checked against the chunk size H."""
    target_name = "exec_len" if target_exec_len is not None else "replans"
    target = float(target_exec_len if target_exec_len is not None else target_replans)
    if not math.isfinite(target) or target <= 0 or (target_name == "exec_len" and not 1 <= target <= horizon):
        bound = f"1 <= target_exec_len <= H={horizon}" if target_name == "exec_len" else "target_replans > 0"
        raise ValueError(f"the target must be a finite number with {bound}, got target_{target_name}={target!r}")
    return target_name, target


@dataclass(frozen=True)
class _Search:
    """One calibration's search space: the replayed episodes, the mode, the fixed DVAC fields, the target kind.

    The search runs on a coordinate x: alpha itself in mode "alpha", log(tau) in mode "tau".
    """

    episodes: tuple[Episode, ...]
    mode: str
    fields: dict[str, Any]
    target_name: str

    def settings(self, value: float) -> ReplaySettings:
        if self.mode == "alpha":
            return ReplaySettings(alpha=float(value), tau=None, **self.fields)
        return ReplaySettings(alpha=None, tau=float(value), **self.fields)

    def evaluate(self, value: float) -> CalibrationPoint:
        return _evaluate(self.episodes, self.settings(value))

    def score(self, point: CalibrationPoint) -> float:
        """The quantity matched to the goal, non-decreasing in the setting's value."""
        return point.mean_n_exec if self.target_name == "exec_len" else -point.replans_per_episode

    def to_x(self, value: float) -> float:
        return value if self.mode == "alpha" else math.log(value)

    def from_x(self, x: float) -> float:
        return x if self.mode == "alpha" else math.exp(x)

    def grid(self) -> list[float]:
        """The curve's settings: :data:`ALPHA_CURVE`, or :data:`CURVE_POINTS` log-spaced taus."""
        if self.mode == "alpha":
            return list(ALPHA_CURVE)
        low, high = _tau_range(self.episodes)
        return [math.exp(x) for x in np.linspace(math.log(low), math.log(high), CURVE_POINTS)]

    def bracket(self, grid: Sequence[float], scores: Sequence[float], goal: float) -> tuple[float, float]:
        """``(lo_x, hi_x)``: bisection between the last grid point below the goal and the next one (scores
        are monotone); both ends at the nearer end of the grid when the goal lies outside it."""
        below = [i for i, s in enumerate(scores) if s < goal]
        if not below:
            return self.to_x(grid[0]), self.to_x(grid[0])
        if below[-1] == len(grid) - 1:
            return self.to_x(grid[-1]), self.to_x(grid[-1])
        lo_x, hi_x = self.to_x(grid[below[-1]]), self.to_x(grid[below[-1] + 1])
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo_x + hi_x)
            if self.score(self.evaluate(self.from_x(mid))) < goal:
                lo_x = mid
            else:
                hi_x = mid
        return lo_x, hi_x

    def shortest_closest(self, lo_x: float, hi_x: float, goal: float) -> tuple[float, CalibrationPoint]:
        """Short values near both ends of the final bracket; the closest to the goal wins, the shortest on ties."""
        candidates: dict[float, int] = {}
        for digits in (2, 3, 4, 6, 9):
            for x in (lo_x, hi_x):
                for value in _round(self.from_x(x), digits):
                    if (self.mode == "alpha" and value >= 0) or value > 0:
                        candidates.setdefault(value, digits)
        points = {c: self.evaluate(c) for c in sorted(candidates)}
        value = min(points, key=lambda c: (abs(self.score(points[c]) - goal), candidates[c], c))
        return value, points[value]


def _reachable(curve: Sequence[CalibrationPoint], target: str) -> tuple[float, float]:
    values = [p.mean_n_exec if target == "exec_len" else p.replans_per_episode for p in curve]
    return (float(min(values)), float(max(values)))


def _tau_range(episodes: Sequence[Episode]) -> tuple[float, float]:
    """Fixed taus from half the smallest to twice the largest recorded V(k) > 0 (all of N_min .. N_max)."""
    values = np.concatenate([ep.variance.reshape(-1) for ep in episodes])
    values = values[np.isfinite(values) & (values > 0)]
    if not values.size:
        raise ValueError("mode='tau' needs recorded variances > 0; every recorded V(k) is 0 (use mode='alpha')")
    return float(values.min()) / 2.0, float(values.max()) * 2.0


def _base_fields(episodes: Sequence[Episode]) -> dict[str, Any]:
    """tail/window/n_min/n_max of the traces' DVAC strategy when every DVAC trace agrees, else {}."""
    found = unique(tuple((k, ep.strategy.get(k)) for k in ("tail", "window", "n_min", "n_max"))
                   for ep in episodes if ep.kind == "dvac")
    if len(found) != 1:
        return {}
    return {k: v for k, v in found[0] if v is not None or k == "n_max"}


def format_curve(calibration: Calibration) -> str:
    """The curve as a fixed-width table, the chosen row marked, with the caveat."""
    name = calibration.mode
    lines = [f"{name:>12s} {'mean N_exec':>12s} {'replans/episode':>16s}"]
    for p in calibration.curve:
        mark = "  <- chosen" if p is calibration.chosen else ""
        lines.append(f"{p.value:12.4g} {p.mean_n_exec:12.3f} {p.replans_per_episode:16.2f}{mark}")
    lo, hi = calibration.reachable
    target = "mean N_exec" if calibration.target == "exec_len" else "replans/episode"
    lines.append(f"target {target} = {calibration.target_value:g}; chosen {name} = {calibration.chosen.value:g} "
                 f"gives {calibration.chosen.mean_n_exec:.3f} (replans/episode {calibration.chosen.replans_per_episode:.2f}); "
                 f"reachable on these traces: {lo:.3g} .. {hi:.3g}")
    if not lo <= calibration.target_value <= hi:
        other = "tau" if name == "alpha" else "alpha"
        lines.append(f"the target is outside what mode={name} reaches on these traces: the nearest end was "
                     f"chosen (try --mode {other})")
    lines.append(f"({calibration.episodes} episodes, {calibration.calls} recorded calls of {list(calibration.methods)}) "
                 + calibration.note)
    return "\n".join(lines)
