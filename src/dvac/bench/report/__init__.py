"""The benchmark report (``dvac report``): figures, ``report.md`` and a self-contained ``report.html``.

Everything shown is computed from the run directory (see :mod:`dvac.bench.analysis`); no number or
verdict is written by hand. The report is built once as a list of blocks (headings, paragraphs,
tables, figures) and rendered twice, to Markdown (figures linked as ``figures/*.png``) and to HTML
(figures embedded as base64, so the single file can be mailed or opened anywhere).

Matplotlib is used through the object API with the Agg canvas (no pyplot global state), and every
figure has the same fixed pixel size, :data:`FIGURE_SIZE_IN` at :data:`FIGURE_DPI`.

Modules: :mod:`~dvac.bench.report.figures` (the PNGs), :mod:`~dvac.bench.report.frontier_figures` (the
per-case cost-frontier figures and non-overlapping point labels), :mod:`~dvac.bench.report.canvas` (figure
plumbing), :mod:`~dvac.bench.report.headline_text` (the headline sentences and which methods they compare),
:mod:`~dvac.bench.report.frontier_blocks` (the frontier and default-baseline tables),
:mod:`~dvac.bench.report.render` (blocks to Markdown and HTML); this one assembles the document
(:func:`build_report`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dvac.bench.analysis import (
    DEFAULT_LATENCY_S,
    Run,
    analyze,
    load_run,
    summarize,
)
from dvac.bench.analysis.frontier import DEFAULT_BASELINE
from dvac.bench.analysis.summary import task_cell
from dvac.bench.report.choice_window_blocks import choice_window_blocks
from dvac.bench.report.figures import FIGURE_DPI, FIGURE_SIZE_IN, write_figures
from dvac.bench.report.frontier_blocks import baseline_blocks, frontier_blocks
from dvac.bench.report.headline_text import SIGNIFICANCE_LEVEL, headlines, method_label
from dvac.bench.report.reaction_blocks import reaction_blocks
from dvac.bench.report.render import Block, fmt, fmt_p, render_html, render_markdown, table
from dvac.records import atomic_write_text
from dvac.rundir import ANALYSIS_FILE, write_summary

__all__ = ["FIGURE_SIZE_IN", "FIGURE_DPI", "SIGNIFICANCE_LEVEL", "ReportPaths", "build_report", "headlines",
           "method_label"]


@dataclass(frozen=True)
class ReportPaths:
    """Files written by :func:`build_report`."""

    summary: Path
    analysis: Path
    markdown: Path
    html: Path
    figures: tuple[Path, ...]


def _missing_blocks(run: Run, summary: Mapping[str, Any]) -> list[Block]:
    planned = sum(len(u.seeds) for u in run.expected_units)
    finished = len(run.all_episodes)
    if run.complete:
        return [Block("p", text=f"Complete run: all {planned} planned episodes finished.")]
    blocks = [Block("p", text=f"Incomplete run: {finished} episodes finished of {planned} planned. The numbers "
                               "below use what is there; the following are missing.")]
    blocks.append(table(["task", "condition", "method", "reason", "finished / planned", "first missing seeds"], [
        (task_cell(m, summary), m["condition"], m["method"], m["reason"], f"{m['found']} / {m['expected']}",
         ", ".join(str(s) for s in m["missing_seeds"][:5]) + (" …" if len(m["missing_seeds"]) > 5 else ""))
        for m in run.missing]))
    return blocks


def build_report(run_dir: str | os.PathLike[str] | Run, *, latency_s: float = DEFAULT_LATENCY_S) -> ReportPaths:
    """Write ``summary.json``, ``analysis.json``, ``figures/*.png``, ``report.md`` and ``report.html``.

    Args:
        run_dir: the run directory (or the already loaded :class:`Run`).
        latency_s: hypothetical per-call policy latency for the latency-aware time table (default 0.1 s,
            a pi0-sized model), shown next to the run's measured latency.

    Returns:
        The written paths.

    Raises:
        FileNotFoundError: no such run directory (or no ``run.json``).
        ValueError: the run has no finished episode (nothing to report), or is malformed.
        OSError: a file could not be written (a full disk); it names the file.
    """
    run = run_dir if isinstance(run_dir, Run) else load_run(run_dir)
    if not run.all_episodes:
        planned = sum(len(u.seeds) for u in run.expected_units)
        raise ValueError(f"nothing to report: the run at {str(run.run_dir)!r} has no finished episodes "
                         f"({planned} planned); run the evaluation first")
    summary = summarize(run)
    # Every file below is written atomically; a failed write (a full disk) names its file.
    summary_path = write_summary(run.run_dir, summary)
    analysis = analyze(run, latency_s=latency_s)
    analysis_path = run.run_dir / ANALYSIS_FILE
    figures = write_figures(run, summary, analysis, run.run_dir / "figures")

    blocks = _document(run, summary, analysis, figures, latency_s)
    md_path = atomic_write_text(run.run_dir / "report.md", render_markdown(blocks, run.run_dir))
    html_path = atomic_write_text(run.run_dir / "report.html", render_html(blocks, f"dvac report: {run.run_dir.name}"))
    return ReportPaths(summary_path, analysis_path, md_path, html_path, tuple(p for p, _ in figures))


def _document(run: Run, summary: Mapping[str, Any], analysis: Mapping[str, Any],
              figures: Sequence[tuple[Path, str]], latency_s: float) -> list[Block]:
    blocks = [Block("h1", text=f"dvac benchmark report: {run.run_dir.name}"),
              Block("p", text=f"Preset: {run.preset or '–'}. Measured policy latency "
                               f"{fmt(run.policy_latency_s, 4)} s per call; control period "
                               f"{fmt(run.control_period_s, 4)} s per step.")]
    blocks += _missing_blocks(run, summary)
    blocks += [Block("h2", text="Headline"), Block("list", text="headline", items=tuple(headlines(run, summary)))]

    blocks += [Block("h2", text="Summary"), table(
        ["task", "condition", "method", "episodes", "success", "95 % CI", "replans", "steps", "NFE",
         "N_exec mean", "task time (s)"],
        [(task_cell(r, summary), r["condition"], r["method"], r["episodes"], fmt(r["success_rate"]),
          f"[{fmt(r['success_ci95'][0])}, {fmt(r['success_ci95'][1])}]", fmt(r["replans_mean"], 1),
          fmt(r["steps_mean"], 1), fmt(r["nfe_mean"], 0), fmt(r["exec_len_mean"]), fmt(r["task_time_s_mean"]))
         for r in summary["rows"]])]
    if summary.get("pooled_over_train_seeds"):
        blocks += [Block("h3", text=f"Pooled over the training seeds {summary['train_seeds']}"),
                   Block("p", text="Each training seed's policy is one draw of the recipe: the rows above answer for "
                                   "one trained policy, these for the recipe (episodes of every seed together)."),
                   table(["task", "condition", "method", "train seeds", "episodes", "success", "95 % CI",
                          "success per seed", "replans"],
                         [(r["task"], r["condition"], r["method"], ", ".join(str(s) for s in r["train_seeds"]),
                           r["episodes"], fmt(r["success_rate"]),
                           f"[{fmt(r['success_ci95'][0])}, {fmt(r['success_ci95'][1])}]",
                           " / ".join(fmt(x) for x in r["per_seed_success"]), fmt(r["replans_mean"], 1))
                          for r in summary["pooled_over_train_seeds"]])]

    frontier_figures = [(p, c) for p, c in figures if p.name.startswith("frontier_")]
    figures = [(p, c) for p, c in figures if not p.name.startswith("frontier_")]
    blocks += frontier_blocks(summary, frontier_figures)
    blocks += baseline_blocks(summary, DEFAULT_BASELINE)
    blocks += reaction_blocks(summary.get("reaction") or {})
    blocks += choice_window_blocks(summary.get("choice_window") or {})

    blocks += [Block("h2", text="Paired breakdown (identical seeds, exact McNemar)")]
    if summary["paired"]:
        blocks.append(Block("p", text=f"p (Holm): Holm's step-down adjustment over all {len(summary['paired'])} "
                                       "paired tests of the run; a difference counts at "
                                       f"{SIGNIFICANCE_LEVEL:g} family-wise when p (Holm) < {SIGNIFICANCE_LEVEL:g}."))
        blocks.append(table(["task", "condition", "DVAC", "baseline", "pairs", "both", "baseline only",
                              "DVAC only", "neither", "p", "p (Holm)"],
                             [(task_cell(p, summary), p["condition"], p["dvac_method"], p["baseline_method"], p["n_pairs"],
                               p["both"], p["baseline_only"], p["dvac_only"], p["neither"], fmt_p(p["p_value"]),
                               fmt_p(p["p_holm"])) for p in summary["paired"]]))
    else:
        blocks.append(Block("p", text="No DVAC method and fixed baseline share seeds in any task and condition."))

    blocks += [Block("h2", text="Phase-label sanity"), table(
        ["task", "episodes", "steps", "fraction OPERATING", "OPERATING segments / episode", "episodes without OPERATING"],
        [(r["task"], r["episodes"], r["steps"], fmt(r["fraction_operating"]), fmt(r["segments_per_episode_mean"]),
          r["episodes_without_operating"]) for r in analysis["phase_labels"]])]

    blocks += [Block("h2", text="Latency-aware task time"),
               Block("p", text="time = steps × control period + policy calls × latency: every replan blocks the "
                                f"robot. Shown at the measured latency and at {latency_s:g} s per call."),
               table(["task", "condition", "method", "steps", "replans", "time @ measured (s)",
                       f"time @ {latency_s:g} s (s)"],
                      [(task_cell(r, summary), r["condition"], r["method"], fmt(r["steps_mean"], 1),
                        fmt(r["replans_mean"], 1),
                        fmt(r["time_measured_s"]), fmt(r["time_at_latency_s"])) for r in analysis["latency"]])]

    used = analysis["episodes_used"]
    blocks += [Block("h2", text="Offline phase-correlation scan"),
               Block("p", text=f"{analysis['replay_note']} Episodes used: {used['count']} "
                                f"({', '.join(used['methods'])}), {used['calls']} calls. Negative r = shorter chunks "
                                "while OPERATING."),
               table(["setting", "r (pooled)", "p", "N_exec mean", "N_exec MOVING", "N_exec OPERATING", "note"],
                      [(e["label"], fmt(e["pooled"]["r"], 3), fmt_p(e["pooled"]["p"]), fmt(e["pooled"]["n_exec_mean"]),
                        fmt(e["pooled"]["n_exec_mean_moving"]), fmt(e["pooled"]["n_exec_mean_operating"]),
                        e["pooled"]["reason"] or "") for e in analysis["sweep"]])]
    if analysis["online_consistency"]:
        blocks.append(Block("p", text="Replay check (each DVAC method replayed with its own settings on its own "
                                       "traces must reproduce its recorded N_exec): " + "; ".join(
            f"{c['method']} {c['matching_calls']}/{c['calls']} calls" for c in analysis["online_consistency"]) + "."))

    blocks.append(Block("h2", text="Figures"))
    blocks += [Block("figure", text=caption, path=path) for path, caption in figures]
    if run.notes:
        blocks += [Block("h2", text="Loading notes"), Block("list", items=tuple(run.notes))]
    blocks += [Block("h2", text="Versions"), table(["package", "version"],
                                                     [(k, str(v)) for k, v in sorted(run.versions.items())])]
    return blocks
