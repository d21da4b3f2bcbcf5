"""The report's choice-window section, from the ``choice_window`` entry of ``summary.json``.

The numbers come from :mod:`dvac.bench.analysis.choice_window`; this module only lays them out as blocks.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from dvac.bench.report.render import Block, fmt, table

__all__ = ["choice_window_blocks"]


def _with_ci(summary: Mapping[str, Any] | None, digits: int = 3) -> str:
    if not summary or summary.get("mean") is None:
        return "–"
    ci = summary.get("ci95")
    return fmt(summary["mean"], digits) + ("" if ci is None else f" [{fmt(ci[0], digits)}, {fmt(ci[1], digits)}]")


def choice_window_blocks(summary: Mapping[str, Any]) -> list[Any]:
    """Report blocks for a :func:`~dvac.bench.analysis.choice_window.choice_window_summary` (none without modes)."""
    if not summary.get("cases"):
        return []
    blocks = [
        Block("h2", text=f"Choice window ({summary['num_modes']} demonstration modes)"),
        Block("p", text="Calls whose chunk spans the layout's choice window (where the expert's modes part: "
                        f"{summary['window']}) against the episode's other calls: per layout the mean V_total and "
                        "N_exec inside and outside, then inside - outside averaged over layouts with a 95 % "
                        "bootstrap CI over layouts. Inside vs outside is also a contrast of phases of motion; "
                        "compare it with the unimodal control's at the same steps. Mode switches: label changes "
                        "of the end-effector path between the modes' templates inside the window (hysteresis "
                        f"{summary['switch_margin_m']} m)."),
    ]
    pooled = summary.get("pooled")
    sections = [(f"{case['task']} {case['condition']} (train seed {case['train_seed']}): "
                 f"{case['layouts_with_window']} layouts with a window.", case["rows"]) for case in summary["cases"]]
    if pooled and pooled["cases"] > 1:
        sections.insert(0, (f"Pooled over {pooled['cases']} cases ({pooled['layouts_with_window']} layouts with a "
                            "window, each case's layouts its own).", pooled["rows"]))
    for text, rows in sections:
        blocks.append(Block("p", text=text))
        blocks.append(table(
            ("method", "layouts", "V_total in", "V_total out", "Δ V_total [95% CI]", "N_exec in", "N_exec out",
             "Δ N_exec [95% CI]", "switches / episode", "share switching"),
            [(r["method"], r["layouts"], fmt(r["v_inside"], 3), fmt(r["v_outside"], 3), _with_ci(r["v_diff"]),
              fmt(r["n_exec_inside"], 1), fmt(r["n_exec_outside"], 1), _with_ci(r["n_exec_diff"], 2),
              fmt(r["switches_mean"], 2), fmt(r["switched_share"], 2))
             for r in rows],
        ))
    return blocks
