"""Variance-versus-phase statistics: replayed N_exec and V_total against the phase labels, label sanity."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from dvac._validate import require_int
from dvac.bench.analysis.run import Episode, Run, unique
from dvac.bench.phases import phase_segments
from dvac.bench.stats import correlation_degeneracy, neg_log10, point_biserial

__all__ = [
    "correlation_entry",
    "episode_vtotal_correlation",
    "log10_vtotal_by_phase",
    "vtotal_phase_distribution",
    "phase_change_near",
    "future_aligned_correlation",
    "phase_label_stats",
]


def correlation_entry(x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """``{"r", "p", "neg_log10_p", "n", "reason"}`` for a point-biserial correlation of x against phase y."""
    r, p = point_biserial(x, y)
    return {"r": r, "p": p, "neg_log10_p": neg_log10(p), "n": int(x.size), "reason": correlation_degeneracy(x, y)}


def episode_vtotal_correlation(episodes: Sequence[Episode]) -> list[dict[str, Any]]:
    """Per episode, the point-biserial correlation of ``V_total`` per call with the phase at the call.

    Returns:
        One dict per episode: ``{"task", "condition", "method", "seed", "r", "p", "neg_log10_p", "n",
        "reason", "mean_v_total"}``. Episodes that never (or always) operate give nan with a reason.
    """
    out = []
    for ep in episodes:
        entry = correlation_entry(ep.v_total, ep.call_phase)
        out.append({"task": ep.task, "condition": ep.condition, "method": ep.method, "seed": ep.seed, **entry,
                    "mean_v_total": float(ep.v_total.mean()) if ep.v_total.size else math.nan})
    return out


def log10_vtotal_by_phase(episodes: Sequence[Episode]) -> dict[str, dict[str, np.ndarray]]:
    """``log10 V_total`` per call split by phase, per task.

    Returns:
        ``{task: {"moving": (N0,), "operating": (N1,), "nonpositive": int count excluded}}``; calls with
        ``V_total <= 0`` have no logarithm and are counted, not plotted.
    """
    out: dict[str, dict[str, Any]] = {}
    for task in unique(ep.task for ep in episodes):
        eps = [ep for ep in episodes if ep.task == task]
        v = np.concatenate([ep.v_total for ep in eps])
        phase = np.concatenate([ep.call_phase for ep in eps])
        positive = v > 0
        logs = np.log10(np.where(positive, v, 1.0))
        out[task] = {
            "moving": logs[positive & (phase == 0)],
            "operating": logs[positive & (phase == 1)],
            "nonpositive": int(np.sum(~positive)),
        }
    return out


def _describe(values: np.ndarray) -> dict[str, Any]:
    if not values.size:
        return {"n": 0, "mean": math.nan, "min": math.nan, "q1": math.nan, "median": math.nan, "q3": math.nan, "max": math.nan}
    q = np.percentile(values, [0, 25, 50, 75, 100])
    return {"n": int(values.size), "mean": float(values.mean()), "min": float(q[0]), "q1": float(q[1]),
            "median": float(q[2]), "q3": float(q[3]), "max": float(q[4])}


def vtotal_phase_distribution(episodes: Sequence[Episode]) -> dict[str, dict[str, Any]]:
    """Quantiles of ``log10 V_total`` by phase per task: ``{task: {"moving": stats, "operating": stats, "nonpositive"}}``."""
    return {
        task: {"moving": _describe(d["moving"]), "operating": _describe(d["operating"]), "nonpositive": d["nonpositive"]}
        for task, d in log10_vtotal_by_phase(episodes).items()
    }


def phase_change_near(operating: np.ndarray, radius: int = 2) -> np.ndarray:
    """Whether a phase change lies within ``radius`` steps of each step.

    A change happens *at* step ``j >= 1`` when ``operating[j] != operating[j - 1]``; step ``s`` is flagged
    when some change ``j`` has ``|j - s| <= radius``.

    Args:
        operating: int (T,) phase labels.
        radius: half-width of the neighbourhood, >= 0.

    Returns:
        int8 (T,) flags.
    """
    radius = require_int("radius", radius, low=0)
    labels = np.asarray(operating).reshape(-1)
    changes = np.zeros(labels.shape[0], dtype=np.int64)
    if labels.size > 1:
        changes[1:] = labels[1:] != labels[:-1]
    # Sliding-window sum of change indicators over [s - radius, s + radius] via a cumulative sum.
    padded = np.concatenate([np.zeros(radius, dtype=np.int64), changes, np.zeros(radius, dtype=np.int64)])
    cumulative = np.concatenate([[0], np.cumsum(padded)])
    near = cumulative[2 * radius + 1 :] - cumulative[: -(2 * radius + 1)] > 0
    return near.astype(np.int8)


def future_aligned_correlation(episodes: Sequence[Episode], *, change_radius: int = 2) -> dict[str, Any]:
    """Correlate each chunk's ``V(k)`` with the phase ``k`` steps later (not in the paper).

    For a call at step ``t`` with variance ``V(0..H-1)``, the action at index ``k`` would run at step
    ``t + k``; pairs with ``t + k < steps`` are pooled over calls and episodes, per ``k``. Two targets:
    the phase at ``t + k`` (``r_phase``) and "a phase change within ``change_radius`` steps of ``t + k``"
    (``r_change``, see :func:`phase_change_near`).

    Returns:
        ``{"pooled": curves, "per_task": {task: curves}}`` with ``curves = {"k": [0..H-1], "r_phase",
        "p_phase", "r_change", "p_change", "n"}``, lists of length H (the largest chunk size among the
        episodes; shorter chunks contribute where defined). Undefined correlations are nan.
    """
    per_task = {task: _future_curves([ep for ep in episodes if ep.task == task], change_radius)
                for task in unique(ep.task for ep in episodes)}
    return {"pooled": _future_curves(episodes, change_radius), "per_task": per_task}


def _future_curves(episodes: Sequence[Episode], change_radius: int) -> dict[str, list[Any]]:
    horizon = max((ep.chunk_size for ep in episodes), default=0)
    # Flatten every valid (call, k) pair of every episode, then split by k.
    index_k, values = [np.zeros(0, dtype=np.int64)], [np.zeros(0)]
    phase_at, change_at = [np.zeros(0, dtype=np.int8)], [np.zeros(0, dtype=np.int8)]
    for ep in episodes:
        if not ep.call_steps.size:
            continue
        ks = np.arange(ep.chunk_size)
        target = ep.call_steps[:, None] + ks[None, :]  # (C, H): the step at which index k would run
        valid = target < ep.steps
        index_k.append(np.broadcast_to(ks, target.shape)[valid])
        values.append(ep.variance[valid])
        phase_at.append(ep.operating[target[valid]])
        change_at.append(phase_change_near(ep.operating, change_radius)[target[valid]])
    all_k, all_v = np.concatenate(index_k), np.concatenate(values)
    all_phase, all_change = np.concatenate(phase_at), np.concatenate(change_at)
    curves: dict[str, list[Any]] = {"k": list(range(horizon)), "r_phase": [], "p_phase": [], "r_change": [],
                                    "p_change": [], "n": []}
    for k in range(horizon):
        at_k = all_k == k
        r, p = point_biserial(all_v[at_k], all_phase[at_k])
        rc, pc = point_biserial(all_v[at_k], all_change[at_k])
        curves["r_phase"].append(r)
        curves["p_phase"].append(p)
        curves["r_change"].append(rc)
        curves["p_change"].append(pc)
        curves["n"].append(int(np.sum(at_k)))
    return curves


def phase_label_stats(run: Run) -> list[dict[str, Any]]:
    """Sanity table of the phase labels per task, over every episode of the run.

    Returns:
        Per task: ``{"task", "episodes", "steps", "fraction_operating", "segments_per_episode_mean",
        "episodes_without_operating"}``. A labeller that never (or always) fires shows up here first.
    """
    rows = []
    for task in run.tasks:
        eps = [ep for ep in run.all_episodes if ep.task == task]
        steps = sum(ep.steps for ep in eps)
        operating = sum(int(ep.operating.sum()) for ep in eps)
        segments = [len(phase_segments(ep.operating)) for ep in eps]
        rows.append({
            "task": task,
            "episodes": len(eps),
            "steps": steps,
            "fraction_operating": operating / steps if steps else math.nan,
            "segments_per_episode_mean": float(np.mean(segments)) if segments else math.nan,
            "episodes_without_operating": int(sum(s == 0 for s in segments)),
        })
    return rows
