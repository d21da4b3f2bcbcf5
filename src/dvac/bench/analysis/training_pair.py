"""Two trainings of the same cases side by side: a multimodal run beside its unimodal control.

``dvac bench --preset multimodal`` and ``--preset multimodal-control`` train on K = 2 and K = 1 expert modes
with the same recipe, tasks, methods and evaluation layouts. :func:`compare_trainings` pairs them by (task,
condition, training seed, method, layout seed) and reports, per case and pooled over cases:

* per method and training: success, calls, the frontier gap, the cross-fitted frontier gap and the null gap
  [95 % CI] (:func:`~dvac.bench.analysis.frontier.case_frontier`, each run on its own fixed frontier);
* the difference multimodal - control of success and of each gap, paired: both runs' bootstraps resample the
  same layout seeds (the stream is fixed by the case's names, :func:`~dvac.bench.analysis.frontier.bootstrap_stream`,
  and both cases have the same seeds), so the b-th resample of one is the b-th of the other;
* the mechanism: each run's choice-window block (V_total and N_exec inside vs outside the window, mode
  switches) and the step-matched contrast (V_total at the same steps of the same layouts, multimodal minus
  control, inside and outside the window), per case and pooled over cases (layouts of every task resampled).

Two runs that differ in anything but K (and the preset's name) are refused: a difference in their success
would then not be the training's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dvac.bench.analysis.choice_window import (
    ModeTemplates,
    cached_templates,
    case_layout,
    choice_window_summary,
    run_num_modes,
    step_matched_contrast,
)
from dvac.bench.analysis.frontier import (
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_RESAMPLES,
    HEADLINE_AXIS,
    bootstrap_stream,
    case_data,
    case_frontier,
    case_means,
    percentile_ci,
    pool_cases,
    resample_weights,
)
from dvac.bench.analysis.run import Run, unique
from dvac.execution import kind_role

__all__ = ["PAIRED_CONFIG_EXEMPT", "compare_trainings", "check_pairable"]

PAIRED_CONFIG_EXEMPT = frozenset({"name", "demo_modes"})
"""The ``run.json`` config fields two paired runs may differ in: the preset's name and K."""

_SIDES = ("multimodal", "control")


def check_pairable(multimodal: Run, control: Run) -> None:
    """Raise ``ValueError`` unless ``control`` is ``multimodal``'s unimodal control.

    Required: K > 1 in the first and K = 1 in the second; every config field but :data:`PAIRED_CONFIG_EXEMPT`
    equal; the same units with episodes; the same layout seeds in every unit.
    """
    k_a, k_b = run_num_modes(multimodal), run_num_modes(control)
    if k_a < 2:
        raise ValueError(f"multimodal run {multimodal.run_dir} was trained on demo_modes={k_a}, not > 1")
    if k_b != 1:
        raise ValueError(f"control run {control.run_dir} was trained on demo_modes={k_b}, not 1")
    cfg_a, cfg_b = dict(multimodal.config or {}), dict(control.config or {})
    differ = sorted(k for k in set(cfg_a) | set(cfg_b)
                    if k not in PAIRED_CONFIG_EXEMPT and cfg_a.get(k) != cfg_b.get(k))
    if differ:
        shown = "; ".join(f"{k}: {cfg_a.get(k)!r} vs {cfg_b.get(k)!r}" for k in differ[:4])
        raise ValueError(f"the runs differ in more than the demonstrations' modes ({', '.join(differ)}): {shown}")
    units_a, units_b = set(multimodal.units), set(control.units)
    if units_a != units_b:
        only_a = sorted(str(k) for k in units_a - units_b)[:3]
        only_b = sorted(str(k) for k in units_b - units_a)[:3]
        raise ValueError(f"the runs have different finished units: only in the multimodal run {only_a}, "
                         f"only in the control {only_b}")
    for key in multimodal.units:
        seeds_a = [int(ep.seed) for ep in multimodal.episodes[key]]
        seeds_b = [int(ep.seed) for ep in control.episodes[key]]
        if sorted(seeds_a) != sorted(seeds_b):
            raise ValueError(f"unit {key}: the runs finished different layout seeds "
                             f"({len(seeds_a)} vs {len(seeds_b)}; first differing: "
                             f"{sorted(set(seeds_a) ^ set(seeds_b))[:5]})")


def _gap(entry: Mapping[str, Any] | None) -> dict[str, Any] | None:
    return None if entry is None else {"gap": entry["gap"], "ci95": entry["ci95"]}


def _side(method: Mapping[str, Any]) -> dict[str, Any]:
    """One training's numbers of one method of one case."""
    return {"episodes": method["episodes"], "success": method["success"], "calls": method[HEADLINE_AXIS],
            "n_exec": method["n_exec"], "frontier": _gap(method["frontier"][HEADLINE_AXIS]),
            "xfit": _gap(method["xfit"]), "null": _gap(method["null"])}


def _paired_case(run_a: Run, run_b: Run, case: tuple[str, str, int], resamples: int, seed: int
                 ) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]], dict[str, dict[str, Any]]]:
    """One case: both trainings' rows and the paired differences; also the resampled differences and each
    side's :func:`~dvac.bench.analysis.frontier.case_frontier` (for pooling)."""
    task, condition, train_seed = case
    data, frontier = {}, {}
    for side, run in zip(_SIDES, (run_a, run_b), strict=True):
        episodes = {k.method: run.episodes[k] for k in run.units if k.case == case}
        data[side] = case_data(task, condition, episodes, train_seed)
        frontier[side] = case_frontier(data[side], resamples=resamples, seed=seed)
    a, b = data["multimodal"], data["control"]
    if not np.array_equal(a.seeds, b.seeds) or a.methods != b.methods:
        raise ValueError(f"case {case}: the runs' seeds or methods differ")  # check_pairable makes this unreachable
    # The same stream and seeds: the b-th resample draws the same layouts in both runs (paired bootstrap).
    weights = resample_weights(a.seeds.size, resamples, bootstrap_stream(seed, task, condition, train_seed))
    success = {side: case_means(d, weights * d.mask[0])["success"] for side, d in data.items()}
    methods, boot = {}, {}
    for i, name in enumerate(a.methods):
        fa, fb = frontier["multimodal"], frontier["control"]
        row = {side: _side(frontier[side]["methods"][name]) for side in _SIDES}
        d_success = success["multimodal"][:, i] - success["control"][:, i]
        diff: dict[str, Any] = {"success": {"diff": float(d_success[0]), "ci95": percentile_ci(d_success[1:])}}
        boot[name] = {"success": d_success[1:]}
        for key, axis in (("frontier", HEADLINE_AXIS), ("xfit", "xfit"), ("null", "null")):
            ga, gb = row["multimodal"][key], row["control"][key]
            if ga is None or gb is None or not np.isfinite(ga["gap"]) or not np.isfinite(gb["gap"]):
                diff[key] = None
                continue
            d = fa["boot"][name][axis] - fb["boot"][name][axis]
            diff[key] = {"diff": float(ga["gap"] - gb["gap"]), "ci95": percentile_ci(d)}
            boot[name][key] = d
        row["diff"] = diff
        row["kind"] = a.kinds[i]
        row["role"] = kind_role(a.kinds[i])
        methods[name] = row
    return ({"task": task, "condition": condition, "train_seed": train_seed, "n_seeds": int(a.seeds.size),
             "methods": methods}, boot, frontier)


def _pool(cases: Sequence[Mapping[str, Any]], boots: Sequence[Mapping[str, Mapping[str, np.ndarray]]]
          ) -> dict[str, Any]:
    """Per method: each side's gaps and the differences averaged over the cases that have them (equal weights;
    the CI pairs the b-th resample of every case, as :func:`~dvac.bench.analysis.frontier.pool_cases` does)."""
    names = list(dict.fromkeys(m for c in cases for m in c["methods"]))
    pooled = {}
    for name in names:
        having = [(c, b) for c, b in zip(cases, boots, strict=True) if name in c["methods"]]
        entry: dict[str, Any] = {"cases": len(having), "kind": having[0][0]["methods"][name]["kind"],
                                 "role": having[0][0]["methods"][name]["role"]}
        for side in _SIDES:
            rows = [c["methods"][name][side] for c, _ in having]
            entry[side] = {"success": float(np.mean([r["success"] for r in rows])),
                           "calls": float(np.mean([r["calls"] for r in rows]))}
        diff: dict[str, Any] = {}
        for key in ("success", "frontier", "xfit", "null"):
            used = [(c["methods"][name]["diff"][key], b[name][key]) for c, b in having
                    if c["methods"][name]["diff"][key] is not None]
            if len(used) != len(having):
                diff[key] = None
                continue
            diff[key] = {"diff": float(np.mean([u["diff"] for u, _ in used])),
                         "ci95": percentile_ci(np.mean(np.stack([s for _, s in used]), axis=0))}
        entry["diff"] = diff
        pooled[name] = entry
    return pooled


def compare_trainings(multimodal: Run, control: Run, *, resamples: int = DEFAULT_RESAMPLES,
                      seed: int = DEFAULT_BOOTSTRAP_SEED,
                      templates: Mapping[str, Mapping[int, ModeTemplates]] | None = None) -> dict[str, Any]:
    """The multimodal run beside its unimodal control (module docstring); :func:`check_pairable` first.

    ``templates``: task -> layout seed -> the modes' templates (default: the multimodal run's cache,
    :func:`~dvac.bench.analysis.choice_window.cached_templates`, rolled out on first use).

    Returns:
        ``{"num_modes", "runs", "cases", "pooled", "pooled_gaps", "choice_window", "step_matched",
        "step_matched_pooled"}``: ``cases[i]["methods"][name]`` = ``{multimodal, control, diff, kind, role}``,
        each side ``{episodes, success, calls, n_exec, frontier, xfit, null}`` (gaps ``{gap, ci95}``) and
        ``diff`` = ``{success, frontier, xfit, null}`` (``{diff, ci95}``, multimodal - control, or None);
        ``pooled[name]``: both sides' mean success and calls and the pooled differences; ``pooled_gaps``:
        each side's pooled gaps (:func:`~dvac.bench.analysis.frontier.pool_cases`); ``choice_window``: each
        run's block (:func:`~dvac.bench.analysis.choice_window.choice_window_summary`, the control read on the
        multimodal run's windows); ``step_matched``: per case, :func:`step_matched_contrast` rows;
        ``step_matched_pooled``: the same over every case's layouts.
    """
    check_pairable(multimodal, control)
    num_modes = run_num_modes(multimodal)
    cases, boots, frontiers = [], [], {side: [] for side in _SIDES}
    for case in unique(key.case for key in multimodal.units):
        entry, boot, frontier = _paired_case(multimodal, control, case, resamples, seed)
        cases.append(entry)
        boots.append(boot)
        for side in _SIDES:
            frontiers[side].append(frontier[side])
    pooled_gaps = {side: {p["method"]: {"frontier": p["frontier"][HEADLINE_AXIS], "xfit": p.get("xfit"),
                                        "null": p.get("null")} for p in pool_cases(frontiers[side])}
                   for side in _SIDES}

    max_steps = int(multimodal.config.get("max_episode_steps", 300))
    templates = dict(templates or {})
    windows, step_matched = {}, []
    all_a, all_b = [], []
    for task, condition, train_seed in unique(key.case for key in multimodal.units):
        eps_a = [e for k in multimodal.units if k.case == (task, condition, train_seed) for e in multimodal.episodes[k]]
        eps_b = [e for k in control.units if k.case == (task, condition, train_seed) for e in control.episodes[k]]
        seeds = sorted({int(e.seed) for e in eps_a})
        templates[task] = templates.get(task) or cached_templates(multimodal.run_dir, task, seeds, num_modes, max_steps)
        case_windows = {s: t.window for s, t in templates[task].items()}
        step_matched.append({"task": task, "condition": condition, "train_seed": train_seed,
                             "rows": step_matched_contrast(eps_a, eps_b, case_windows, resamples=resamples)})
        windows.update({(task, condition, train_seed, s): w for s, w in case_windows.items()})
        all_a += eps_a
        all_b += eps_b
    # The control's config says K = 1; its episodes are read on the multimodal run's windows and templates.
    control_as_k = dataclasses.replace(control, config={**control.config, "demo_modes": num_modes})
    return {
        "num_modes": num_modes,
        "runs": {"multimodal": str(multimodal.run_dir), "control": str(control.run_dir)},
        "resamples": resamples, "seed": seed,
        "cases": cases,
        "pooled": _pool(cases, boots),
        "pooled_gaps": pooled_gaps,
        "choice_window": {"multimodal": choice_window_summary(multimodal, templates=templates, resamples=resamples),
                          "control": choice_window_summary(control_as_k, templates=templates, resamples=resamples)},
        "step_matched": step_matched,
        "step_matched_pooled": step_matched_contrast(all_a, all_b, windows, resamples=resamples, layout=case_layout),
    }

