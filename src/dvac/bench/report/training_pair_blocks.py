"""The report of a multimodal run beside its unimodal control (``dvac compare-trainings``).

The numbers come from :func:`dvac.bench.analysis.training_pair.compare_trainings`; this module lays them out
as blocks and writes ``training_pair.json``, ``training_pair.md`` and ``training_pair.html``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dvac.bench.report.choice_window_blocks import _with_ci
from dvac.bench.report.headline_text import fmt_gap
from dvac.bench.report.render import Block, fmt, render_html, render_markdown, table
from dvac.execution import FIXED

__all__ = ["TRAINING_PAIR_FILES", "training_pair_blocks", "write_training_pair"]

TRAINING_PAIR_FILES = ("training_pair.json", "training_pair.md", "training_pair.html")


def _gap(entry: Mapping[str, Any] | None, key: str = "gap") -> str:
    """A gap (or a difference, ``key="diff"``) with its CI, as every report table writes one."""
    return fmt_gap(None, None) if not entry else fmt_gap(entry.get(key), entry.get("ci95"))


def _outcome(side: Mapping[str, Any]) -> str:
    return f"{fmt(side['success'], 2)} ({fmt(side['calls'], 1)})"


def _order(methods: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Fixed horizons first (by calls, most first), then every other method in the run's order."""
    fixed = sorted((m for m, r in methods.items() if r["role"] == FIXED),
                   key=lambda m: -methods[m]["control"]["calls"])
    return fixed + [m for m, r in methods.items() if r["role"] != FIXED]


_OUTCOME_HEADERS = ("method", "success (calls) K>1", "success (calls) K=1", "Δ success [95% CI]",
                    "frontier gap K>1", "frontier gap K=1", "Δ frontier gap", "null gap K>1", "null gap K=1",
                    "Δ null gap", "cross-fitted gap K>1", "cross-fitted gap K=1")


def _outcome_rows(methods: Mapping[str, Mapping[str, Any]]) -> list[tuple[str, ...]]:
    rows = []
    for name in _order(methods):
        r = methods[name]
        a, b, d = r["multimodal"], r["control"], r["diff"]
        rows.append((name, _outcome(a), _outcome(b), _gap(d["success"], "diff"),
                     _gap(a["frontier"]), _gap(b["frontier"]), _gap(d["frontier"], "diff"),
                     _gap(a["null"]), _gap(b["null"]), _gap(d["null"], "diff"),
                     _gap(a["xfit"]), _gap(b["xfit"])))
    return rows


def _pooled_rows(comparison: Mapping[str, Any]) -> list[tuple[str, ...]]:
    pooled, gaps = comparison["pooled"], comparison["pooled_gaps"]
    rows = []
    for name in _order(pooled):
        p = pooled[name]
        ga, gb = gaps["multimodal"].get(name, {}), gaps["control"].get(name, {})
        rows.append((f"{name} ({p['cases']} cases)", _outcome(p["multimodal"]), _outcome(p["control"]),
                     _gap(p["diff"]["success"], "diff"), _gap(ga.get("frontier")), _gap(gb.get("frontier")),
                     _gap(p["diff"]["frontier"], "diff"), _gap(ga.get("null")), _gap(gb.get("null")),
                     _gap(p["diff"]["null"], "diff"), _gap(ga.get("xfit")), _gap(gb.get("xfit"))))
    return rows


def _mechanism_rows(step_rows: list[Mapping[str, Any]], window: Mapping[str, Mapping[str, Any]]
                    ) -> list[tuple[str, ...]]:
    rows = []
    for r in step_rows:
        wa, wb = window["multimodal"].get(r["method"], {}), window["control"].get(r["method"], {})
        rows.append((r["method"], r["layouts"], fmt(r["v_inside_a"], 3), fmt(r["v_inside_b"], 3),
                     _with_ci(r["v_inside_diff"]), _with_ci(r["v_outside_diff"]), _with_ci(r["n_exec_inside_diff"], 2),
                     _with_ci(wa.get("n_exec_diff"), 2), _with_ci(wb.get("n_exec_diff"), 2),
                     fmt(wa.get("switches_mean"), 2), fmt(wb.get("switches_mean"), 2)))
    return rows


_MECHANISM_HEADERS = ("method", "layouts", "V_total in window K>1", "V_total in window K=1",
                      "Δ V_total in window (K>1 − K=1)", "Δ V_total outside", "Δ N_exec in window",
                      "N_exec in − out K>1", "N_exec in − out K=1", "switches / ep K>1", "switches / ep K=1")


def _window_rows(summary: Mapping[str, Any], case: tuple[str, str, int]) -> dict[str, Mapping[str, Any]]:
    """method -> choice-window row of one case of a run's block."""
    for c in summary.get("cases", []):
        if (c["task"], c["condition"], c["train_seed"]) == case:
            return {r["method"]: r for r in c["rows"]}
    return {}


def training_pair_blocks(comparison: Mapping[str, Any]) -> list[Block]:
    """Report blocks of a :func:`~dvac.bench.analysis.training_pair.compare_trainings` result."""
    k = comparison["num_modes"]
    blocks = [
        Block("h1", text=f"Unimodal vs multimodal training (K = {k} demonstration modes vs K = 1)"),
        Block("p", text=f"Multimodal run: {comparison['runs']['multimodal']}; its unimodal control: "
                        f"{comparison['runs']['control']} (the same tasks, recipe, methods and evaluation layouts; "
                        "checked). Success (policy calls per episode) per training; frontier and null gaps each on "
                        "its own run's fixed frontier and random-length curve; Δ = K>1 − K=1, paired: both runs' "
                        "bootstraps resample the same layouts "
                        f"({comparison['resamples']} resamples, percentile 95 % CI). Pooled: each case weighs once."),
        Block("h2", text="Pooled over cases"),
        table(("method", *_OUTCOME_HEADERS[1:]), _pooled_rows(comparison)),
    ]
    for case in comparison["cases"]:
        blocks.append(Block("h2", text=f"{case['task']} {case['condition']} (train seed {case['train_seed']}, "
                                       f"{case['n_seeds']} layouts)"))
        blocks.append(table(_OUTCOME_HEADERS, _outcome_rows(case["methods"])))
    blocks += [
        Block("h1", text="The mechanism: the choice window, step-matched"),
        Block("p", text="V_total at the calls whose chunk spans the layout's choice window (where the expert's "
                        "modes part, from the multimodal run's mode templates), under each training, on the same "
                        "layouts and steps; Δ = K>1 − K=1 per layout, mean over layouts [95 % bootstrap CI over "
                        "layouts]; the same outside the window; N_exec in − out within each run; mode switches "
                        "per episode (both runs read on the same templates)."),
        Block("h2", text="Pooled over cases (each case's layouts its own)"),
        table(_MECHANISM_HEADERS, _mechanism_rows(comparison["step_matched_pooled"], {
            side: {r["method"]: r for r in (comparison["choice_window"][side].get("pooled") or {}).get("rows", [])}
            for side in ("multimodal", "control")})),
    ]
    for entry in comparison["step_matched"]:
        key = (entry["task"], entry["condition"], entry["train_seed"])
        window = {side: _window_rows(comparison["choice_window"][side], key) for side in ("multimodal", "control")}
        blocks.append(Block("h2", text=f"{entry['task']} {entry['condition']} (train seed {entry['train_seed']})"))
        blocks.append(table(_MECHANISM_HEADERS, _mechanism_rows(entry["rows"], window)))
    return blocks


def write_training_pair(multimodal_dir: str | os.PathLike[str], control_dir: str | os.PathLike[str],
                        out_dir: str | os.PathLike[str] | None = None, *, resamples: int | None = None
                        ) -> tuple[Path, ...]:
    """Compare the two runs and write :data:`TRAINING_PAIR_FILES` into ``out_dir`` (default:
    ``MULTIMODAL_DIR/training_pair``), each atomically; returns their paths."""
    from dvac.bench.analysis import load_run
    from dvac.bench.analysis.frontier import DEFAULT_RESAMPLES
    from dvac.bench.analysis.training_pair import compare_trainings
    from dvac.records import atomic_write

    multimodal, control = load_run(multimodal_dir), load_run(control_dir)
    comparison = compare_trainings(multimodal, control, resamples=resamples or DEFAULT_RESAMPLES)
    out = Path(out_dir) if out_dir is not None else Path(multimodal_dir) / "training_pair"
    out.mkdir(parents=True, exist_ok=True)
    blocks = training_pair_blocks(comparison)
    texts = (json.dumps(comparison, indent=1, allow_nan=True) + "\n", render_markdown(blocks, out),
             render_html(blocks, "Unimodal vs multimodal training"))
    paths = tuple(out / name for name in TRAINING_PAIR_FILES)
    for path, text in zip(paths, texts, strict=True):
        atomic_write(path, lambda temp, text=text: temp.write_text(text))
    return paths
