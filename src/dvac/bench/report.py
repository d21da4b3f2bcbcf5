"""The benchmark report (``dvac report``): figures, ``report.md`` and a self-contained ``report.html``.

Everything shown is computed from the run directory (see :mod:`dvac.bench.analysis`); no number or
verdict is written by hand. The report is built once as a list of blocks (headings, paragraphs,
tables, figures) and rendered twice, to Markdown (figures linked as ``figures/*.png``) and to HTML
(figures embedded as base64, so the single file can be mailed or opened anywhere).

Matplotlib is used through the object API with the Agg canvas (no pyplot global state), and every
figure has the same fixed pixel size, :data:`FIGURE_SIZE_IN` at :data:`FIGURE_DPI`.
"""

from __future__ import annotations

import base64
import html
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import analysis as A
from .records import atomic_write, atomic_write_json, atomic_write_text

__all__ = ["FIGURE_SIZE_IN", "FIGURE_DPI", "SIGNIFICANCE_LEVEL", "ReportPaths", "build_report", "headlines",
           "method_label"]

FIGURE_SIZE_IN = (10.0, 5.5)
"""Width, height of every figure in inches."""
FIGURE_DPI = 100
"""Dots per inch: every PNG is 1000 x 550 pixels."""
SIGNIFICANCE_LEVEL = 0.05
"""Two-sided level at which a McNemar difference is called significant in the headlines."""
PAPER_DEFAULT_ALPHA = 2.0
"""The headline's DVAC method is the one with this alpha (the paper's default) when the run has it."""
FIXED_COLOR, DVAC_COLOR = "#4c72b0", "#dd8452"


@dataclass(frozen=True)
class ReportPaths:
    """Files written by :func:`build_report`."""

    summary: Path
    analysis: Path
    markdown: Path
    html: Path
    figures: tuple[Path, ...]


# --------------------------------------------------------------------------------------------------
# Labels and headlines
# --------------------------------------------------------------------------------------------------


def method_label(strategy: Mapping[str, Any], method: str = "") -> str:
    """Human label for a strategy: ``"fixed-8"``, ``"DVAC α=2"`` or ``"DVAC τ=0.01"``."""
    if strategy.get("kind") == "fixed":
        return method or f"fixed-{strategy.get('n')}"
    if strategy.get("tau") is not None:
        return f"DVAC τ={float(strategy['tau']):g}"
    return f"DVAC α={float(strategy.get('alpha', PAPER_DEFAULT_ALPHA)):g}"


def _fmt(value: Any, digits: int = 2) -> str:
    """A number for a table cell; nan/None as an en dash."""
    if value is None:
        return "–"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    value = float(value)
    if not math.isfinite(value):
        return "–" if math.isnan(value) else ("∞" if value > 0 else "-∞")
    return f"{value:.{digits}f}"


def _fmt_p(p: Any) -> str:
    if p is None or not math.isfinite(float(p)):
        return "–"
    p = float(p)
    if p == 0.0:  # the t-test p-value underflowed: below the smallest normal double
        return "< 1e-300"
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def _primary_dvac(methods: Sequence[str], run: A.Run) -> str | None:
    """The headline DVAC method: alpha = paper default if present, else the first DVAC method."""
    dvac = [m for m in methods if run.method_kind(m) == "dvac"]
    for m in dvac:
        s = run.strategy(m)
        if s.get("tau") is None and s.get("alpha") is not None and float(s["alpha"]) == PAPER_DEFAULT_ALPHA:
            return m
    return dvac[0] if dvac else None


def _best_fixed(rows: Sequence[Mapping[str, Any]], run: A.Run) -> Mapping[str, Any] | None:
    """Fixed baseline row with the highest success rate (ties: fewer replans)."""
    fixed = [r for r in rows if run.method_kind(r["method"]) == "fixed"]
    if not fixed:
        return None
    return sorted(fixed, key=lambda r: (-r["success_rate"], r["replans_mean"]))[0]


def headlines(run: A.Run, summary: Mapping[str, Any]) -> list[str]:
    """One sentence per task and condition: the headline DVAC method against the best fixed baseline."""
    out = []
    cells = A._unique((r["task"], r["condition"]) for r in summary["rows"])
    for task, condition in cells:
        rows = [r for r in summary["rows"] if (r["task"], r["condition"]) == (task, condition)]
        by_method = {r["method"]: r for r in rows}
        head = f"{task} / {condition}: "
        primary = _primary_dvac(list(by_method), run)
        best = _best_fixed(rows, run)
        if primary is None or best is None:
            ran = "only fixed-horizon baselines" if primary is None else "only DVAC methods"
            out.append(head + f"{ran} finished here, so there is no DVAC-vs-fixed comparison.")
            continue
        d = by_method[primary]
        sentence = (
            f"{method_label(run.strategy(primary))} ({primary}): {d['success_rate']:.2f} "
            f"[{d['success_ci95'][0]:.2f}, {d['success_ci95'][1]:.2f}] vs best fixed {best['method']} "
            f"{best['success_rate']:.2f} [{best['success_ci95'][0]:.2f}, {best['success_ci95'][1]:.2f}], "
            f"replans {d['replans_mean']:.1f} vs {best['replans_mean']:.1f}"
        )
        pair = next((p for p in summary["paired"] if (p["task"], p["condition"], p["dvac_method"],
                                                       p["baseline_method"]) == (task, condition, primary,
                                                                                 best["method"])), None)
        if pair is None:
            sentence += "; no shared seeds, so no paired test."
        else:
            significant = pair["p_value"] < SIGNIFICANCE_LEVEL
            if not significant:
                verdict = f"not significant at {SIGNIFICANCE_LEVEL:g}"
            elif pair["dvac_only"] > pair["baseline_only"]:
                verdict = f"significant at {SIGNIFICANCE_LEVEL:g}, DVAC better"
            else:
                verdict = f"significant at {SIGNIFICANCE_LEVEL:g}, the baseline better"
            sentence += (f"; McNemar p={_fmt_p(pair['p_value'])} on {pair['n_pairs']} paired seeds "
                         f"({pair['dvac_only']} DVAC-only vs {pair['baseline_only']} baseline-only successes): "
                         f"{verdict}.")
        others = [m for m in by_method if m != primary and run.method_kind(m) == "dvac"]
        if others:
            sentence += " Other DVAC settings: " + ", ".join(
                f"{m} {by_method[m]['success_rate']:.2f} ({by_method[m]['replans_mean']:.1f} replans)" for m in others
            ) + "."
        out.append(head + sentence)
    return out


# --------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------


def _new_figure(rows: int = 1, cols: int = 1, **kwargs: Any) -> tuple[Any, np.ndarray]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, **kwargs)
    return fig, axes


def _save(fig: Any, path: Path) -> Path:
    """Save a PNG atomically at the fixed size (no tight bbox: it would change the pixel size)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=FIGURE_DPI, format="png"))
    return path


def _plain_log_ticks(axis: Any) -> None:
    """Label a log axis at its major ticks only, as plain numbers: minor labels such as 2x10^1 collide."""
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    axis.set_major_formatter(ScalarFormatter())
    axis.set_minor_formatter(NullFormatter())


def _grid(n: int) -> tuple[int, int]:
    cols = min(n, 3)
    return math.ceil(n / cols), cols


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text)


def _operating_segments(labels: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, end_exclusive), ...]`` of the OPERATING runs in a 0/1 array."""
    padded = np.concatenate([[0], labels.astype(np.int8), [0]])
    edges = np.diff(padded)
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True))


def _timeline_episode(run: A.Run, task: str) -> A.Episode | None:
    """The headline DVAC method's first episode (lowest seed) of the task that has an OPERATING phase."""
    keys = [k for k in run.units if k.task == task]
    primary = _primary_dvac(A._unique(k.method for k in keys), run)
    method = primary or keys[0].method
    eps = [ep for k in keys if k.method == method for ep in run.episodes[k]]
    with_phase = [ep for ep in eps if ep.operating.any() and ep.n_exec.size]
    return (with_phase or eps or [None])[0]


def _fig_timeline(run: A.Run, task: str, path: Path) -> Path:
    ep = _timeline_episode(run, task)
    fig, axes = _new_figure(2, 1, sharex=True, height_ratios=[3, 1])
    top, bottom = axes[0, 0], axes[1, 0]
    for start, end in _operating_segments(ep.operating):
        for ax in (top, bottom):
            ax.axvspan(start, end, color="#f2c14e", alpha=0.35, lw=0)
    if ep.n_exec.size:
        ends = np.append(ep.call_steps[1:], ep.steps)
        vt = np.maximum(ep.v_total, np.finfo(float).tiny)
        top.hlines(vt, ep.call_steps, ends, color=FIXED_COLOR, lw=2, label="V_total of the call's chunk")
        top.plot(ep.call_steps, vt, "o", color=FIXED_COLOR, ms=3)
        if np.any(np.isfinite(ep.tau)):
            # tau is per-index (compared with V(k)); it is drawn on the same axis as a scale reference.
            top.step(ep.call_steps, ep.tau, where="post", color=DVAC_COLOR, lw=1.5, label="tau (threshold on V(k))")
        top.set_yscale("log")
        bottom.bar(ep.call_steps, ep.exec_lengths, width=ep.exec_lengths, align="edge", color=FIXED_COLOR,
                   edgecolor="white", lw=0.8, label="executed chunk")
    top.set_ylabel("variance")
    top.set_title(f"{task} / {ep.condition} / {ep.method}, seed {ep.seed} "
                  f"({'success' if ep.success else 'failure'}); shaded = OPERATING")
    top.legend(loc="upper right", fontsize=8)
    bottom.set_xlabel("env step")
    bottom.set_ylabel("N_exec")
    bottom.set_xlim(0, max(ep.steps, 1))
    return _save(fig, path)


def _fig_vtotal_by_phase(by_phase: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    fig, axes = _new_figure()
    ax = axes[0, 0]
    tasks = list(by_phase)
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
    ax_r.axhline(0.0, color="gray", lw=0.8)
    ax_p.axhline(-math.log10(SIGNIFICANCE_LEVEL), color="gray", lw=0.8, ls="--", label=f"p={SIGNIFICANCE_LEVEL:g}")
    ax_r.set_xlabel(symbol)
    ax_p.set_xlabel(symbol)
    ax_r.set_ylabel("point-biserial r (N_exec vs OPERATING)")
    ax_p.set_ylabel("-log10 p (capped at 300)")
    ax_r.set_title(f"Offline replay: phase correlation vs {symbol}")
    ax_p.legend(fontsize=7)
    return _save(fig, path)


def _num(value: Any) -> float:
    return math.nan if value is None else float(value)


NEG_LOG10_P_CAP = 300.0
"""Plot cap for -log10 p: with thousands of calls p underflows to 0 (an infinite -log10 p)."""


def _capped_neg_log10(p: Any) -> float:
    if p is None or math.isnan(float(p)):
        return math.nan
    return NEG_LOG10_P_CAP if float(p) == 0.0 else min(-math.log10(float(p)), NEG_LOG10_P_CAP)


def _fig_exec_hist(run: A.Run, summary: Mapping[str, Any], path: Path) -> Path:
    tasks = run.tasks
    rows, cols = _grid(len(tasks))
    fig, axes = _new_figure(rows, cols)
    for i, task in enumerate(tasks):
        ax = axes[i // cols, i % cols]
        task_rows = [r for r in summary["rows"] if r["task"] == task]
        best = _best_fixed(task_rows, run)
        primary = _primary_dvac(A._unique(r["method"] for r in task_rows), run)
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
        ax.legend(fontsize=7)
    for j in range(len(tasks), rows * cols):
        axes[j // cols, j % cols].set_visible(False)
    return _save(fig, path)


def _fig_success_vs_replans(run: A.Run, summary: Mapping[str, Any], path: Path) -> Path:
    tasks = run.tasks
    rows, cols = _grid(len(tasks))
    fig, axes = _new_figure(rows, cols)
    markers = "osD^vP*X"
    conditions = A._unique(r["condition"] for r in summary["rows"])
    for i, task in enumerate(tasks):
        ax = axes[i // cols, i % cols]
        for r in (r for r in summary["rows"] if r["task"] == task):
            color = DVAC_COLOR if run.method_kind(r["method"]) == "dvac" else FIXED_COLOR
            lo, hi = r["success_ci95"]
            ax.errorbar(r["replans_mean"], r["success_rate"],
                        yerr=[[r["success_rate"] - lo], [hi - r["success_rate"]]], fmt=markers[
                            conditions.index(r["condition"]) % len(markers)], color=color, capsize=2, ms=5)
            ax.annotate(r["method"], (r["replans_mean"], r["success_rate"]), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        _plain_log_ticks(ax.xaxis)
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("replans per episode (policy calls)")
        ax.set_ylabel("success rate (Wilson 95 %)")
    for j in range(len(tasks), rows * cols):
        axes[j // cols, j % cols].set_visible(False)
    fig.suptitle("Success vs replans (blue = fixed, orange = DVAC; marker = condition: "
                 + ", ".join(f"{markers[i % len(markers)]} {c}" for i, c in enumerate(conditions)) + ")", fontsize=9)
    return _save(fig, path)


def _episode_bars(entries: Sequence[Mapping[str, Any]], value_key: str, ylabel: str, title: str, path: Path,
                  *, log: bool) -> Path:
    fig, axes = _new_figure()
    ax = axes[0, 0]
    tasks = A._unique(e["task"] for e in entries)
    palette = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c"]
    x = 0
    for i, task in enumerate(tasks):
        values = np.array([_num(e[value_key]) for e in entries if e["task"] == task])
        ax.bar(np.arange(x, x + len(values)), values, width=1.0, color=palette[i % len(palette)], label=task)
        x += len(values) + 2
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("episode (grouped by task)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_xticks([])
    ax.legend(fontsize=7)
    return _save(fig, path)


def _fig_future(future: Mapping[str, Any], path: Path) -> Path:
    fig, axes = _new_figure()
    ax = axes[0, 0]
    curves = {"pooled": future["pooled"], **future["per_task"]}
    for i, (name, data) in enumerate(curves.items()):
        color = "black" if i == 0 else f"C{i - 1}"
        ax.plot(data["k"], [_num(v) for v in data["r_phase"]], "o-", ms=3, color=color, label=f"{name}: phase at t+k")
        ax.plot(data["k"], [_num(v) for v in data["r_change"]], "s--", ms=3, color=color,
                label=f"{name}: phase change within ±2 of t+k")
    ax.axhline(0.0, color="gray", lw=0.8)
    ax.set_xlabel("future index k")
    ax.set_ylabel("point-biserial r with V(k)")
    ax.set_title("Future-aligned: does V(k) of a chunk planned at t predict the phase at t+k?")
    ax.legend(fontsize=6, ncol=2)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------------
# Document model and rendering
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Block:
    kind: str  # "h1" | "h2" | "p" | "list" | "table" | "figure"
    text: str = ""
    items: tuple[str, ...] = ()
    headers: tuple[str, ...] = ()
    rows: tuple[tuple[str, ...], ...] = ()
    path: Path | None = None


def _table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> _Block:
    return _Block("table", headers=tuple(headers), rows=tuple(tuple(str(c) for c in row) for row in rows))


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _render_markdown(blocks: Sequence[_Block], base: Path) -> str:
    out = []
    for b in blocks:
        if b.kind == "h1":
            out.append(f"# {b.text}\n")
        elif b.kind == "h2":
            out.append(f"## {b.text}\n")
        elif b.kind == "p":
            out.append(f"{b.text}\n")
        elif b.kind == "list":
            out.append("\n".join(f"- {item}" for item in b.items) + "\n")
        elif b.kind == "table":
            lines = ["| " + " | ".join(_md_cell(h) for h in b.headers) + " |",
                     "|" + "|".join("---" for _ in b.headers) + "|"]
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in b.rows]
            out.append("\n".join(lines) + "\n")
        elif b.kind == "figure":
            out.append(f"![{b.text}]({b.path.relative_to(base).as_posix()})\n\n*{b.text}*\n")
    return "\n".join(out)


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;
color:#222;line-height:1.45}
h1{border-bottom:2px solid #ddd}h2{margin-top:1.8em;border-bottom:1px solid #eee}
table{border-collapse:collapse;font-size:.85em;margin:.6em 0}th,td{border:1px solid #ccc;padding:.25em .55em;
text-align:right}th{background:#f4f4f4}td:first-child,th:first-child{text-align:left}
ul.headline li{font-size:1.05em;margin:.4em 0}figure{margin:1.2em 0}figure img{max-width:100%;border:1px solid #eee}
figcaption{font-size:.9em;color:#555}
"""


def _render_html(blocks: Sequence[_Block], title: str) -> str:
    esc = html.escape
    out = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{esc(title)}</title>"
           f"<style>{_CSS}</style></head><body>"]
    for b in blocks:
        if b.kind in ("h1", "h2"):
            out.append(f"<{b.kind}>{esc(b.text)}</{b.kind}>")
        elif b.kind == "p":
            out.append(f"<p>{esc(b.text)}</p>")
        elif b.kind == "list":
            cls = " class='headline'" if b.text == "headline" else ""
            out.append(f"<ul{cls}>" + "".join(f"<li>{esc(i)}</li>" for i in b.items) + "</ul>")
        elif b.kind == "table":
            head = "".join(f"<th>{esc(h)}</th>" for h in b.headers)
            body = "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>" for row in b.rows)
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        elif b.kind == "figure":
            data = base64.b64encode(b.path.read_bytes()).decode("ascii")
            out.append(f"<figure><img alt='{esc(b.text)}' data-file='{esc(b.path.name)}' "
                       f"src='data:image/png;base64,{data}'><figcaption>{esc(b.text)}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out)


# --------------------------------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------------------------------


def _missing_blocks(run: A.Run) -> list[_Block]:
    planned = sum(len(u.seeds) for u in run.expected_units)
    finished = len(run.all_episodes)
    if run.complete:
        return [_Block("p", text=f"Complete run: all {planned} planned episodes finished.")]
    blocks = [_Block("p", text=f"Incomplete run: {finished} episodes finished of {planned} planned. The numbers "
                               "below use what is there; the following are missing.")]
    blocks.append(_table(["task", "condition", "method", "reason", "finished / planned", "first missing seeds"], [
        (m["task"], m["condition"], m["method"], m["reason"], f"{m['found']} / {m['expected']}",
         ", ".join(str(s) for s in m["missing_seeds"][:5]) + (" …" if len(m["missing_seeds"]) > 5 else ""))
        for m in run.missing]))
    return blocks


def build_report(run_dir: str | os.PathLike[str], *, latency_s: float = A.DEFAULT_LATENCY_S) -> ReportPaths:
    """Write ``summary.json``, ``analysis.json``, ``figures/*.png``, ``report.md`` and ``report.html``.

    Args:
        run_dir: the run directory.
        latency_s: hypothetical per-call policy latency for the latency-aware time table (default 0.1 s,
            a pi0-sized model), shown next to the run's measured latency.

    Returns:
        The written paths.

    Raises:
        FileNotFoundError: no such run directory (or no ``run.json``).
        ValueError: the run has no finished episode (nothing to report), or is malformed.
    """
    run = A.load_run(run_dir)
    if not run.all_episodes:
        planned = sum(len(u.seeds) for u in run.expected_units)
        raise ValueError(f"nothing to report: the run at {str(run.run_dir)!r} has no finished episodes "
                         f"({planned} planned); run the evaluation first")
    summary = A.summarize(run)
    summary_path = atomic_write_json(run.run_dir / A.SUMMARY_FILE, summary)
    analysis = A.analyze(run, latency_s=latency_s)
    analysis_path = run.run_dir / A.ANALYSIS_FILE
    figures_dir = run.run_dir / "figures"
    figures_dir.mkdir(exist_ok=True)
    used = A.select_episodes(run)

    figures: list[tuple[Path, str]] = []
    for task in run.tasks:
        path = _fig_timeline(run, task, figures_dir / f"timeline_{_safe_name(task)}.png")
        figures.append((path, f"{task}: V_total per call over one episode (OPERATING shaded), the DVAC threshold, "
                              "and the executed chunks."))
    figures.append((_fig_vtotal_by_phase(A.log10_vtotal_by_phase(used), figures_dir / "vtotal_by_phase.png"),
                    "log10 V_total by phase per task (analysis episodes)."))
    figures.append((_fig_sweep(analysis["sweep"], "tau", figures_dir / "phase_corr_tau.png"),
                    "Offline replay on the analysis episodes: r(N_exec, OPERATING) and -log10 p against a fixed tau."))
    figures.append((_fig_sweep(analysis["sweep"], "alpha", figures_dir / "phase_corr_alpha.png"),
                    "Offline replay on the analysis episodes: r(N_exec, OPERATING) and -log10 p against alpha."))
    figures.append((_fig_exec_hist(run, summary, figures_dir / "exec_hist.png"),
                    "N_exec per call: best fixed baseline vs the headline DVAC method, per task."))
    figures.append((_fig_success_vs_replans(run, summary, figures_dir / "success_vs_replans.png"),
                    "Success rate (Wilson 95 % bars) against replans per episode; every method is a point."))
    figures.append((_episode_bars(analysis["episode_vtotal_correlation"], "mean_v_total", "mean V_total",
                                  "Per-episode mean V_total", figures_dir / "episode_mean_vtotal.png", log=True),
                    "Per-episode mean V_total (analysis episodes): the absolute variance scale varies."))
    figures.append((_episode_bars(analysis["episode_vtotal_correlation"], "r", "r(V_total, OPERATING)",
                                  "Per-episode correlation of V_total with phase", figures_dir /
                                  "episode_vtotal_corr.png", log=False),
                    "Per-episode point-biserial r between V_total per call and the phase label."))
    figures.append((_fig_future(analysis["future_aligned"], figures_dir / "future_r_vs_k.png"),
                    "Future-aligned r between V(k) of the chunk planned at t and the phase (or a phase change) at t+k."))

    blocks = _document(run, summary, analysis, figures, latency_s)
    md_path = atomic_write_text(run.run_dir / "report.md", _render_markdown(blocks, run.run_dir))
    html_path = atomic_write_text(run.run_dir / "report.html", _render_html(blocks, f"dvac report: {run.run_dir.name}"))
    return ReportPaths(summary_path, analysis_path, md_path, html_path, tuple(p for p, _ in figures))


def _document(run: A.Run, summary: Mapping[str, Any], analysis: Mapping[str, Any],
              figures: Sequence[tuple[Path, str]], latency_s: float) -> list[_Block]:
    blocks = [_Block("h1", text=f"dvac benchmark report: {run.run_dir.name}"),
              _Block("p", text=f"Preset: {run.preset or '–'}. Measured policy latency "
                               f"{_fmt(run.policy_latency_s, 4)} s per call; control period "
                               f"{_fmt(run.control_period_s, 4)} s per step.")]
    blocks += _missing_blocks(run)
    blocks += [_Block("h2", text="Headline"), _Block("list", text="headline", items=tuple(headlines(run, summary)))]

    blocks += [_Block("h2", text="Summary"), _table(
        ["task", "condition", "method", "episodes", "success", "95 % CI", "replans", "steps", "NFE",
         "N_exec mean", "task time (s)"],
        [(r["task"], r["condition"], r["method"], r["episodes"], _fmt(r["success_rate"]),
          f"[{_fmt(r['success_ci95'][0])}, {_fmt(r['success_ci95'][1])}]", _fmt(r["replans_mean"], 1),
          _fmt(r["steps_mean"], 1), _fmt(r["nfe_mean"], 0), _fmt(r["exec_len_mean"]), _fmt(r["task_time_s_mean"]))
         for r in summary["rows"]])]

    blocks += [_Block("h2", text="Paired breakdown (identical seeds, exact McNemar)")]
    if summary["paired"]:
        blocks.append(_table(["task", "condition", "DVAC", "baseline", "pairs", "both", "baseline only",
                              "DVAC only", "neither", "p"],
                             [(p["task"], p["condition"], p["dvac_method"], p["baseline_method"], p["n_pairs"],
                               p["both"], p["baseline_only"], p["dvac_only"], p["neither"], _fmt_p(p["p_value"]))
                              for p in summary["paired"]]))
    else:
        blocks.append(_Block("p", text="No DVAC method and fixed baseline share seeds in any task and condition."))

    blocks += [_Block("h2", text="Phase-label sanity"), _table(
        ["task", "episodes", "steps", "fraction OPERATING", "OPERATING segments / episode", "episodes without OPERATING"],
        [(r["task"], r["episodes"], r["steps"], _fmt(r["fraction_operating"]), _fmt(r["segments_per_episode_mean"]),
          r["episodes_without_operating"]) for r in analysis["phase_labels"]])]

    blocks += [_Block("h2", text="Latency-aware task time"),
               _Block("p", text="time = steps × control period + policy calls × latency: every replan blocks the "
                                f"robot. Shown at the measured latency and at {latency_s:g} s per call."),
               _table(["task", "condition", "method", "steps", "replans", "time @ measured (s)",
                       f"time @ {latency_s:g} s (s)"],
                      [(r["task"], r["condition"], r["method"], _fmt(r["steps_mean"], 1), _fmt(r["replans_mean"], 1),
                        _fmt(r["time_measured_s"]), _fmt(r["time_at_latency_s"])) for r in analysis["latency"]])]

    used = analysis["episodes_used"]
    blocks += [_Block("h2", text="Offline phase-correlation scan"),
               _Block("p", text=f"{analysis['replay_note']} Episodes used: {used['count']} "
                                f"({', '.join(used['methods'])}), {used['calls']} calls. Negative r = shorter chunks "
                                "while OPERATING."),
               _table(["setting", "r (pooled)", "p", "N_exec mean", "N_exec MOVING", "N_exec OPERATING", "note"],
                      [(e["label"], _fmt(e["pooled"]["r"], 3), _fmt_p(e["pooled"]["p"]), _fmt(e["pooled"]["n_exec_mean"]),
                        _fmt(e["pooled"]["n_exec_mean_moving"]), _fmt(e["pooled"]["n_exec_mean_operating"]),
                        e["pooled"]["reason"] or "") for e in analysis["sweep"]])]
    if analysis["online_consistency"]:
        blocks.append(_Block("p", text="Replay check (each DVAC method replayed with its own settings on its own "
                                       "traces must reproduce its recorded N_exec): " + "; ".join(
            f"{c['method']} {c['matching_calls']}/{c['calls']} calls" for c in analysis["online_consistency"]) + "."))

    blocks.append(_Block("h2", text="Figures"))
    blocks += [_Block("figure", text=caption, path=path) for path, caption in figures]
    if run.notes:
        blocks += [_Block("h2", text="Loading notes"), _Block("list", items=tuple(run.notes))]
    blocks += [_Block("h2", text="Versions"), _table(["package", "version"],
                                                     [(k, str(v)) for k, v in sorted(run.versions.items())])]
    return blocks
