"""The choice window: is the denoising variance higher, and are chunks shorter, where the expert's modes part?

A run whose demonstrations were collected with K > 1 expert modes (:mod:`dvac.bench.envs.modes`) has, on each
evaluation layout, a *choice window* ``[start, stop)``: the steps where the modes' paths part, taken from the
modes' noise-free expert rollouts on that layout (:func:`mode_templates`; the union over the K modes). A
policy call at step ``s`` with chunk size H *spans the window* when its chunk ``[s, s + H)`` overlaps it.

* :func:`window_contrast`: per method, mean V_total and N_exec (the executed length decided) at calls that
  span the window vs calls that do not, per layout, and the paired difference (inside - outside) with a
  percentile bootstrap CI over layouts. Inside vs outside is confounded by the phase of motion (V is high
  early in every episode, whatever the training), so the contrast that speaks to multimodality is
* :func:`step_matched_contrast`: the same method on the same layouts under two trainings (multimodal vs its
  unimodal control): mean V_total at the calls inside the window, run A minus run B, paired by layout, and
  the same outside the window: the window is the same steps in both runs, so the phase is matched.
* :func:`count_mode_switches`: along an episode's end-effector path, which mode's template it is nearest to
  inside the window (a label kept until another template is nearer by ``margin`` metres); the number of
  label changes is the episode's mode switches.

Pure functions on arrays and :class:`~dvac.bench.analysis.run.Episode` objects, except
:func:`mode_templates` (MetaWorld rollouts).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvac._validate import require_float, require_int

__all__ = [
    "DEFAULT_SWITCH_MARGIN_M",
    "TEMPLATES_DIR",
    "ModeTemplates",
    "cached_templates",
    "case_layout",
    "choice_window_summary",
    "count_mode_switches",
    "layout_seed",
    "mode_templates",
    "run_num_modes",
    "spans_window",
    "step_matched_contrast",
    "store_templates",
    "window_contrast",
]

DEFAULT_SWITCH_MARGIN_M = 0.02
"""Hysteresis of :func:`count_mode_switches`: another mode must be nearer by this much (metres) to count."""
_RESAMPLES = 2000


@dataclass(frozen=True)
class ModeTemplates:
    """The K modes' noise-free expert paths on one layout, and their choice window."""

    seed: int
    """The layout seed."""
    paths: tuple[np.ndarray, ...]
    """K float64 (T_m, 3) end-effector paths, one per mode."""
    window: tuple[int, int] | None
    """``[start, stop)``: the union of the modes' windows (None where a mode's detour did not finish)."""

    def __post_init__(self) -> None:
        require_int("seed", self.seed, low=0)
        if len(self.paths) < 2:
            raise ValueError(f"ModeTemplates needs >= 2 mode paths, got {len(self.paths)}")
        for path in self.paths:
            if not isinstance(path, np.ndarray) or path.ndim != 2 or path.shape[1] != 3:
                raise ValueError(f"every mode path must be a (T, 3) array, got {getattr(path, 'shape', path)}")
        if self.window is not None:
            start, stop = self.window
            if not 0 <= start < stop:
                raise ValueError(f"window must be [start, stop) with 0 <= start < stop, got {self.window}")

    def to_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "window": None if self.window is None else list(self.window),
                "paths": [np.round(p, 4).tolist() for p in self.paths]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModeTemplates:
        window = d["window"]
        return cls(int(d["seed"]), tuple(np.asarray(p, dtype=np.float64) for p in d["paths"]),
                   None if window is None else (int(window[0]), int(window[1])))


def mode_templates(task: str, seeds: Sequence[int], num_modes: int, max_episode_steps: int = 300) -> list[ModeTemplates]:
    """Every mode's noise-free expert rollout on each layout seed (MetaWorld; about 1 s per layout and mode)."""
    from dvac.bench.data.collection import rollout_expert
    from dvac.bench.envs import EnvConfig, make_env
    from dvac.bench.envs.modes import ModalExpert

    num_modes = require_int("num_modes", num_modes, low=2)
    env = make_env(EnvConfig(task, max_episode_steps=max_episode_steps, terminate_on_success=False), seed=0)
    expert = ModalExpert(task, num_modes)
    out = []
    try:
        for seed in seeds:
            paths, windows = [], []
            for mode in range(num_modes):
                out_ep = _rollout_in_mode(env, expert, int(seed), mode, rollout_expert)
                paths.append(out_ep.observations[:, :3].astype(np.float64))
                windows.append(out_ep.choice_window)
            window = None if any(w is None for w in windows) else (
                min(w[0] for w in windows), max(w[1] for w in windows))
            out.append(ModeTemplates(int(seed), tuple(paths), window))
    finally:
        env.close()
    return out


def _rollout_in_mode(env, expert, seed: int, mode: int, rollout_expert):
    """``rollout_expert`` of ``expert`` forced into ``mode`` (its seed's own draw is ignored)."""
    begin = expert.begin_episode
    expert.begin_episode = lambda layout_seed, _mode=None: begin(layout_seed, mode)
    try:
        return rollout_expert(env, expert, seed, action_noise_std=0.0, steps_after_success=0)
    finally:
        del expert.begin_episode


def spans_window(call_steps: np.ndarray, chunk_size: int, window: tuple[int, int]) -> np.ndarray:
    """bool (C,): whether the chunk ``[s, s + H)`` of each call at step ``s`` overlaps ``window = [start, stop)``."""
    require_int("chunk_size", chunk_size, low=1)
    steps = np.asarray(call_steps, dtype=np.int64)
    start, stop = int(window[0]), int(window[1])
    return (steps < stop) & (steps + chunk_size > start)


def _ci(values: np.ndarray, resamples: int, seed: int) -> list[float] | None:
    """Percentile 95 % bootstrap CI of the mean of ``values`` (one per layout); None below 2 layouts."""
    if values.size < 2:
        return None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.size, size=(resamples, values.size))
    means = values[idx].mean(axis=1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def _summary(values: np.ndarray, resamples: int, seed: int) -> dict[str, Any]:
    return {"mean": float(values.mean()) if values.size else None, "ci95": _ci(values, resamples, seed)}


def _window_means(ep: Any, window: tuple[int, int]) -> tuple[float, float, float, float] | None:
    """An episode's mean V_total and N_exec at calls spanning ``window`` and at the other calls (v_in, v_out,
    n_in, n_out); None unless it has calls on both sides."""
    if not len(ep.call_steps):
        return None
    inside = spans_window(ep.call_steps, ep.chunk_size, window)
    if inside.all() or not inside.any():
        return None
    return (float(ep.v_total[inside].mean()), float(ep.v_total[~inside].mean()),
            float(ep.n_exec[inside].mean()), float(ep.n_exec[~inside].mean()))


def window_contrast(episodes: Sequence[Any], windows: Mapping[Hashable, tuple[int, int] | None], *,
                    resamples: int = _RESAMPLES, seed: int = 0,
                    layout: Callable[[Any], Hashable] | None = None) -> list[dict[str, Any]]:
    """Per method (first-seen order): V_total and N_exec at calls spanning the window vs the other calls.

    Args:
        episodes: :class:`~dvac.bench.analysis.run.Episode` objects (``method``, ``seed``, ``chunk_size``,
            ``call_steps``, ``v_total``, ``n_exec``) of one case.
        windows: layout -> its choice window (None or absent: the layout is left out).
        resamples, seed: the bootstrap over layouts.
        layout: an episode's key in ``windows``: its layout seed within one case (default,
            :func:`layout_seed`), :func:`case_layout` to pool several cases (each case's layouts its own).

    Returns:
        One row per method: ``layouts`` (those with calls both inside and outside), the per-layout means
        averaged over layouts (``v_inside``, ``v_outside``, ``n_exec_inside``, ``n_exec_outside``) and the
        paired differences inside - outside with their CIs (``v_diff``, ``n_exec_diff``: ``{mean, ci95}``).
    """
    resamples = require_int("resamples", resamples, low=1)
    layout = layout or layout_seed
    per_method: dict[str, list[tuple[float, float, float, float]]] = {}
    for ep in episodes:
        rows = per_method.setdefault(ep.method, [])
        window = windows.get(layout(ep))
        means = None if window is None else _window_means(ep, window)
        if means is not None:
            rows.append(means)
    out = []
    for method, rows in per_method.items():
        a = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
        out.append({
            "method": method, "layouts": int(a.shape[0]),
            "v_inside": float(a[:, 0].mean()) if a.size else None,
            "v_outside": float(a[:, 1].mean()) if a.size else None,
            "n_exec_inside": float(a[:, 2].mean()) if a.size else None,
            "n_exec_outside": float(a[:, 3].mean()) if a.size else None,
            "v_diff": _summary(a[:, 0] - a[:, 1], resamples, seed),
            "n_exec_diff": _summary(a[:, 2] - a[:, 3], resamples, seed),
        })
    return out


def layout_seed(ep: Any) -> int:
    """An episode's layout within one case: its layout seed."""
    return int(ep.seed)


def case_layout(ep: Any) -> tuple[str, str, int, int]:
    """An episode's layout across cases: (task, condition, training seed, layout seed)."""
    return (str(ep.task), str(ep.condition), int(ep.train_seed), int(ep.seed))


def step_matched_contrast(episodes_a: Sequence[Any], episodes_b: Sequence[Any],
                          windows: Mapping[Hashable, tuple[int, int] | None], *, resamples: int = _RESAMPLES,
                          seed: int = 0, layout: Callable[[Any], Hashable] = layout_seed) -> list[dict[str, Any]]:
    """Per method present in both: mean V_total (and N_exec) inside / outside the window, run A minus run B.

    Episodes are paired by (method, layout); a layout counts where both episodes have calls inside and
    outside its window. The window is the same steps in both runs, so the difference compares V at the
    same episode steps under the two trainings. ``layout(ep)`` keys ``windows`` and the pairing: the layout
    seed within one case (default), :func:`case_layout` to pool several cases (each case's layouts its own).
    Rows: ``method``, ``layouts``, ``v_inside_a/_b``, ``v_outside_a/_b`` (means over layouts) and
    ``v_inside_diff``, ``v_outside_diff``, ``n_exec_inside_diff`` (``{mean, ci95}``, A - B).
    """
    b_by = {(ep.method, layout(ep)): ep for ep in episodes_b}
    per_method: dict[str, list[tuple[float, ...]]] = {}
    for ep in episodes_a:
        other = b_by.get((ep.method, layout(ep)))
        if other is None:
            continue
        rows = per_method.setdefault(ep.method, [])
        window = windows.get(layout(ep))
        if window is None:
            continue
        ma, mb = _window_means(ep, window), _window_means(other, window)
        if ma is None or mb is None:
            continue
        rows.append((*ma, *mb))
    out = []
    for method, rows in per_method.items():
        a = np.asarray(rows, dtype=np.float64).reshape(-1, 8)  # A's four means, then B's
        out.append({
            "method": method, "layouts": int(a.shape[0]),
            "v_inside_a": float(a[:, 0].mean()) if a.size else None,
            "v_inside_b": float(a[:, 4].mean()) if a.size else None,
            "v_outside_a": float(a[:, 1].mean()) if a.size else None,
            "v_outside_b": float(a[:, 5].mean()) if a.size else None,
            "v_inside_diff": _summary(a[:, 0] - a[:, 4], resamples, seed),
            "v_outside_diff": _summary(a[:, 1] - a[:, 5], resamples, seed),
            "n_exec_inside_diff": _summary(a[:, 2] - a[:, 6], resamples, seed),
        })
    return out


def count_mode_switches(path: np.ndarray, templates: ModeTemplates, *,
                        margin: float = DEFAULT_SWITCH_MARGIN_M) -> int | None:
    """How often an end-effector path changes mode inside its layout's choice window.

    Args:
        path: float (T, 3) end-effector positions of the episode, one per step.
        templates: the layout's mode templates; each mode's reference is its path over the window.
        margin: metres; the label moves to another mode only when that mode's reference is nearer than the
            current one's by more than ``margin`` (a path between the modes does not flicker).

    Returns:
        The number of label changes over the window's steps (the first label, given once a mode leads by
        ``margin``, is not a change), or None when
        the layout has no window or the episode ended before it.
    """
    margin = require_float("margin", margin, low=0.0)
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3:
        raise ValueError(f"path must be a (T, 3) array, got {path.shape}")
    if templates.window is None or path.shape[0] <= templates.window[0]:
        return None
    start, stop = templates.window
    refs = [p[start:min(stop, len(p))] for p in templates.paths]
    if any(len(r) == 0 for r in refs):
        return None
    # (T_w, K): each step's distance to the nearest point of each mode's reference segment
    steps = path[start:min(stop, len(path))]
    dist = np.stack([np.linalg.norm(steps[:, None, :] - r[None, :, :], axis=2).min(axis=1) for r in refs], axis=1)
    label: int | None = None  # no mode yet: where the modes' paths still coincide, none is nearer
    switches = 0
    for row in dist:
        order = np.argsort(row)
        best = int(order[0])
        if label is None:
            if row[order[1]] - row[best] > margin:
                label = best
        elif best != label and row[label] - row[best] > margin:
            label = best
            switches += 1
    return switches


TEMPLATES_DIR = "choice_window"
"""Where :func:`choice_window_summary` keeps each task's mode templates (``RUN_DIR/choice_window/<task>.json``)."""


def run_num_modes(run: Any) -> int:
    """K of a run's demonstrations (``demo_modes`` in ``run.json``'s config; 1 when absent)."""
    return int((run.config or {}).get("demo_modes", 1) or 1)


def _templates_request(task: str, seeds: Sequence[int], num_modes: int, max_episode_steps: int) -> dict[str, Any]:
    """What a task's cached templates were made for: task, K, step limit, seeds and the detour's parameters."""
    from dvac.bench.envs.modes import DETOUR_OFFSET_M, MAX_DETOUR_STEPS, VIA_TOLERANCE_M
    from dvac.records import canonical_json

    return canonical_json({"task": task, "num_modes": int(num_modes), "max_episode_steps": int(max_episode_steps),
                           "seeds": sorted(int(s) for s in seeds),
                           "detour": {"offset_m": DETOUR_OFFSET_M, "via_tolerance_m": VIA_TOLERANCE_M,
                                      "max_detour_steps": MAX_DETOUR_STEPS}})


def store_templates(run_dir: Any, task: str, templates: Sequence[ModeTemplates], num_modes: int,
                    max_episode_steps: int) -> None:
    """Write ``templates`` (one per layout seed) as the run's cache of ``task`` (atomically)."""
    from pathlib import Path

    from dvac.records import atomic_write_json

    request = _templates_request(task, [t.seed for t in templates], num_modes, max_episode_steps)
    atomic_write_json(Path(run_dir) / TEMPLATES_DIR / f"{task}.json",
                      {"request": request, "templates": [t.to_dict() for t in templates]})


def cached_templates(run_dir: Any, task: str, seeds: Sequence[int], num_modes: int,
                     max_episode_steps: int) -> dict[int, ModeTemplates]:
    """The mode templates of ``task`` on ``seeds``, read from the run's cache when it was made for the same
    request (task, K, step limit, seeds, the detour's parameters), else rolled out (:func:`mode_templates`) and
    cached atomically (:func:`store_templates`)."""
    import json
    from pathlib import Path

    path = Path(run_dir) / TEMPLATES_DIR / f"{task}.json"
    request = _templates_request(task, seeds, num_modes, max_episode_steps)
    if path.is_file():
        try:
            stored = json.loads(path.read_text())
        except (OSError, ValueError):
            stored = None
        if isinstance(stored, dict) and stored.get("request") == request:
            return {int(t["seed"]): ModeTemplates.from_dict(t) for t in stored["templates"]}
    templates = mode_templates(task, request["seeds"], num_modes, max_episode_steps)
    store_templates(run_dir, task, templates, num_modes, max_episode_steps)
    return {t.seed: t for t in templates}


def choice_window_summary(run: Any, *, templates: Mapping[str, Mapping[int, ModeTemplates]] | None = None,
                          resamples: int = _RESAMPLES, seed: int = 0) -> dict[str, Any]:
    """The ``choice_window`` entry of the summary and the analysis; ``{}`` for a run without modes.

    Per case (task, condition, train seed): :func:`window_contrast` of every method and, where the episode
    records carry the end-effector path (``hand_path``), mode switches per episode per method (mean and
    the share of episodes with any); ``pooled``: the same over every case's layouts (each case's layouts its
    own, :func:`case_layout`; switches over every case's episodes). ``templates``: task -> seed -> templates
    (default: the run's cache, rolled out on first use).
    """
    num_modes = run_num_modes(run)
    if num_modes < 2:
        return {}
    max_steps = int((run.config or {}).get("max_episode_steps", 300))
    cases: dict[tuple[str, str, int], list[Any]] = {}
    for key in run.units:
        cases.setdefault((key.task, key.condition, key.train_seed), []).extend(run.episodes[key])
    out = []
    all_episodes, all_windows, all_switches = [], {}, {}
    for (task, condition, train_seed), episodes in cases.items():
        seeds = sorted({int(ep.seed) for ep in episodes})
        by_seed = (templates or {}).get(task) or cached_templates(run.run_dir, task, seeds, num_modes, max_steps)
        windows = {s: t.window for s, t in by_seed.items()}
        switches: dict[str, list[int]] = {}
        for ep in episodes:
            path = getattr(ep, "hand_path", None)
            tpl = by_seed.get(int(ep.seed))
            if path is None or tpl is None:
                continue
            n = count_mode_switches(path, tpl)
            if n is not None:
                switches.setdefault(ep.method, []).append(n)
        rows = _with_switches(window_contrast(episodes, windows, resamples=resamples, seed=seed), switches)
        out.append({"task": task, "condition": condition, "train_seed": train_seed,
                    "layouts_with_window": sum(w is not None for w in windows.values()), "rows": rows})
        all_episodes += episodes
        all_windows.update({(task, condition, train_seed, s): w for s, w in windows.items()})
        for method, counts in switches.items():
            all_switches.setdefault(method, []).extend(counts)
    pooled = _with_switches(window_contrast(all_episodes, all_windows, resamples=resamples, seed=seed,
                                            layout=case_layout), all_switches)
    return {"num_modes": num_modes, "window": "union over the modes of [detour start, via-point + as many steps "
            "again) of the modes' noise-free expert rollouts on each evaluation layout",
            "switch_margin_m": DEFAULT_SWITCH_MARGIN_M, "cases": out,
            "pooled": {"cases": len(out), "layouts_with_window": sum(c["layouts_with_window"] for c in out),
                       "rows": pooled}}


def _with_switches(rows: list[dict[str, Any]], switches: Mapping[str, Sequence[int]]) -> list[dict[str, Any]]:
    """Add each method's mode-switch counts (episodes counted, mean, share with any) to its contrast row."""
    for row in rows:
        counts = np.asarray(switches.get(row["method"], []), dtype=np.float64)
        row["switch_episodes"] = int(counts.size)
        row["switches_mean"] = float(counts.mean()) if counts.size else None
        row["switched_share"] = float((counts > 0).mean()) if counts.size else None
    return rows
