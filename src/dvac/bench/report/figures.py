"""The report's matplotlib figures: fixed-size PNGs drawn with the object API on the Agg canvas."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dvac.bench.analysis.phase_stats import log10_vtotal_by_phase
from dvac.bench.analysis.run import Episode, Run, select_episodes, unique
from dvac.bench.phases import phase_segments
from dvac.bench.report.canvas import FIGURE_DPI, FIGURE_SIZE_IN, legend_outside, no_data
from dvac.bench.report.canvas import new_figure as _new_figure
from dvac.bench.report.canvas import plain_log_ticks as _plain_log_ticks
from dvac.bench.report.canvas import safe_name as _safe_name
from dvac.bench.report.canvas import save as _save
from dvac.bench.report.frontier_figures import kind_color, place_labels, write_frontier_figures
from dvac.bench.report.headline_text import SIGNIFICANCE_LEVEL, best_fixed, primary_dvac

__all__ = ["FIGURE_SIZE_IN", "FIGURE_DPI", "FIXED_COLOR", "DVAC_COLOR", "prefix_max_and_crossing", "timeline_figure",
           "write_figures"]

FIXED_COLOR, DVAC_COLOR = "#4c72b0", "#dd8452"


def _grid(n: int) -> tuple[int, int]:
    cols = min(n, 3)
    return math.ceil(n / cols), cols


def _timeline_episode(run: Run, task: str) -> Episode | None:
    """The headline DVAC method's first episode (lowest seed) of the task that has an OPERATING phase."""
    keys = [k for k in run.units if k.task == task]
    primary = primary_dvac(unique(k.method for k in keys), run)
    method = primary or keys[0].method
    eps = [ep for k in keys if k.method == method for ep in run.episodes[k]]
    with_phase = [ep for ep in eps if ep.operating.any() and ep.n_exec.size]
    return (with_phase or eps or [None])[0]


def prefix_max_and_crossing(variance: np.ndarray, n_exec: np.ndarray, tau: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the rule compared at each call: the largest V(k) it let run, and where V(k) first exceeded tau.

    Args:
        variance: (C, H) V(k) of each call's chunk. n_exec: (C,) the decided executed length (>= 1).
        tau: (C,) the threshold of each call (nan for a strategy without one).

    Returns:
        ``prefix_max`` (C,) = max_{k < n_exec} V(k); ``first`` (C,) int64, the first k with V(k) > tau (-1 when
        none or no tau); ``first_value`` (C,) V at that index (nan when none). With ``n_min = 1`` and no cap,
        DVAC's ``n_exec`` equals ``first`` (or H), so ``prefix_max <= tau < first_value``.
    """
    variance = np.asarray(variance, dtype=np.float64)
    n_exec = np.asarray(n_exec, dtype=np.int64).reshape(-1)
    tau = np.asarray(tau, dtype=np.float64).reshape(-1)
    calls, horizon = variance.shape
    k = np.arange(horizon)
    prefix = np.where(k[None, :] < np.clip(n_exec, 1, horizon)[:, None], variance, -np.inf).max(axis=1)
    with np.errstate(invalid="ignore"):
        high = variance > tau[:, None]  # nan tau compares False: no crossing
    first = np.where(high.any(axis=1), np.argmax(high, axis=1), -1).astype(np.int64)
    first_value = np.where(first >= 0, variance[np.arange(calls), np.clip(first, 0, None)], np.nan)
    return prefix, first, first_value


def _fig_timeline(run: Run, task: str, path: Path) -> Path:
    return _save(timeline_figure(run, task), path)


def timeline_figure(run: Run, task: str) -> Any:
    """One episode of the task's headline method: per call what the rule compared (see
    :func:`prefix_max_and_crossing`) against tau, OPERATING shaded, the legend right of the data."""
    ep = _timeline_episode(run, task)
    fig, axes = _new_figure(2, 1, sharex=True, height_ratios=[3, 1])
    top, bottom = axes[0, 0], axes[1, 0]
    segments = phase_segments(ep.operating)
    for n, (start, end) in enumerate(segments):
        for ax in (top, bottom):
            ax.axvspan(start, end, color="#f2c14e", alpha=0.35, lw=0, label="OPERATING" if n == 0 and ax is top
                       else None)
    if ep.n_exec.size:
        ends = ep.call_steps + np.maximum(ep.exec_lengths, 1)
        prefix, first, first_value = prefix_max_and_crossing(ep.variance, ep.n_exec, ep.tau)
        tiny = np.finfo(float).tiny
        top.hlines(np.maximum(prefix, tiny), ep.call_steps, ends, color=FIXED_COLOR, lw=2,
                   label="max V(k) over the executed prefix")
        top.plot(ep.call_steps, np.maximum(prefix, tiny), "o", color=FIXED_COLOR, ms=3)
        if np.any(np.isfinite(ep.tau)):
            top.step(np.append(ep.call_steps, ep.steps), np.append(ep.tau, ep.tau[-1]), where="post",
                     color=DVAC_COLOR, lw=1.5, label="tau (the threshold on V(k))")
            hit = first >= 0
            top.plot(ep.call_steps[hit] + first[hit], np.maximum(first_value[hit], tiny), "x", color="#c44e52",
                     ms=6, mew=1.5, label="first V(k) > tau (at step + k)")
        top.set_yscale("log")
        bottom.bar(ep.call_steps, ep.exec_lengths, width=ep.exec_lengths, align="edge", color=FIXED_COLOR,
                   edgecolor="white", lw=0.8)
    else:
        no_data(top, "no policy call in this episode")
    top.set_ylabel("variance V(k)")
    shade = "shaded = OPERATING" if segments else "no OPERATING step in this episode"
    rule = "" if np.any(np.isfinite(ep.tau)) else "; no threshold (not a DVAC method)"
    top.set_title(f"{task} / {ep.condition} / {ep.method}, seed {ep.seed} "
                  f"({'success' if ep.success else 'failure'}); {shade}{rule}", fontsize=9)
    legend_outside(top)
    bottom.set_xlabel("env step")
    bottom.set_ylabel("N_exec")
    bottom.set_xlim(0, max(ep.steps, 1))
    return fig


def _fig_vtotal_by_phase(by_phase: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    fig, axes = _new_figure()
    ax = axes[0, 0]
    tasks = list(by_phase)
    if not any(len(by_phase[t][phase]) for t in tasks for phase in ("moving", "operating")):
        no_data(ax)
        ax.set_title("V_total by phase")
        return _save(fig, path)
    data, positions, colors = [], [], []
    for i, task in enumerate(tasks):
        for j, phase in enumerate(("moving", "operating")):
            values = by_phase[task][phase]
            data.append(values if len(values) else np.array([np.nan]))
            positions.append(3 * i + j)
            colors.append(FIXED_COLOR if phase == "moving" else DVAC_COLOR)
    boxes = ax.boxplot(data, positions=positions, widths=0.8, patch_artist=True, showfliers=False,
                       medianprops={"color": "black"})
    for patch, color in zip(boxes["boxes"], colors, strict=True):
        patch.set_facecolor(color)
    ax.set_xticks([3 * i + 0.5 for i in range(len(tasks))], tasks)
    ax.set_ylabel("log10 V_total per call")
    ax.set_title("V_total by phase (blue = MOVING, orange = OPERATING)")
    return _save(fig, path)


def _fig_sweep(sweep: Sequence[Mapping[str, Any]], mode: str, path: Path) -> Path:
    fig, axes = _new_figure(1, 2)
    ax_r, ax_p = axes[0, 0], axes[0, 1]
    entries = sorted((e for e in sweep if e["mode"] == mode), key=lambda e: e["value"])
    symbol = "tau" if mode == "tau" else "alpha"
    if entries:
        x = [e["value"] for e in entries]
        series = {"pooled": [e["pooled"] for e in entries]}
        for task in entries[0]["per_task"]:
            series[task] = [e["per_task"].get(task, {}) for e in entries]
        for name, points in series.items():
            r = [_num(p.get("r")) for p in points]
            nl = [_capped_neg_log10(p.get("p")) for p in points]
            style = {"lw": 2.5, "color": "black"} if name == "pooled" else {"lw": 1.2}
            ax_r.plot(x, r, "o-", label=name, ms=3, **style)
            ax_p.plot(x, nl, "o-", label=name, ms=3, **style)
        if mode == "tau":
            ax_r.set_xscale("log")
            ax_p.set_xscale("log")
    ax_r.set_title(f"Offline replay: phase correlation vs {symbol}")
    ax_r.set_xlabel(symbol)
    ax_p.set_xlabel(symbol)
    ax_r.set_ylabel("point-biserial r (N_exec vs OPERATING)")
    ax_p.set_ylabel("-log10 p (capped at 300)")
    empty = False
    for ax, key in ((ax_r, "r"), (ax_p, "p")):
        if not any(math.isfinite(_num(e["pooled"].get(key))) for e in entries):
            reasons = unique(e["pooled"].get("reason") for e in entries if e["pooled"].get("reason"))
            no_data(ax, "no data" + (f" ({'; '.join(reasons)})" if reasons else ""))
            empty = True
    if not empty:
        ax_r.axhline(0.0, color="gray", lw=0.8)
        ax_p.axhline(-math.log10(SIGNIFICANCE_LEVEL), color="gray", lw=0.8, ls="--", label=f"p={SIGNIFICANCE_LEVEL:g}")
        legend_outside(ax_p)
    return _save(fig, path)


def _num(value: Any) -> float:
    return math.nan if value is None else float(value)


NEG_LOG10_P_CAP = 300.0
"""Plot cap for -log10 p: with thousands of calls p underflows to 0 (an infinite -log10 p)."""


def _capped_neg_log10(p: Any) -> float:
    if p is None or math.isnan(float(p)):
        return math.nan
    return NEG_LOG10_P_CAP if float(p) == 0.0 else min(-math.log10(float(p)), NEG_LOG10_P_CAP)


def _fig_exec_hist(run: Run, summary: Mapping[str, Any], path: Path) -> Path:
    tasks = run.tasks
    rows, cols = _grid(len(tasks))
    fig, axes = _new_figure(rows, cols)
    for i, task in enumerate(tasks):
        ax = axes[i // cols, i % cols]
        task_rows = [r for r in summary["rows"] if r["task"] == task]
        best = best_fixed(task_rows, run)
        primary = primary_dvac(unique(r["method"] for r in task_rows), run)
        horizon = max(ep.chunk_size for k in run.units if k.task == task for ep in run.episodes[k])
        bins = np.arange(0.5, horizon + 1.5)
        for method, color in ((best["method"] if best else None, FIXED_COLOR), (primary, DVAC_COLOR)):
            if method is None:
                continue
            values = np.concatenate([ep.n_exec for k in run.units if k.task == task and k.method == method
                                     for ep in run.episodes[k]] or [np.zeros(0)])
            if values.size:
                ax.hist(values, bins=bins, density=True, alpha=0.6, color=color, label=method)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("N_exec per call")
        ax.set_ylabel("fraction of calls")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncols=2, frameon=False)
        else:
            no_data(ax)
    for j in range(len(tasks), rows * cols):
        axes[j // cols, j % cols].set_visible(False)
    return _save(fig, path)


def _fig_success_vs_replans(run: Run, summary: Mapping[str, Any], path: Path) -> Path:
    tasks = run.tasks
    rows, cols = _grid(len(tasks))
    fig, axes = _new_figure(rows, cols)
    markers = "osD^vP*X"
    conditions = unique(r["condition"] for r in summary["rows"])
    labelled = []
    for i, task in enumerate(tasks):
        ax = axes[i // cols, i % cols]
        points, texts, colors = [], [], []
        for r in (r for r in summary["rows"] if r["task"] == task):
            if not r["replans_mean"] > 0:  # no position on a log axis
                continue
            color = kind_color(run.method_kind(r["method"]))
            lo, hi = r["success_ci95"]
            ax.errorbar(r["replans_mean"], r["success_rate"],
                        yerr=[[r["success_rate"] - lo], [hi - r["success_rate"]]], fmt=markers[
                            conditions.index(r["condition"]) % len(markers)], color=color, capsize=2, ms=5)
            points.append((r["replans_mean"], r["success_rate"]))
            texts.append(r["method"] if len(conditions) == 1 else f"{r['method']} ({r['condition']})")
            colors.append(color)
        labelled.append((ax, points, texts, colors))
        if points:
            xs = [x for x, _ in points]
            ax.set_xlim(min(xs) / 1.4, max(xs) * 2.2)
        ax.set_xscale("log")
        _plain_log_ticks(ax.xaxis)
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("replans per episode (policy calls)")
        ax.set_ylabel("success rate (Wilson 95 %)")
    for j in range(len(tasks), rows * cols):
        axes[j // cols, j % cols].set_visible(False)
    fig.suptitle("Success vs replans (blue = fixed, orange = DVAC, green = random, red = oracle, purple = other; "
                 "marker = condition: " + ", ".join(f"{markers[i % len(markers)]} {c}" for i, c in
                                                    enumerate(conditions)) + ")", fontsize=9)
    for ax, points, texts, colors in labelled:  # after the layout: labels are placed in pixels, apart
        if points:
            place_labels(ax, points, texts, colors=colors, fontsize=6)
    return _save(fig, path)


def _episode_bars(entries: Sequence[Mapping[str, Any]], value_key: str, ylabel: str, title: str, path: Path,
                  *, log: bool) -> Path:
    fig, axes = _new_figure()
    ax = axes[0, 0]
    tasks = unique(e["task"] for e in entries)
    palette = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c"]
    x = 0
    finite = 0
    for i, task in enumerate(tasks):
        values = np.array([_num(e[value_key]) for e in entries if e["task"] == task])
        finite += int(np.sum(np.isfinite(values) & ((values > 0) if log else True)))
        ax.bar(np.arange(x, x + len(values)), values, width=1.0, color=palette[i % len(palette)], label=task)
        x += len(values) + 2
    ax.set_title(title)
    if not finite:
        no_data(ax)
        return _save(fig, path)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("episode (grouped by task)")
    ax.set_ylabel(ylabel)
    ax.set_xticks([])
    legend_outside(ax)
    return _save(fig, path)


def _fig_future(future: Mapping[str, Any], path: Path) -> Path:
    fig, axes = _new_figure()
    ax = axes[0, 0]
    curves = {"pooled": future["pooled"], **future["per_task"]}
    if not any(math.isfinite(_num(v)) for data in curves.values() for key in ("r_phase", "r_change")
               for v in data[key]):
        no_data(ax)
        ax.set_title("Future-aligned: does V(k) of a chunk planned at t predict the phase at t+k?")
        return _save(fig, path)
    for i, (name, data) in enumerate(curves.items()):
        color = "black" if i == 0 else f"C{i - 1}"
        ax.plot(data["k"], [_num(v) for v in data["r_phase"]], "o-", ms=3, color=color, label=f"{name}: phase at t+k")
        ax.plot(data["k"], [_num(v) for v in data["r_change"]], "s--", ms=3, color=color,
                label=f"{name}: phase change within ±2 of t+k")
    ax.axhline(0.0, color="gray", lw=0.8)
    ax.set_xlabel("future index k")
    ax.set_ylabel("point-biserial r with V(k)")
    ax.set_title("Future-aligned: does V(k) of a chunk planned at t predict the phase at t+k?")
    legend_outside(ax, fontsize=6)
    return _save(fig, path)


def write_figures(run: Run, summary: Mapping[str, Any], analysis: Mapping[str, Any],
                  figures_dir: Path) -> list[tuple[Path, str]]:
    """Draw every report figure into ``figures_dir``; returns ``(path, caption)`` pairs in report order.

    ``summary`` and ``analysis`` are the contents of ``summary.json`` and ``analysis.json`` for ``run``.
    """
    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    used = select_episodes(run)  # the analysis episodes (fixed-horizon baselines by default)
    figures: list[tuple[Path, str]] = []
    for task in run.tasks:
        path = _fig_timeline(run, task, figures_dir / f"timeline_{_safe_name(task)}.png")
        figures.append((path, f"{task}: what the rule compares, over one episode: per call the largest V(k) of the "
                              "executed prefix, the threshold tau on V(k), and where V(k) first exceeds tau (x, at "
                              "the call's step + k); OPERATING shaded; bottom: the executed chunks."))
    figures.append((_fig_vtotal_by_phase(log10_vtotal_by_phase(used), figures_dir / "vtotal_by_phase.png"),
                    "log10 V_total by phase per task (analysis episodes)."))
    figures.append((_fig_sweep(analysis["sweep"], "tau", figures_dir / "phase_corr_tau.png"),
                    "Offline replay on the analysis episodes: r(N_exec, OPERATING) and -log10 p against a fixed tau."))
    figures.append((_fig_sweep(analysis["sweep"], "alpha", figures_dir / "phase_corr_alpha.png"),
                    "Offline replay on the analysis episodes: r(N_exec, OPERATING) and -log10 p against alpha."))
    figures.append((_fig_exec_hist(run, summary, figures_dir / "exec_hist.png"),
                    "N_exec per call: best fixed baseline vs the headline DVAC method, per task."))
    figures.append((_fig_success_vs_replans(run, summary, figures_dir / "success_vs_replans.png"),
                    "Success rate (Wilson 95 % bars) against replans per episode; every method is a point."))
    figures += write_frontier_figures(run, summary, figures_dir)
    figures.append((_episode_bars(analysis["episode_vtotal_correlation"], "mean_v_total", "mean V_total",
                                  "Per-episode mean V_total", figures_dir / "episode_mean_vtotal.png", log=True),
                    "Per-episode mean V_total (analysis episodes): the absolute variance scale varies."))
    figures.append((_episode_bars(analysis["episode_vtotal_correlation"], "r", "r(V_total, OPERATING)",
                                  "Per-episode correlation of V_total with phase", figures_dir /
                                  "episode_vtotal_corr.png", log=False),
                    "Per-episode point-biserial r between V_total per call and the phase label."))
    figures.append((_fig_future(analysis["future_aligned"], figures_dir / "future_r_vs_k.png"),
                    "Future-aligned r between V(k) of the chunk planned at t and the phase (or a phase change) at t+k."))
    return figures
