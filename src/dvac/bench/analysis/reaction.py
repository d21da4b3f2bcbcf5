"""Reaction to perturbations, per method and case: success perturbed vs clean, reaction delay, variance response.

Inputs are a run's episodes (:class:`~dvac.bench.analysis.run.Episode`) and each episode record's
``perturbation`` field: the list of displacements the environment applied (``step``,
``scheduled_step``, ``displacement``, ``body``, ...; see
:class:`dvac.bench.envs.perturbations.PerturbationRecord`). The metrics are pure functions of them;
:func:`reaction_summary` reads the fields from the run's files and assembles everything.

Conventions (they fix every number here):

* A displacement with ``step = s`` is applied at the start of control step ``s``, before that step's
  action runs; the observation returned by step ``s`` shows it. A policy call at step ``c`` plans
  from the observation returned by step ``c - 1``, so the first chunk planned *after* the
  displacement is the first call with ``c > s``.
* **Reaction delay** = ``c + o - s``: the steps from the displacement to the first action executed
  from a chunk planned after it, where ``o`` is that chunk's start offset under simulated latency
  (the trace's ``offset``, 0 without latency); the actions of steps ``s .. c + o - 1`` came from
  stale chunks. For fixed-N without latency it lies in ``[1, N]`` (a displacement at a call's own
  step waits the full N: that call planned before it). An episode that ends before any later call
  has no delay (*censored*). Only adopted calls count (a trace entry with ``adopted: false`` is a
  shadow query whose chunk never ran).
* **Variance response** of a displacement: ``V_total`` and ``max_k V(k)`` of the first call after it,
  relative to the median over the episode's calls at steps ``<= s`` (*within-episode* ratio), and,
  where the same method ran the clean condition on the same seed, relative to the clean twin's
  call at the same step (*paired* ratio). The paired ratio is used only when the twin's calls up to
  ``s`` are identical (same steps and bit-equal ``V_total``; the layout, policy noise and
  observations are the same until the displacement), so it isolates the displacement itself.
* Clean-vs-perturbed success is paired by seed: the perturbed and the clean condition of a task
  use the same layout seeds.
* Success by reaction delay bins each perturbed episode by the delay of its *first* displacement
  (:data:`DELAY_BINS`), pooled over the methods of a case, and also per method.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from dvac.bench.analysis.perturbation_events import (
    EpisodeExtras,
    EventKey,
    PerturbationEvent,
    load_perturbations,
    parse_events,
    parse_extras,
)
from dvac.bench.analysis.run import Episode, Run, unique
from dvac.bench.stats import paired_breakdown, wilson_interval
from dvac.records import to_jsonable
from dvac.rundir import UnitKey

__all__ = [
    "DELAY_BINS",
    "PerturbationEvent",
    "EpisodeExtras",
    "parse_events",
    "parse_extras",
    "reaction_delay",
    "variance_response",
    "paired_variance_response",
    "delay_bin",
    "success_by_delay",
    "load_perturbations",
    "summarize_reaction",
    "reaction_summary",
]

DELAY_BINS: tuple[tuple[int, int | None], ...] = ((1, 1), (2, 2), (3, 4), (5, 8), (9, 16), (17, None))
"""Inclusive reaction-delay bins in control steps (``None``: no upper end)."""

def reaction_delay(
    call_steps: np.ndarray | Sequence[int], event_step: int, offsets: np.ndarray | Sequence[int] | None = None
) -> int | None:
    """Steps from a displacement at ``event_step`` to the first action of a chunk planned after it.

    Args:
        call_steps: ``(C,)`` strictly increasing steps of the episode's executed policy calls.
        event_step: ``s``, the step at whose start the displacement was applied.
        offsets: ``(C,)`` the chunks' start offsets under latency (None: 0).

    Returns:
        ``c + o - s`` for the first call step ``c > s`` (``o`` its offset); None when no call
        follows (censored).
    """
    steps = np.asarray(call_steps, dtype=np.int64).reshape(-1)
    later = np.flatnonzero(steps > int(event_step))
    if later.size == 0:
        return None
    offset = 0 if offsets is None else int(np.asarray(offsets).reshape(-1)[later[0]])
    return int(steps[later[0]]) + offset - int(event_step)


def variance_response(
    call_steps: np.ndarray, v_total: np.ndarray, variance: np.ndarray, event_step: int
) -> dict[str, Any] | None:
    """The first call after a displacement against the episode's calls before it.

    Args:
        call_steps: ``(C,)`` int, the calls' steps.
        v_total: ``(C,)`` float, ``V_total`` of each call.
        variance: ``(C, H)`` float, ``V(k)`` of each call.
        event_step: ``s``.

    Returns:
        None when no call follows ``s``; else ``call_step``, ``v_total``, ``v_max`` (``max_k V(k)``)
        of the first call with step ``> s``, ``pre_calls`` (calls at steps ``<= s``), and
        ``v_total_ratio`` / ``v_max_ratio``: those values over the median of the earlier calls'
        (nan when there is none, or the median is 0).
    """
    steps = np.asarray(call_steps, dtype=np.int64).reshape(-1)
    totals = np.asarray(v_total, dtype=np.float64).reshape(-1)
    variance = np.asarray(variance, dtype=np.float64)
    if totals.shape != steps.shape or variance.ndim != 2 or variance.shape[0] != steps.shape[0]:
        raise ValueError(
            f"call_steps (C,), v_total (C,) and variance (C, H) must agree, got {steps.shape}, "
            f"{totals.shape}, {variance.shape}"
        )
    later = np.flatnonzero(steps > int(event_step))
    if later.size == 0:
        return None
    post = int(later[0])
    pre = steps <= int(event_step)
    v_max = variance.max(axis=1) if variance.shape[1] else np.full(steps.shape, math.nan)
    return {
        "call_step": int(steps[post]),
        "v_total": float(totals[post]),
        "v_max": float(v_max[post]),
        "pre_calls": int(pre.sum()),
        "v_total_ratio": _ratio(totals[post], totals[pre]),
        "v_max_ratio": _ratio(v_max[post], v_max[pre]),
    }


def paired_variance_response(
    perturbed: Episode, clean: Episode, event_step: int, *, extras: EpisodeExtras | None = None,
    clean_extras: EpisodeExtras | None = None,
) -> dict[str, float] | None:
    """The first call after a displacement over the clean twin's call at the same step.

    ``clean`` is the same method on the same seed under the clean condition (``extras`` and
    ``clean_extras`` say which of their calls were executed). Returns None unless the twin planned
    identically up to ``event_step`` (the same call steps there, bit-equal ``V_total``) and also
    called at the perturbed episode's first step after it; else ``v_total_ratio`` and
    ``v_max_ratio`` (perturbed over clean).
    """
    s = int(event_step)
    p_steps, _, p_total, p_var = _executed_calls(perturbed, extras)
    c_steps, _, c_total, c_var = _executed_calls(clean, clean_extras)
    pre_p, pre_c = p_steps <= s, c_steps <= s
    if not (np.array_equal(p_steps[pre_p], c_steps[pre_c]) and np.array_equal(p_total[pre_p], c_total[pre_c])):
        return None
    later = np.flatnonzero(p_steps > s)
    if later.size == 0:
        return None
    post = int(later[0])
    twin = np.flatnonzero(c_steps == p_steps[post])
    if twin.size == 0:
        return None
    j = int(twin[0])
    return {
        "v_total_ratio": _ratio(p_total[post], c_total[j : j + 1]),
        "v_max_ratio": _ratio(p_var[post].max(), c_var[j : j + 1].max(axis=1)),
    }


def delay_bin(delay: int | None) -> str:
    """The label of the :data:`DELAY_BINS` bin of a delay (``"none"`` for a censored one)."""
    if delay is None:
        return "none"
    for low, high in DELAY_BINS:
        if delay >= low and (high is None or delay <= high):
            return _bin_label(low, high)
    raise ValueError(f"delay must be an integer >= 1 or None, got delay={delay!r}")


def success_by_delay(pairs: Iterable[tuple[int | None, bool]]) -> list[dict[str, Any]]:
    """Success per reaction-delay bin from ``(delay, success)`` pairs (one per episode).

    Returns one row per non-empty bin in :data:`DELAY_BINS` order, then ``"none"`` (censored):
    ``bin``, ``episodes``, ``successes``, ``success_rate`` and its Wilson ``success_ci95``.
    """
    counts: dict[str, list[int]] = {}
    for delay, success in pairs:
        cell = counts.setdefault(delay_bin(delay), [0, 0])
        cell[0] += 1
        cell[1] += int(bool(success))
    rows = []
    for label in [_bin_label(lo, hi) for lo, hi in DELAY_BINS] + ["none"]:
        if label in counts:
            n, k = counts[label]
            rows.append({"bin": label, "episodes": n, "successes": k, "success_rate": k / n,
                         "success_ci95": list(wilson_interval(k, n))})
    return rows


def summarize_reaction(run: Run, extras: Mapping[EventKey, EpisodeExtras]) -> dict[str, Any]:
    """The reaction metrics of every non-clean unit with displacements (see the module docstring).

    ``extras`` holds the episodes' displacements and call adoption (:func:`load_perturbations`);
    an episode missing from it has no displacement and executed every call.

    Returns ``{"rows": [...], "success_by_delay": [...], "schedule": [...], "definitions": {...}}``:
    one row per (task, condition, method); per case the success-by-delay table pooled over methods;
    per case whether the applied displacements were identical across methods seed by seed.
    """
    rows, pooled, schedule = [], [], []
    cases = unique(k.case for k in run.units if k.condition != "clean")
    for case in cases:
        task, condition, train_seed = case
        keys = [k for k in run.units if k.case == case]
        if not any(_events(extras, k, ep.seed) for k in keys for ep in run.episodes[k]):
            continue  # a condition without displacements (noise)
        case_pairs: list[tuple[int | None, bool]] = []
        for key in keys:
            row, pairs = _unit_reaction(run, key, extras)
            rows.append(row)
            case_pairs += pairs
        pooled.append({"task": task, "condition": condition, "train_seed": train_seed,
                       "methods": [k.method for k in keys],
                       "bins": success_by_delay(case_pairs)})
        schedule.append(_schedule_agreement(run, keys, extras, task, condition))
    return to_jsonable({
        "rows": rows,
        "success_by_delay": pooled,
        "schedule": schedule,
        "definitions": {
            "reaction_delay": "c - s: steps from a displacement at the start of step s to the first call c > s "
                              "(the first chunk planned after it); fixed-N gives 1..N; none = the episode ended first",
            "v_total_ratio": "V_total of that call over the median V_total of the episode's calls at steps <= s",
            "v_max_ratio": "max_k V(k) of that call over the median of the same over the calls at steps <= s",
            "paired_ratio": "the same call over the clean twin's call at the same step (same method and seed; "
                            "only where both planned identically up to s)",
            "delay_bins": [_bin_label(lo, hi) for lo, hi in DELAY_BINS] + ["none"],
        },
    })


def reaction_summary(run: Run) -> dict[str, Any]:
    """:func:`summarize_reaction` of ``run`` with the displacements read from its files."""
    return summarize_reaction(run, load_perturbations(run))


def _bin_label(low: int, high: int | None) -> str:
    if high is None:
        return f">={low}"
    return str(low) if low == high else f"{low}-{high}"


def _ratio(value: float, reference: np.ndarray) -> float:
    reference = np.asarray(reference, dtype=np.float64)
    if reference.size == 0:
        return math.nan
    median = float(np.median(reference))
    return float(value) / median if median > 0 else math.nan


def _stats(values: Sequence[float]) -> dict[str, Any]:
    finite = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if finite.size == 0:
        return {"n": 0, "median": None, "above_1": None}
    return {"n": int(finite.size), "median": float(np.median(finite)), "above_1": float(np.mean(finite > 1.0))}


def _events(extras: Mapping[EventKey, EpisodeExtras], key: UnitKey, seed: int) -> tuple[PerturbationEvent, ...]:
    found = extras.get((key, seed))
    return () if found is None else found.events


def _executed_calls(ep: Episode, extras: EpisodeExtras | None) -> tuple[np.ndarray, ...]:
    """``(steps, offsets, v_total, variance)`` of the calls whose chunks were executed."""
    keep = np.ones(ep.call_steps.shape, dtype=bool) if extras is None or extras.adopted is None else extras.adopted
    offsets = np.zeros(ep.call_steps.shape, dtype=np.int64) if extras is None or extras.offset is None \
        else extras.offset
    if keep.shape != ep.call_steps.shape or offsets.shape != ep.call_steps.shape:
        raise ValueError(f"episode seed={ep.seed}: the trace's adoption/offset entries do not match its "
                         f"{ep.call_steps.size} calls")
    return ep.call_steps[keep], offsets[keep], ep.v_total[keep], ep.variance[keep]


def _unit_reaction(
    run: Run, key: UnitKey, extras: Mapping[EventKey, EpisodeExtras]
) -> tuple[dict[str, Any], list[tuple[int | None, bool]]]:
    """One row of :func:`summarize_reaction` and the unit's (first delay, success) pairs."""
    episodes = run.episodes[key]
    clean_key = key._replace(condition="clean")
    twins = {ep.seed: ep for ep in run.episodes.get(clean_key, ())}
    delays: list[int] = []
    censored = 0
    within_total, within_max, paired_total, paired_max = [], [], [], []
    pairs: list[tuple[int | None, bool]] = []
    with_events = [ep for ep in episodes if _events(extras, key, ep.seed)]
    all_events = [e for ep in with_events for e in _events(extras, key, ep.seed)]
    for ep in with_events:
        steps, offsets, v_total, variance = _executed_calls(ep, extras.get((key, ep.seed)))
        for i, event in enumerate(_events(extras, key, ep.seed)):
            delay = reaction_delay(steps, event.step, offsets)
            if i == 0:
                pairs.append((delay, ep.success))
            if delay is None:
                censored += 1
                continue
            delays.append(delay)
            response = variance_response(steps, v_total, variance, event.step)
            within_total.append(response["v_total_ratio"])
            within_max.append(response["v_max_ratio"])
            twin = twins.get(ep.seed)
            if i == 0 and twin is not None:  # the twin matches only up to the first displacement
                paired = paired_variance_response(ep, twin, event.step, extras=extras.get((key, ep.seed)),
                                                  clean_extras=extras.get((clean_key, ep.seed)))
                if paired is not None:
                    paired_total.append(paired["v_total_ratio"])
                    paired_max.append(paired["v_max_ratio"])
    n = len(episodes)
    successes = sum(ep.success for ep in episodes)
    common = sorted(set(twins) & {ep.seed for ep in with_events})
    clean_pairs = None
    if common:
        by_seed = {ep.seed: ep for ep in with_events}
        out = paired_breakdown([by_seed[s].success for s in common], [twins[s].success for s in common])
        clean_pairs = {"n_pairs": len(common),
                       "perturbed_success_rate": (out["both"] + out["a_only"]) / len(common),
                       "clean_success_rate": (out["both"] + out["b_only"]) / len(common),
                       "both": out["both"], "perturbed_only": out["a_only"], "clean_only": out["b_only"],
                       "neither": out["neither"], "p_value": out["p_value"]}
    arr = np.asarray(delays, dtype=np.float64)
    response: dict[str, Any] = {"n": _stats(within_total)["n"], "paired_n": _stats(paired_total)["n"]}
    for prefix, totals, maxima in (("", within_total, within_max), ("paired_", paired_total, paired_max)):
        for name, values in (("v_total", totals), ("v_max", maxima)):
            stats = _stats(values)
            response[f"{prefix}{name}_ratio_median"] = stats["median"]
            response[f"{prefix}{name}_ratio_above_1"] = stats["above_1"]
    row = {
        "task": key.task, "condition": key.condition, "method": key.method, "train_seed": key.train_seed,
        "kind": episodes[0].kind if episodes else None,
        "episodes": n,
        "success_rate": successes / n if n else math.nan,
        "success_ci95": list(wilson_interval(successes, n)) if n else None,
        "episodes_with_events": len(with_events),
        "events": len(all_events),
        "events_as_scheduled": sum(e.as_scheduled for e in all_events),
        "clean_pairs": clean_pairs,
        "delay": {"n": int(arr.size), "censored": censored,
                  "mean": float(arr.mean()) if arr.size else None,
                  "median": float(np.median(arr)) if arr.size else None,
                  "min": int(arr.min()) if arr.size else None, "max": int(arr.max()) if arr.size else None},
        "variance_response": response,
        "success_by_delay": success_by_delay(pairs),
    }
    return row, pairs


def _schedule_agreement(
    run: Run, keys: Sequence[UnitKey], extras: Mapping[EventKey, EpisodeExtras], task: str, condition: str,
) -> dict[str, Any]:
    """How many seeds had the same applied displacements (step, displacement, body) under every method."""
    seeds = sorted(set.intersection(*({ep.seed for ep in run.episodes[k]} for k in keys))) if keys else []
    differing = [s for s in seeds
                 if len({tuple(e.signature() for e in _events(extras, k, s)) for k in keys}) > 1]
    return {"task": task, "condition": condition, "methods": len(keys), "seeds": len(seeds),
            "identical": len(seeds) - len(differing), "differing_seeds": differing}
