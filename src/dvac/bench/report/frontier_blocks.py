"""The report's cost-frontier section: per-case and pooled gap tables, the paper-style table, the figures."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dvac.bench.analysis.frontier import AXIS_LABELS
from dvac.bench.analysis.run import unique
from dvac.bench.analysis.summary import case_key, case_title, task_cell
from dvac.bench.report.frontier_figures import frontier_figure_name
from dvac.bench.report.headline_text import fmt_gap
from dvac.bench.report.render import Block, fmt, table

__all__ = ["frontier_blocks", "baseline_blocks"]


def _gap_key(row: Mapping[str, Any]) -> float:
    gap = row.get("frontier_gap")
    return -float(gap) if gap is not None and gap == gap else float("inf")  # nan / None sort last


def _note(row: Mapping[str, Any]) -> str:
    notes = []
    if row.get("frontier_extrapolated"):
        notes.append("cheaper than every fixed N: frontier extrapolated")
    elif row.get("frontier_position") == "above":
        notes.append("costlier than the best fixed N (frontier flat there)")
    if row.get("null_extrapolated"):
        notes.append("null curve extrapolated (outside the random methods' N_exec)")
    return "; ".join(notes)


def _case_table(rows: Sequence[Mapping[str, Any]]) -> Block:
    return table(
        ["method", "kind", "success [95 % CI]", "calls / episode", "NFE / episode", "calls / 100 steps", "N_exec mean",
         "frontier gap [95 % CI]", "cross-fitted gap [95 % CI]", "gap on NFE", "gap on calls / 100 steps", "null gap [95 % CI]", "note"],
        [(r["method"], r["kind"], f"{fmt(r['success_rate'])} [{fmt(r['success_ci95'][0])}, {fmt(r['success_ci95'][1])}]",
          fmt(r["replans_mean"], 1), fmt(r["nfe_mean"], 0), fmt(r["calls_per_100_steps"], 1), fmt(r["exec_len_mean"]),
          fmt_gap(r["frontier_gap"], r["frontier_gap_ci95"]),
          fmt_gap(r.get("frontier_gap_xfit"), r.get("frontier_gap_xfit_ci95")),
          fmt_gap(r["frontier_gap_nfe"], r["frontier_gap_nfe_ci95"]),
          fmt_gap(r["frontier_gap_per_100_steps"], r["frontier_gap_per_100_steps_ci95"]),
          fmt_gap(r["null_gap"], r["null_gap_ci95"]), _note(r))
         for r in sorted(rows, key=_gap_key)])


def frontier_blocks(summary: Mapping[str, Any], figures: Sequence[tuple[Path, str]]) -> list[Block]:
    """The "Cost frontier" section: method, then per case its table (sorted by frontier gap) and figure,
    then the gaps pooled over cases. ``figures``: the ``frontier_*.png`` figures with their captions."""
    frontier = summary["frontier"]
    blocks = [Block("h2", text="Cost frontier: which rule wins at equal cost"),
              Block("p", text=f"{frontier['method']} {frontier['resamples']} resamples, seed {frontier['seed']}. "
                               f"The headline axis is {frontier['headline_axis']}; the gaps on "
                               f"{AXIS_LABELS['nfe']} (multi-sample and oracle methods pay their real cost there) "
                               f"and on {AXIS_LABELS['calls_per_100_steps']} (calls per episode reward finishing "
                               "early: a failure runs to the step limit) are shown beside it. A fixed method's "
                               "gap is <= 0 by construction (0 on the envelope), and that maximum over noisy points sets the "
                               "bar above the true curve, so it reads every method low. The cross-fitted gap "
                               "does not: " + frontier.get("xfit_method", "") + " The calibration table after the "
                               "cases shows the fixed horizons' own gaps on both sticks.")]
    by_name = {path.name: (path, caption) for path, caption in figures}
    for case in frontier["cases"]:
        rows = [r for r in summary["rows"] if case_key(r) == case_key(case)]
        envelope = case["curves"]["calls"]["envelope"]
        blocks.append(Block("h3", text=f"{case_title(case, summary)} ({case['n_seeds']} layout seeds)"))
        blocks.append(Block("p", text=("Frontier (envelope on calls per episode): " + ", ".join(envelope) + ". "
                                       if envelope else "No fixed-horizon method: no frontier. ")
                                      + ("Null model: " + ", ".join(p["method"] for p in
                                                                    case["curves"]["null"]["random_points"]) + "."
                                         if case["null_model"] else
                                         "Null model: fewer than 2 random-length methods, so no null gap.")))
        blocks.append(_case_table(rows))
        for name, (path, caption) in by_name.items():
            if name.startswith("frontier_") and name.endswith(".png") and _case_of(name, case):
                blocks.append(Block("figure", text=caption, path=path))
    pooled = frontier["pooled"]
    if len(frontier["cases"]) > 1 and pooled:
        blocks.append(Block("h3", text=f"Pooled over the {len(frontier['cases'])} cases (each case weighted equally)"))

        def cell(entry: Mapping[str, Any] | None) -> str:
            return "–" if entry is None else fmt_gap(entry["gap"], entry["ci95"]) + f" ({entry['cases']} cases)"

        blocks.append(table(["method", "kind", "cases", "frontier gap [95 % CI]", "cross-fitted gap [95 % CI]",
                             "gap on NFE", "gap on calls / 100 steps", "null gap [95 % CI]"],
                            [(p["method"], p["kind"], p["cases"], cell(p["frontier"]["calls"]), cell(p.get("xfit")),
                              cell(p["frontier"]["nfe"]),
                              cell(p["frontier"]["calls_per_100_steps"]), cell(p["null"]))
                             for p in sorted(pooled, key=lambda p: -(p["frontier"]["calls"] or {"gap": -9.0})["gap"])]))
    by_seed = frontier.get("pooled_by_train_seed") or []
    if by_seed and pooled:
        blocks.extend(_by_seed_blocks(by_seed, pooled))
    calibration = frontier.get("calibration") or []
    if calibration:
        blocks.append(Block("h3", text="Calibration of the measuring stick: the fixed horizons' own gaps"))
        blocks.append(Block("p", text="A fixed horizon on the true frontier has a true gap of 0. The envelope reads "
                                      "it <= 0 (its own noise sets the bar); the cross-fitted gap should read it ~0, "
                                      "and < 0 only for a horizon truly off the frontier. Pooled over the cases each "
                                      "ran in (each case weighted equally)."))
        blocks.append(table(["fixed horizon", "cases", "envelope gap [95 % CI]", "cross-fitted gap [95 % CI]"],
                            [(c["method"], c["cases"], fmt_gap(c["envelope_gap"], c["envelope_gap_ci95"]),
                              fmt_gap(c["xfit_gap"], c["xfit_gap_ci95"])) for c in calibration]))
    return blocks


def _case_of(name: str, case: Mapping[str, Any]) -> bool:
    return name == frontier_figure_name(case)


def baseline_blocks(summary: Mapping[str, Any], baseline: str) -> list[Block]:
    """The paper's own framing: Δ success (bootstrap CI) and Δ replans % against one named fixed baseline."""
    blocks = [Block("h2", text=f"Against the default fixed baseline ({baseline})"),
              Block("p", text=f"The paper's framing: each method against {baseline} on the same layout seeds "
                               "(openpi's LIBERO default replans every 5 of 10 actions). Δ replans % = 100 × (calls / "
                               f"{baseline}'s calls − 1); a negative value saves replans. Read with the frontier gap: "
                               "saving replans at a success cost may still sit on the frontier.")]
    rows = summary["vs_baseline"]
    if not rows:
        cases = unique(case_key(r) for r in summary["rows"])
        return blocks + [Block("p", text=f"{baseline} did not run in any of the {len(cases)} case(s), so there is "
                                          "no such table.")]
    success = {(*case_key(r), r["method"]): r for r in summary["rows"]}
    blocks.append(table(["task", "condition", "method", "success", f"Δ success vs {baseline} [95 % CI]", "replans",
                         "Δ replans %"],
                        [(task_cell(r, summary), r["condition"], r["method"],
                          fmt(success[(*case_key(r), r["method"])]["success_rate"]),
                          fmt_gap(r["d_success"], r["d_success_ci95"]),
                          fmt(success[(*case_key(r), r["method"])]["replans_mean"], 1),
                          "–" if r["d_replans_pct"] is None or r["d_replans_pct"] != r["d_replans_pct"]
                          else f"{r['d_replans_pct']:+.0f} %") for r in rows]))
    return blocks


def _survives(entries: Sequence[Mapping[str, Any] | None]) -> str:
    """Whether a gap's 95 % CI excludes 0 on the same side at every training seed."""
    if any(e is None or e["ci95"] is None for e in entries):
        return "–"
    if all(e["ci95"][0] > 0 for e in entries):
        return "yes, above 0"
    if all(e["ci95"][1] < 0 for e in entries):
        return "yes, below 0"
    return "no"


def _by_seed_blocks(by_seed: Sequence[Mapping[str, Any]], pooled: Sequence[Mapping[str, Any]]) -> list[Block]:
    """The pooled frontier gap per training seed beside the one over every seed, and whether it survives."""
    seeds = [entry["train_seed"] for entry in by_seed]
    per_seed = [{p["method"]: p["frontier"]["calls"] for p in entry["pooled"]} for entry in by_seed]
    rows = []
    for p in sorted(pooled, key=lambda p: -(p["frontier"]["calls"] or {"gap": -9.0})["gap"]):
        entries = [gaps.get(p["method"]) for gaps in per_seed]
        rows.append((p["method"], p["kind"], *("–" if e is None else fmt_gap(e["gap"], e["ci95"]) for e in entries),
                     "–" if p["frontier"]["calls"] is None else fmt_gap(p["frontier"]["calls"]["gap"],
                                                                       p["frontier"]["calls"]["ci95"]),
                     _survives(entries)))
    return [Block("h3", text="Pooled frontier gaps per training seed"),
            Block("p", text="Each training seed trains one policy per case; a gap pooled over one seed's cases "
                            "answers for those policies, the gap over every seed for the recipe. It survives where "
                            "its 95 % CI excludes 0 on the same side at every seed."),
            table(["method", "kind", *(f"seed {s}" for s in seeds), "every seed", "survives every seed"], rows)]
