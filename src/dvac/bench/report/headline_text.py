"""Headline sentences, all computed from ``summary.json``: per case the DVAC-vs-best-fixed paired verdict (raw
and Holm-adjusted), who beats the fixed-horizon cost frontier and the random-length null model (CI excluding
zero), whether an oracle found headroom, and which paired tests survive Holm's adjustment."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from dvac.bench.analysis.run import Run, unique
from dvac.bench.analysis.summary import case_key, case_title
from dvac.bench.report.render import fmt_p
from dvac.execution import DEPLOYABLE, FIXED, NULL_MODEL, ORACLE, kind_role

__all__ = ["SIGNIFICANCE_LEVEL", "PAPER_DEFAULT_ALPHA", "method_label", "primary_dvac", "best_fixed", "headlines",
           "fmt_gap", "ci_side", "frontier_headlines", "holm_headline"]

SIGNIFICANCE_LEVEL = 0.05
"""Two-sided level at which a McNemar difference is called significant in the headlines."""
PAPER_DEFAULT_ALPHA = 2.0
"""The headline's DVAC method is the one with this alpha (the paper's default) when the run has it."""


def method_label(strategy: Mapping[str, Any], method: str = "") -> str:
    """Human label for a strategy: ``"fixed-8"``, ``"DVAC α=2"`` or ``"DVAC τ=0.01"``.

    A strategy of another kind is labelled by its method name, else by its kind.
    """
    kind = strategy.get("kind")
    if kind == "fixed":
        return method or f"fixed-{strategy.get('n')}"
    if kind != "dvac":
        return method or str(kind)
    if strategy.get("tau") is not None:
        return f"DVAC τ={float(strategy['tau']):g}"
    return f"DVAC α={float(strategy.get('alpha', PAPER_DEFAULT_ALPHA)):g}"


def primary_dvac(methods: Sequence[str], run: Run) -> str | None:
    """The headline DVAC method: alpha = paper default if present, else the first DVAC method."""
    dvac = [m for m in methods if run.method_kind(m) == "dvac"]
    for m in dvac:
        s = run.strategy(m)
        if s.get("tau") is None and s.get("alpha") is not None and float(s["alpha"]) == PAPER_DEFAULT_ALPHA:
            return m
    return dvac[0] if dvac else None


def best_fixed(rows: Sequence[Mapping[str, Any]], run: Run) -> Mapping[str, Any] | None:
    """Fixed baseline row with the highest success rate (ties: fewer replans)."""
    fixed = [r for r in rows if run.method_kind(r["method"]) == "fixed"]
    if not fixed:
        return None
    return sorted(fixed, key=lambda r: (-r["success_rate"], r["replans_mean"]))[0]


def headlines(run: Run, summary: Mapping[str, Any]) -> list[str]:
    """One sentence per task and condition: the headline DVAC method against the best fixed baseline."""
    out = []
    for case in unique(case_key(r) for r in summary["rows"]):
        rows = [r for r in summary["rows"] if case_key(r) == case]
        by_method = {r["method"]: r for r in rows}
        head = f"{case_title(rows[0], summary)}: "
        primary = primary_dvac(list(by_method), run)
        best = best_fixed(rows, run)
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
        pair = next((p for p in summary["paired"] if (*case_key(p), p["dvac_method"], p["baseline_method"])
                     == (*case, primary, best["method"])), None)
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
            sentence += (f"; McNemar p={fmt_p(pair['p_value'])} on {pair['n_pairs']} paired seeds "
                         f"({pair['dvac_only']} DVAC-only vs {pair['baseline_only']} baseline-only successes): "
                         f"{verdict}")
            if pair.get("p_holm") is not None:
                survives = pair["p_holm"] < SIGNIFICANCE_LEVEL
                family = len(summary["paired"])
                sentence += (f"; Holm-adjusted over the run's {family} paired test{'s' if family != 1 else ''} p="
                             f"{fmt_p(pair['p_holm'])}, {'significant' if survives else 'not significant'}")
            sentence += "."
        others = [m for m in by_method if m != primary and run.method_kind(m) == "dvac"]
        if others:
            sentence += " Other DVAC settings: " + ", ".join(
                f"{m} {by_method[m]['success_rate']:.2f} ({by_method[m]['replans_mean']:.1f} replans)" for m in others
            ) + "."
        out.append(head + sentence)
    return out + frontier_headlines(summary) + [holm_headline(summary)]


def fmt_gap(gap: Any, ci: Any) -> str:
    """``+0.05 [+0.01, +0.09]`` (a gap with its CI), ``–`` when there is none."""
    if not _finite(gap):
        return "–"
    return f"{float(gap):+.2f}" + (f" [{float(ci[0]):+.2f}, {float(ci[1]):+.2f}]" if ci else " [no CI]")


def _finite(x: Any) -> bool:
    return x is not None and math.isfinite(float(x))


def ci_side(ci: Any) -> int:
    """+1 when a CI lies entirely above zero, -1 entirely below, 0 when it contains zero or is missing."""
    if not ci:
        return 0
    return 1 if ci[0] > 0 else (-1 if ci[1] < 0 else 0)


def _listing(rows: Sequence[Mapping[str, Any]], gap: str) -> str:
    return ", ".join(f"{r['method']} {fmt_gap(r[gap], r[gap + '_ci95'])}" for r in rows)


def _verdict(rows: Sequence[Mapping[str, Any]], gap: str, what: str) -> str:
    """Who beats a reference (CI above zero), or the best point estimate when nobody does; who is below it."""
    rows = [r for r in rows if _finite(r.get(gap))]
    if not rows:
        return f"no method to compare with {what}"
    above = sorted((r for r in rows if ci_side(r[gap + "_ci95"]) > 0), key=lambda r: -r[gap])
    below = [r for r in rows if ci_side(r[gap + "_ci95"]) < 0]
    if above:
        text = f"{_listing(above, gap)} {'beats' if len(above) == 1 else 'beat'} {what} (CI above zero)"
    else:
        best = max(rows, key=lambda r: r[gap])
        text = f"no method's CI lies above zero, so none beats {what} (best: {_listing([best], gap)})"
    if below:
        text += f"; below it (CI under zero): {_listing(below, gap)}"
    return text


def frontier_headlines(summary: Mapping[str, Any]) -> list[str]:
    """Per case: the frontier-gap verdict, the null-model verdict and the oracle's headroom; then the pooled one."""
    frontier = summary.get("frontier")
    if not frontier:
        return []
    out = []
    cases = {case_key(c): c for c in frontier["cases"]}
    for case in unique(case_key(r) for r in summary["rows"]):
        rows = [r for r in summary["rows"] if case_key(r) == case]
        head = (f"{case_title(rows[0], summary)}, cost frontier (success minus the fixed-horizon frontier at the "
                f"method's own {frontier['headline_axis']}; paired bootstrap 95 % CI over {cases[case]['n_seeds']} "
                f"layout seeds, {frontier['resamples']} resamples): ")
        if not any(kind_role(r["kind"]) == FIXED for r in rows):
            out.append(head + "no fixed-horizon method finished here, so there is no frontier.")
            continue
        rules = [r for r in rows if kind_role(r["kind"]) in (DEPLOYABLE, NULL_MODEL)]  # judged by the frontier
        oracles = [r for r in rows if kind_role(r["kind"]) == ORACLE]
        text = head + _verdict(rules, "frontier_gap", "the frontier") + "."
        cheap = [r["method"] for r in rules + oracles if r.get("frontier_extrapolated")]
        if cheap:
            text += (f" Cheaper than every fixed horizon (frontier extrapolated at the cheapest's success): "
                     f"{', '.join(cheap)}.")
        if cases[case]["null_model"]:
            text += " Null model (the random-length curve at the method's own mean N_exec): " + _verdict(
                [r for r in rules if kind_role(r["kind"]) == DEPLOYABLE], "null_gap", "the null model") + "."
        else:
            text += " Null model: fewer than 2 random-length methods ran here, so there is no null gap."
        if not oracles:
            text += " No oracle ran here, so the headroom of any adaptive rule is not measured."
        else:
            found = [r for r in oracles if ci_side(r["frontier_gap_ci95"]) > 0]
            text += (" Oracle: " + _listing(oracles, "frontier_gap") + (
                ": headroom found (CI above zero)." if found else
                ": no headroom found (no oracle's CI lies above zero): knowing when to replan did not beat the "
                "fixed frontier here."))
        out.append(text)
    pooled = [p for p in frontier["pooled"] if kind_role(p["kind"]) != FIXED and p["frontier"]["calls"] is not None]
    n_cases = len(frontier["cases"])
    if n_cases > 1 and pooled:
        flat = [{"method": p["method"], "g": p["frontier"]["calls"]["gap"], "g_ci95": p["frontier"]["calls"]["ci95"]}
                for p in pooled if kind_role(p["kind"]) != ORACLE]
        out.append(f"Pooled over the {n_cases} cases (each case weighted equally, seeds resampled within each "
                   f"case): " + _verdict(flat, "g", "the frontier") + ".")
    return out


def holm_headline(summary: Mapping[str, Any]) -> str:
    """Which paired McNemar tests stay significant after Holm's step-down adjustment over all of them."""
    paired = summary["paired"]
    if not paired:
        return "No paired McNemar test ran (no DVAC method shares seeds with a fixed baseline), so nothing to adjust."
    raw = [p for p in paired if p["p_value"] < SIGNIFICANCE_LEVEL]
    kept = [p for p in paired if p.get("p_holm") is not None and p["p_holm"] < SIGNIFICANCE_LEVEL]
    text = (f"Paired McNemar tests: {len(paired)} in the run (every DVAC method against every fixed baseline, per "
            f"case); {len(raw)} have p < {SIGNIFICANCE_LEVEL:g} before adjustment and {len(kept)} survive Holm's "
            f"step-down adjustment over all {len(paired)}")
    if kept:
        text += ": " + "; ".join(
            f"{p['task']} / {p['condition']} {p['dvac_method']} vs {p['baseline_method']} (p={fmt_p(p['p_value'])}, "
            f"Holm p={fmt_p(p['p_holm'])}, {'DVAC' if p['dvac_only'] > p['baseline_only'] else 'the baseline'} better)"
            for p in kept)
    return text + "."
