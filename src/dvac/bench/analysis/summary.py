"""Per-unit summary numbers (``summary.json``): success with CIs, replans, cost-frontier and null-model gaps,
paired McNemar tests with Holm-adjusted p, the paper-style table against a default fixed baseline, task time."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from dvac._validate import require_float
from dvac.bench.analysis.choice_window import choice_window_summary
from dvac.bench.analysis.frontier import (
    AXES,
    AXIS_LABELS,
    DEFAULT_BASELINE,
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_RESAMPLES,
    DEFAULT_SPLITS,
    HEADLINE_AXIS,
    case_data,
    case_frontier,
    pool_cases,
)
from dvac.bench.analysis.reaction import reaction_summary
from dvac.bench.analysis.run import Run, unique
from dvac.bench.stats import holm_adjust, paired_breakdown, wilson_interval
from dvac.execution import FIXED, kind_role
from dvac.rundir import UnitKey

__all__ = ["DEFAULT_LATENCY_S", "FRONTIER_METHOD", "task_time_s", "summarize", "latency_table", "case_key", "case_title", "task_cell",
           "frontier_cases", "calibration_rows", "XFIT_METHOD"]

DEFAULT_LATENCY_S = 0.1
"""Hypothetical policy latency for the latency-aware task time: roughly a pi0-sized model per call."""


def task_time_s(
    steps: np.ndarray | float, policy_calls: np.ndarray | float, *, control_period_s: float, latency_s: float
) -> np.ndarray:
    """Latency-aware task time: ``steps * control_period_s + policy_calls * latency_s``.

    Args:
        steps: shape ``(E,)`` (or scalar) env steps per episode.
        policy_calls: shape ``(E,)`` (or scalar) policy calls per episode.
        control_period_s: seconds of robot time per env step (> 0).
        latency_s: seconds per policy call, during which the robot waits (>= 0).

    Returns:
        float64 array of shape ``(E,)``: wall-clock seconds if every replan blocks execution.
    """
    control_period_s = require_float("control_period_s", control_period_s, positive=True)
    latency_s = require_float("latency_s", latency_s, low=0.0)
    return np.asarray(steps, dtype=np.float64) * control_period_s + np.asarray(policy_calls, dtype=np.float64) * latency_s


FRONTIER_METHOD = (
    "frontier gap = success - fixed-horizon frontier at the method's own mean cost (upper envelope of the "
    "fixed-N points, linear in log cost; below the cheapest horizon: extrapolated at its success); null gap = "
    "success - the random-length curve at the method's own mean N_exec (linear in log N_exec, no envelope). "
    "95 % CIs: paired bootstrap over layout seeds (the same resampled seeds for every method of a case; every "
    "fixed point, the envelope and the null curve recomputed in each resample; percentile interval)."
)
XFIT_METHOD = (
    f"cross-fitted frontier gap = the mean over {DEFAULT_SPLITS} random half-splits of the layout seeds, read both "
    "ways, of (success on one half - the frontier on that half through the fixed horizons on the other half's "
    "envelope, at the method's cost on that half); the envelope's own maximum over noisy points no longer sets "
    "the bar, so a fixed horizon on the true frontier reads ~0 instead of < 0. Its calibration: the fixed "
    "horizons' own gaps (``calibration``), which should be ~0 on the frontier and < 0 off it."
)
_AXIS_SUFFIX = {"calls": "", "nfe": "_nfe", "calls_per_100_steps": "_per_100_steps"}
"""Row field suffix of each cost axis: ``frontier_gap`` (calls, the headline), ``frontier_gap_nfe``, ..."""


def _frontier_fields(case: Mapping[str, Any] | None, method: str) -> dict[str, Any]:
    """The frontier and null-gap columns of one summary row (nulls when the case has no fixed/random points)."""
    entry = case["methods"].get(method) if case else None
    fields: dict[str, Any] = {"frontier_cost_axis": AXIS_LABELS[HEADLINE_AXIS]}
    for axis in AXES:
        f = entry["frontier"][axis] if entry else None
        suffix = _AXIS_SUFFIX[axis]
        fields[f"frontier_gap{suffix}"] = f["gap"] if f else None
        fields[f"frontier_gap{suffix}_ci95"] = f["ci95"] if f else None
        if axis == HEADLINE_AXIS:
            fields["frontier_success_at_cost"] = f["success_at_cost"] if f else None
            fields["frontier_position"] = f["position"] if f else None
            fields["frontier_extrapolated"] = (f["position"] == "below") if f and f["position"] else None
    xfit = entry.get("xfit") if entry else None
    fields["frontier_gap_xfit"] = xfit["gap"] if xfit else None
    fields["frontier_gap_xfit_ci95"] = xfit["ci95"] if xfit else None
    null = entry["null"] if entry else None
    fields.update({"null_gap": null["gap"] if null else None, "null_gap_ci95": null["ci95"] if null else None,
                   "null_success_at_n_exec": null["success_at_n_exec"] if null else None,
                   "null_extrapolated": (null["position"] != "within") if null and null["position"] else None})
    return fields


def _unit_row(run: Run, key: UnitKey) -> dict[str, Any]:
    eps = run.episodes[key]
    n = len(eps)
    successes = sum(ep.success for ep in eps)
    lo, hi = wilson_interval(successes, n)
    exec_all = np.concatenate([ep.exec_lengths for ep in eps]) if eps else np.zeros(0)
    steps = np.array([ep.steps for ep in eps], dtype=np.float64)
    calls = np.array([ep.policy_calls for ep in eps], dtype=np.float64)
    if math.isfinite(run.control_period_s) and math.isfinite(run.policy_latency_s):
        times = task_time_s(steps, calls, control_period_s=run.control_period_s, latency_s=run.policy_latency_s)
        time_mean = float(times.mean())
    else:
        time_mean = math.nan
    return {
        "task": key.task,
        "condition": key.condition,
        "method": key.method,
        "train_seed": key.train_seed,
        "kind": eps[0].kind,
        "episodes": n,
        "success_rate": successes / n,
        "success_ci95": [lo, hi],
        "replans_mean": float(calls.mean()),
        "steps_mean": float(steps.mean()),
        "nfe_mean": float(np.mean([ep.nfe for ep in eps])),
        # Ratio of sums: a failure's long episode counts by its length, not as one more episode.
        "calls_per_100_steps": float(100.0 * calls.sum() / steps.sum()) if steps.sum() > 0 else math.nan,
        # Pooled over every call of the unit: the average chunk prefix a call actually ran.
        "exec_len_mean": float(exec_all.mean()) if exec_all.size else math.nan,
        "task_time_s_mean": time_mean,
    }


def case_key(row: Mapping[str, Any]) -> tuple[str, str, int]:
    """(task, condition, train_seed) of a summary row, paired row or frontier case."""
    return (row["task"], row["condition"], int(row.get("train_seed", 0)))


def case_title(row: Mapping[str, Any], summary: Mapping[str, Any]) -> str:
    """``task / condition`` of a row or case, with its training seed when the run has several."""
    title = f"{row['task']} / {row['condition']}"
    return f"{title} / train seed {row.get('train_seed', 0)}" if len(summary.get("train_seeds", ())) > 1 else title


def task_cell(row: Mapping[str, Any], summary: Mapping[str, Any]) -> str:
    """A table's task cell: the task, with the row's training seed when the run has several."""
    seeded = len(summary.get("train_seeds", ())) > 1
    return f"{row['task']} (train seed {row.get('train_seed', 0)})" if seeded else row["task"]


def _seed_pooled_rows(run: Run) -> list[dict[str, Any]]:
    """Per (task, condition, method), success over the episodes of every training seed (each seed's policy is
    one draw of the recipe, so these rows answer for the recipe, the per-seed rows for one trained policy)."""
    rows = []
    for task, condition, method in unique((k.task, k.condition, k.method) for k in run.units):
        keys = [k for k in run.units if (k.task, k.condition, k.method) == (task, condition, method)]
        eps = [ep for k in keys for ep in run.episodes[k]]
        successes = sum(ep.success for ep in eps)
        lo, hi = wilson_interval(successes, len(eps))
        rows.append({"task": task, "condition": condition, "method": method, "kind": eps[0].kind,
                     "train_seeds": [k.train_seed for k in keys], "episodes": len(eps),
                     "success_rate": successes / len(eps), "success_ci95": [lo, hi],
                     "per_seed_success": [sum(ep.success for ep in run.episodes[k]) / len(run.episodes[k])
                                          for k in keys],
                     "replans_mean": float(np.mean([ep.policy_calls for ep in eps]))})
    return rows


def _pooled_by_train_seed(cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per training seed, the gaps pooled over that seed's cases (:func:`pool_cases`): one trained policy per
    case, so a gap that holds at every seed is the recipe's, one that holds at one seed may be that policy's."""
    seeds = unique(int(c["train_seed"]) for c in cases)
    return [{"train_seed": s, "pooled": pool_cases([c for c in cases if int(c["train_seed"]) == s])} for s in seeds]


def _paired_rows(run: Run) -> list[dict[str, Any]]:
    rows = []
    for case in unique(key.case for key in run.units):
        task, condition, train_seed = case
        keys = [k for k in run.units if k.case == case]
        dvac_keys = [k for k in keys if run.episodes[k][0].kind == "dvac"]
        fixed_keys = [k for k in keys if run.episodes[k][0].role == FIXED]
        for dk in dvac_keys:
            dvac_by_seed = {ep.seed: ep.success for ep in run.episodes[dk]}
            for fk in fixed_keys:
                base_by_seed = {ep.seed: ep.success for ep in run.episodes[fk]}
                seeds = sorted(dvac_by_seed.keys() & base_by_seed.keys())  # identical seeds only
                if not seeds:
                    continue
                out = paired_breakdown([dvac_by_seed[s] for s in seeds], [base_by_seed[s] for s in seeds])
                rows.append({
                    "task": task,
                    "condition": condition,
                    "train_seed": train_seed,
                    "dvac_method": dk.method,
                    "baseline_method": fk.method,
                    "n_pairs": len(seeds),
                    "both": out["both"],
                    "baseline_only": out["b_only"],
                    "dvac_only": out["a_only"],
                    "neither": out["neither"],
                    "p_value": out["p_value"],
                })
    # Holm's step-down over the whole family of paired tests in the run (every DVAC x fixed pair, every case).
    for row, p_holm in zip(rows, holm_adjust([r["p_value"] for r in rows]), strict=True):
        row["p_holm"] = float(p_holm)
    return rows


def calibration_rows(pooled: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The measuring stick's calibration: per fixed horizon, its own envelope gap (biased below 0 by the
    maximum over noisy points) and cross-fitted gap, pooled over the cases it ran in (from :func:`pool_cases`)."""
    rows = []
    for p in pooled:
        if kind_role(p["kind"]) != FIXED:
            continue
        env, xfit = p["frontier"][HEADLINE_AXIS], p.get("xfit")
        rows.append({"method": p["method"], "cases": p["cases"],
                     "envelope_gap": env["gap"] if env else None, "envelope_gap_ci95": env["ci95"] if env else None,
                     "xfit_gap": xfit["gap"] if xfit else None, "xfit_gap_ci95": xfit["ci95"] if xfit else None})
    return rows


def frontier_cases(run: Run, *, resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_BOOTSTRAP_SEED,
                   baseline: str = DEFAULT_BASELINE) -> list[dict[str, Any]]:
    """:func:`~dvac.bench.analysis.frontier.case_frontier` of every case (task, condition, training seed) of
    the run, in report order (each keeps its ``boot`` arrays; :func:`summarize` drops them)."""
    cases = []
    for task, condition, train_seed in unique(key.case for key in run.units):
        episodes = {k.method: run.episodes[k] for k in run.units if k.case == (task, condition, train_seed)}
        cases.append(case_frontier(case_data(task, condition, episodes, train_seed), resamples=resamples,
                                   seed=seed, baseline=baseline))
    return cases


def _vs_baseline_rows(cases: list[dict[str, Any]], baseline: str) -> list[dict[str, Any]]:
    rows = []
    for case in cases:
        for method, m in case["methods"].items():
            if m["vs_baseline"] is None or method == baseline:
                continue
            rows.append({"task": case["task"], "condition": case["condition"], "train_seed": case["train_seed"],
                         "method": method,
                         "baseline_method": baseline, "d_success": m["vs_baseline"]["d_success"],
                         "d_success_ci95": m["vs_baseline"]["d_success_ci95"],
                         "d_replans_pct": m["vs_baseline"]["d_calls_pct"]})
    return rows


def summarize(run: Run, *, resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_BOOTSTRAP_SEED,
              baseline: str = DEFAULT_BASELINE) -> dict[str, Any]:
    """The content of ``summary.json``.

    Args:
        run: the loaded run.
        resamples: bootstrap resamples of the frontier and null gaps (default 2,000).
        seed: the bootstrap's seed (results are reproducible: the same run gives the same summary).
        baseline: the named default fixed baseline of ``vs_baseline`` (default ``fixed-4``).

    Returns:
        ``{"rows", "paired", "frontier", "vs_baseline", "missing", "config", "versions"}``. ``rows``: one per
        unit with episodes (success rate with its Wilson 95 % interval, mean replans = policy calls, steps,
        NFE, calls per 100 control steps, executed length pooled over calls, latency-aware task time at the
        run's measured latency, and the frontier gap ``frontier_gap`` / ``frontier_gap_ci95`` on policy calls
        per episode (``_nfe`` and ``_per_100_steps`` variants on the other axes) and the null gap ``null_gap`` /
        ``null_gap_ci95``; null where the case has no fixed method, or fewer than 2 random-length methods).
        ``paired``: per task and condition, every DVAC method against every fixed baseline on the seeds
        both finished (matched on seed), with the exact McNemar p-value and its Holm-adjusted ``p_holm``
        (family: every paired test of the run). ``frontier``: how the gaps are computed, the curves of every
        case and the gaps pooled over cases. ``vs_baseline``: Δ success (with a bootstrap CI) and Δ replans %
        of every method against ``baseline``, per case where it ran.
    """
    cases = frontier_cases(run, resamples=resamples, seed=seed, baseline=baseline)
    by_case = {case_key(c): c for c in cases}
    rows = [{**_unit_row(run, key), **_frontier_fields(by_case.get(key.case), key.method)} for key in run.units]
    frontier = {
        "method": FRONTIER_METHOD, "resamples": resamples, "seed": seed, "ci": "percentile 95 %",
        "headline_axis": AXIS_LABELS[HEADLINE_AXIS], "axes": {a: AXIS_LABELS[a] for a in AXES},
        "cases": [{**{k: v for k, v in c.items() if k not in ("boot", "methods")},
                   "null_model": len(c["curves"]["null"]["random_points"]) >= 2} for c in cases],
        "pooled": pool_cases(cases),
        "xfit_method": XFIT_METHOD, "splits": DEFAULT_SPLITS,
    }
    frontier["calibration"] = calibration_rows(frontier["pooled"])
    frontier["pooled_by_train_seed"] = _pooled_by_train_seed(cases) if len(run.train_seeds) > 1 else []
    return {
        "rows": rows,
        "train_seeds": run.train_seeds,
        "pooled_over_train_seeds": _seed_pooled_rows(run) if len(run.train_seeds) > 1 else [],
        "paired": _paired_rows(run),
        "frontier": frontier,
        "vs_baseline": _vs_baseline_rows(cases, baseline),
        "reaction": reaction_summary(run),
        "choice_window": choice_window_summary(run),
        "missing": [dict(m) for m in run.missing],
        "config": dict(run.config),
        "versions": dict(run.versions),
    }


def latency_table(run: Run, latency_s: float = DEFAULT_LATENCY_S) -> list[dict[str, Any]]:
    """Latency-aware mean task time per unit, at the run's measured latency and at ``latency_s``.

    Returns:
        Per unit: ``{"task", "condition", "method", "steps_mean", "replans_mean", "measured_latency_s",
        "time_measured_s", "latency_s", "time_at_latency_s"}``.
    """
    rows = []
    for key in run.units:
        eps = run.episodes[key]
        steps = np.array([ep.steps for ep in eps], dtype=np.float64)
        calls = np.array([ep.policy_calls for ep in eps], dtype=np.float64)
        measured = math.nan
        if math.isfinite(run.policy_latency_s) and math.isfinite(run.control_period_s):
            measured = float(task_time_s(steps, calls, control_period_s=run.control_period_s,
                                         latency_s=run.policy_latency_s).mean())
        at_latency = math.nan
        if math.isfinite(run.control_period_s):
            at_latency = float(task_time_s(steps, calls, control_period_s=run.control_period_s,
                                           latency_s=latency_s).mean())
        rows.append({**key._asdict(), "steps_mean": float(steps.mean()), "replans_mean": float(calls.mean()),
                     "measured_latency_s": run.policy_latency_s, "time_measured_s": measured,
                     "latency_s": latency_s, "time_at_latency_s": at_latency})
    return rows
