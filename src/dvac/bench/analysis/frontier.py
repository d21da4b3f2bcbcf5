"""The cost frontier: at the replanning cost one can afford, which rule gives the most success?

Pure functions on per-episode arrays (no I/O). The *fixed-horizon frontier* of a case (task, condition)
is the upper envelope of the fixed-N points (mean cost per episode, success rate): at cost ``c`` the best
success some fixed horizon reaches at or below ``c``, interpolated linearly in ``log(cost)`` between
adjacent envelope points. A dominated horizon (e.g. fixed-1 scoring below the cheaper fixed-2) is not on
it. Below the cheapest horizon the frontier is *extrapolated* (flagged) at the cheapest's success; above
the costliest envelope point it stays at the best success (exactly "the best at or below ``c``").

A method's **frontier gap** is its success minus the frontier at its own mean cost. The **null gap** is
its success minus the *null curve* at its own mean executed length N_exec: the null-model methods (role
:data:`dvac.execution.NULL_MODEL` in the strategy registry: random lengths) sorted by their measured mean N_exec and joined linearly in
``log N_exec`` (no envelope), clamped (and flagged) outside their range; it needs >= 2 random methods.

The envelope's point estimate is biased against every method: the maximum of noisy fixed points sits above
the true curve, so a fixed horizon on the true frontier reads negative. The **cross-fitted gap**
(:func:`crossfit_frontier_at`, key ``"xfit"``) removes that bias: the layout seeds are split in two halves
(``DEFAULT_SPLITS`` balanced random splits, fixed by the case's bootstrap stream); the horizons on the
envelope are chosen on one half and the frontier through *those* horizons is read on the other half's
seeds, as is the method's own success and cost; the two directions and the splits are averaged. A fixed
horizon's own cross-fitted gap is its calibration: ~0 in expectation where it lies on the true frontier.

Uncertainty: a paired bootstrap over layout seeds. Each resample draws the case's seeds with
replacement (multinomial counts ``W``, shape ``(B, S)``); every method of the case is re-averaged on the
same drawn seeds, and every fixed point, the envelope and the null curve are recomputed inside each
resample (a maximum over noisy points is biased upward, so a fixed envelope would overstate the gaps).
A method evaluated on a subset of the seeds (an expensive oracle) is compared with the fixed points
restricted to its seeds. The 95 % CI is the percentile interval of the resampled gaps. Cost axes
(:data:`AXES`): policy calls per episode (the headline), NFE per episode, and policy calls per 100
control steps (``100 * sum(calls) / sum(steps)``, which does not reward a failure's long episode).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvac._validate import require_int
from dvac.execution import FIXED, NULL_MODEL, kind_role

__all__ = [
    "AXES", "AXIS_LABELS", "HEADLINE_AXIS", "DEFAULT_RESAMPLES", "DEFAULT_BOOTSTRAP_SEED", "DEFAULT_BASELINE",
    "BELOW", "WITHIN", "ABOVE", "POSITION_NAMES", "envelope_indices", "frontier_at", "null_curve_at",
    "CaseData", "case_data", "omitted_axes", "bootstrap_stream", "resample_weights", "case_means", "case_frontier",
    "pool_cases", "DEFAULT_SPLITS", "split_masks", "crossfit_frontier_at", "crossfit_gaps", "GAP_KEYS",
]

AXES = ("calls", "nfe", "calls_per_100_steps")
"""Cost axes: mean policy calls per episode, mean NFE per episode, policy calls per 100 control steps."""
AXIS_LABELS = {"calls": "policy calls per episode", "nfe": "NFE per episode",
               "calls_per_100_steps": "policy calls per 100 control steps"}
HEADLINE_AXIS = "calls"
"""The axis of ``frontier_gap`` (the headline number)."""
DEFAULT_RESAMPLES = 2000
DEFAULT_BOOTSTRAP_SEED = 0
DEFAULT_BASELINE = "fixed-4"
"""The named default fixed baseline of the paper-style table (openpi's LIBERO replan_steps is 5 of 10)."""
DEFAULT_SPLITS = 8
"""Random half-splits of the layout seeds averaged by the cross-fitted gap (each split read both ways)."""
GAP_KEYS = (*AXES, "null", "xfit")
"""The resampled gaps kept per method in ``case_frontier(...)["boot"]``: every cost axis (today's envelope),
the null gap and the cross-fitted frontier gap on the headline axis."""
BELOW, WITHIN, ABOVE = -1, 0, 1
"""Where a query cost lies relative to a curve's points (below the first, inside, above the last)."""
POSITION_NAMES = {BELOW: "below", WITHIN: "within", ABOVE: "above"}


def _log(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.log(x)  # 0 -> -inf (below every curve), nan stays nan


def _loglinear(lx: np.ndarray, y: np.ndarray, keep: np.ndarray, lq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-linear interpolation through the kept points, per row, clamped at both ends.

    Args:
        lx: (B, P) sorted ascending along P, strictly increasing among the kept points (log scale).
        y: (B, P) values. keep: (B, P) bool, which points form the curve.
        lq: (B, Q) query positions (log scale; nan gives nan).

    Returns:
        ``values`` (B, Q) float64 (nan where a row keeps no point or the query is nan) and ``position``
        (B, Q) int8: BELOW the first kept point, ABOVE the last, else WITHIN (ends included).
    """
    n_points = lx.shape[1]
    idx = np.arange(n_points)
    with np.errstate(invalid="ignore"):
        le = keep[:, None, :] & (lx[:, None, :] <= lq[:, :, None])  # (B, Q, P)
        gt = keep[:, None, :] & (lx[:, None, :] > lq[:, :, None])
    left = np.where(le, idx, -1).max(axis=-1)  # last kept point at or below the query
    right = np.where(gt, idx, n_points).min(axis=-1)  # first kept point above it
    first = np.argmax(keep, axis=-1)[:, None]  # (B, 1)
    li, ri = np.clip(left, 0, n_points - 1), np.clip(right, 0, n_points - 1)
    xl, xr = np.take_along_axis(lx, li, 1), np.take_along_axis(lx, ri, 1)
    yl, yr = np.take_along_axis(y, li, 1), np.take_along_axis(y, ri, 1)
    inside = (left >= 0) & (right < n_points)
    with np.errstate(invalid="ignore", divide="ignore"):
        interp = yl + (lq - xl) / (xr - xl) * (yr - yl)
    y_first = np.take_along_axis(y, first, 1)
    values = np.where(inside, interp, np.where(left < 0, y_first, yl))
    last_x = np.take_along_axis(lx, np.where(keep, idx, -1).max(axis=-1, keepdims=True).clip(0), 1)
    with np.errstate(invalid="ignore"):
        above = (left >= 0) & (right >= n_points) & (lq > last_x)  # a query exactly at the last point is inside
    position = np.where(left < 0, BELOW, np.where(above, ABOVE, WITHIN)).astype(np.int8)
    bad = ~keep.any(axis=-1, keepdims=True) | np.isnan(lq)
    values = np.where(bad, np.nan, values)
    return values, position


def _batched(costs: Any, successes: Any, query: Any, name: str = "costs"
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    c = np.asarray(costs, dtype=np.float64)
    s = np.asarray(successes, dtype=np.float64)
    q = np.asarray(query, dtype=np.float64)
    one = c.ndim == 1
    c, s = np.atleast_2d(c), np.atleast_2d(s)
    q = q.reshape(1, -1) if one else np.atleast_2d(q)
    if c.shape != s.shape or c.ndim != 2 or q.ndim != 2 or q.shape[0] != c.shape[0]:
        raise ValueError(f"{name} and successes must share a shape (P,) or (B, P) and query be (Q,) or (B, Q), "
                         f"got {name} {c.shape}, successes {s.shape}, query {q.shape}")
    bad = np.isfinite(c) & np.isfinite(s) & (c <= 0)
    if np.any(bad):
        raise ValueError(f"{name} must be > 0 (a mean per episode or per call), got {name}={float(c[bad][0])!r}")
    return c, s, q, one


def envelope_indices(costs: Sequence[float] | np.ndarray, successes: Sequence[float] | np.ndarray) -> np.ndarray:
    """Indices of the fixed points on the upper envelope, cheapest first.

    Args:
        costs: (F,) mean cost per episode of each fixed horizon (> 0; nan = absent).
        successes: (F,) success rates.

    Returns:
        int64 (E,): the points whose success exceeds every cheaper point's (at equal cost the higher).
    """
    c, s, _, _ = _batched(costs, successes, [])
    order, keep = _envelope(c, s)
    return order[0][keep[0]].astype(np.int64)


def _envelope(c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(order (B, F) by cost, then higher success first; keep (B, F) in that order: on the envelope)."""
    valid = np.isfinite(c) & np.isfinite(s)
    cc, ss = np.where(valid, c, np.inf), np.where(valid, s, -np.inf)
    order = np.lexsort((-ss, cc), axis=-1)
    ss_sorted = np.take_along_axis(ss, order, 1)
    prev = np.maximum.accumulate(np.concatenate([np.full((c.shape[0], 1), -np.inf), ss_sorted[:, :-1]], 1), 1)
    keep = np.take_along_axis(valid, order, 1) & (ss_sorted > prev)
    return order, keep


def frontier_at(costs: Any, successes: Any, query: Any) -> tuple[np.ndarray, np.ndarray]:
    """The fixed-horizon frontier (upper envelope, log-linear) evaluated at query costs.

    Args:
        costs: (F,) or (B, F) mean cost per episode of each fixed horizon (> 0; nan = absent in a row).
        successes: same shape, success rates.
        query: (Q,) or (B, Q) costs at which to read the frontier (0 counts as below everything).

    Returns:
        ``(values, position)`` of shape (Q,) or (B, Q): the frontier's success, and BELOW (extrapolated at
        the cheapest horizon's success), WITHIN or ABOVE (the best success, flat). nan where no fixed point.
    """
    c, s, q, one = _batched(costs, successes, query)
    order, keep = _envelope(c, s)
    lx = _log(np.take_along_axis(np.where(np.isfinite(c), c, np.inf), order, 1))
    values, position = _loglinear(lx, np.take_along_axis(s, order, 1), keep, _log(q))
    return (values[0], position[0]) if one else (values, position)


def null_curve_at(mean_n_exec: Any, successes: Any, query: Any) -> tuple[np.ndarray, np.ndarray]:
    """The null curve of the random-length methods (no envelope), evaluated at query mean N_exec.

    Args:
        mean_n_exec: (R,) or (B, R) measured mean executed length of each random method (nan = absent).
        successes: same shape, their success rates; tied lengths are merged into their mean success.
        query: (Q,) or (B, Q) mean N_exec values.

    Returns:
        ``(values, position)`` as in :func:`frontier_at`, but clamped at the *nearest* random point at both
        ends (BELOW / ABOVE are extrapolations). nan where a row has fewer than two random points.
    """
    x, s, q, one = _batched(mean_n_exec, successes, query, "mean_n_exec")
    valid = np.isfinite(x) & np.isfinite(s)
    xx = np.where(valid, x, np.inf)
    order = np.lexsort((s, xx), axis=-1)
    xs, ys, vs = (np.take_along_axis(a, order, 1) for a in (xx, np.where(valid, s, 0.0), valid))
    new_group = np.concatenate([np.ones((x.shape[0], 1), bool), xs[:, 1:] != xs[:, :-1]], 1)
    group = np.cumsum(new_group, axis=1) - 1
    rows = np.broadcast_to(np.arange(x.shape[0])[:, None], group.shape)
    sums, counts = np.zeros(x.shape), np.zeros(x.shape)
    np.add.at(sums, (rows, group), ys)
    np.add.at(counts, (rows, group), vs.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        merged = sums[rows, group] / counts[rows, group]
    last_of_group = np.concatenate([xs[:, 1:] != xs[:, :-1], np.ones((x.shape[0], 1), bool)], 1)
    keep = vs & last_of_group
    values, position = _loglinear(_log(xs), merged, keep, _log(q))
    values = np.where(valid.sum(axis=1, keepdims=True) >= 2, values, np.nan)
    return (values[0], position[0]) if one else (values, position)


def split_masks(n_seeds: int, splits: int, seed: Sequence[int] | int) -> np.ndarray:
    """bool (K, 2, S): ``K`` balanced random half-splits of ``S`` seeds; ``[k, 1]`` is the complement of ``[k, 0]``.

    A seed (not a draw) belongs to one half, so a bootstrap resample's copies of a seed stay together."""
    n_seeds = require_int("n_seeds", n_seeds, low=2)
    splits = require_int("splits", splits, low=1)
    rng = np.random.default_rng(seed)
    first = np.zeros((splits, n_seeds), dtype=bool)
    for k in range(splits):
        first[k, rng.permutation(n_seeds)[: n_seeds // 2]] = True
    return np.stack([first, ~first], axis=1)


def crossfit_frontier_at(costs: Any, successes: Any, query: Any) -> np.ndarray:
    """The frontier of each half read through the horizons the *other* half's envelope chose.

    Args:
        costs: (K, 2, B, F) mean cost of each fixed horizon on half ``h`` of split ``k`` (> 0; nan = absent).
        successes: same shape, the horizons' success rates on that half.
        query: (K, 2, B, Q) costs at which to read half ``h``'s frontier (the method's own cost on that half).

    Returns:
        float64 (K, 2, B, Q): log-linear through half ``h``'s own points of the horizons on half ``1 - h``'s
        envelope, clamped at both ends as in :func:`frontier_at` (no envelope is taken on half ``h``: its
        noise does not choose its own maximum). nan where no chosen horizon has a point on half ``h``.
    """
    c = np.asarray(costs, dtype=np.float64)
    s = np.asarray(successes, dtype=np.float64)
    q = np.asarray(query, dtype=np.float64)
    if c.ndim != 4 or c.shape[1] != 2 or s.shape != c.shape or q.shape[:3] != c.shape[:3] or q.ndim != 4:
        raise ValueError(f"costs and successes must be (K, 2, B, F) and query (K, 2, B, Q), got costs {c.shape}, "
                         f"successes {s.shape}, query {q.shape}")
    k, _, b, f = c.shape
    c2, s2, q2 = c.reshape(-1, f), s.reshape(-1, f), q.reshape(-1, q.shape[-1])
    _batched(c2, s2, q2)  # the same checks as frontier_at (cost > 0)
    order, keep = _envelope(c2, s2)
    chosen = np.zeros_like(keep)
    np.put_along_axis(chosen, order, keep, axis=1)  # back to horizon order
    chosen = chosen.reshape(k, 2, b, f)[:, ::-1].reshape(-1, f)  # half h reads the other half's choice
    valid = np.isfinite(c2) & np.isfinite(s2) & chosen
    cc = np.where(valid, c2, np.inf)
    own = np.argsort(cc, axis=1, kind="stable")
    values, _ = _loglinear(_log(np.take_along_axis(cc, own, 1)), np.take_along_axis(np.where(valid, s2, 0.0), own, 1),
                           np.take_along_axis(valid, own, 1), _log(q2))
    return values.reshape(q.shape)


def crossfit_gaps(costs: Any, successes: Any, query_costs: Any, query_successes: Any) -> np.ndarray:
    """Cross-fitted frontier gaps: per half, the query's success minus :func:`crossfit_frontier_at`, averaged
    over both halves of every split.

    Args:
        costs, successes: (K, 2, B, F) the fixed horizons per half (see :func:`crossfit_frontier_at`).
        query_costs, query_successes: (K, 2, B, Q) the queried methods' cost and success on the same halves.

    Returns:
        float64 (B, Q): the mean over the halves with a finite gap (nan where none has one).
    """
    s_q = np.asarray(query_successes, dtype=np.float64)
    gap = s_q - crossfit_frontier_at(costs, successes, query_costs)
    finite = np.isfinite(gap)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(finite, gap, 0.0).sum(axis=(0, 1)) / finite.sum(axis=(0, 1))


@dataclass(frozen=True, eq=False)
class CaseData:
    """Per-episode numbers of one case, methods by layout seed. ``M`` methods, ``S`` seeds (the union)."""

    task: str
    condition: str
    train_seed: int
    """The training seed of the case's policy (a run with several training seeds has one case per seed)."""
    methods: tuple[str, ...]
    kinds: tuple[str, ...]
    """``strategy.kind`` of each method."""
    seeds: np.ndarray
    """int64 (S,): the union of the methods' layout seeds, ascending."""
    mask: np.ndarray
    """bool (M, S): method m has an episode on seed s."""
    values: Mapping[str, np.ndarray]
    """float64 (M, S) each, 0 where masked: ``success``, ``calls``, ``nfe``, ``steps``, ``exec_sum``,
    ``exec_count`` (sum and number of recorded executed lengths)."""


def case_data(task: str, condition: str, episodes: Mapping[str, Sequence[Any]], train_seed: int = 0) -> CaseData:
    """Arrange a case's episodes (objects with ``seed, kind, success, policy_calls, nfe, steps,
    exec_lengths``, e.g. :class:`~dvac.bench.analysis.run.Episode`) by method and seed."""
    methods = tuple(m for m, eps in episodes.items() if eps)
    seeds = np.array(sorted({int(ep.seed) for m in methods for ep in episodes[m]}), dtype=np.int64)
    column = {int(s): j for j, s in enumerate(seeds)}
    names = ("success", "calls", "nfe", "steps", "exec_sum", "exec_count")
    values = {name: np.zeros((len(methods), seeds.size)) for name in names}
    mask = np.zeros((len(methods), seeds.size), dtype=bool)
    for i, m in enumerate(methods):
        for ep in episodes[m]:
            j = column[int(ep.seed)]
            mask[i, j] = True
            lengths = np.asarray(ep.exec_lengths, dtype=np.float64)
            for name, v in zip(names, (float(ep.success), ep.policy_calls, ep.nfe, ep.steps, lengths.sum(),
                                       lengths.size), strict=True):
                values[name][i, j] = float(v)
    kinds = tuple(str(episodes[m][0].kind) for m in methods)
    return CaseData(task, condition, require_int("train_seed", train_seed, low=0), methods, kinds, seeds, mask, values)


def bootstrap_stream(seed: int, task: str, condition: str, train_seed: int = 0) -> list[int]:
    """The bootstrap's random stream of a case: fixed by the seed and the case's names and training seed (not
    its position in the run), so adding a case leaves every other case's CIs unchanged."""
    stream = [require_int("seed", seed, low=0), zlib.crc32(task.encode()), zlib.crc32(condition.encode())]
    return stream + [require_int("train_seed", train_seed, low=0)] if train_seed else stream


def resample_weights(n_seeds: int, resamples: int, seed: Sequence[int] | int) -> np.ndarray:
    """float64 (1 + resamples, n_seeds): row 0 all ones (the point estimate), then bootstrap counts
    (each row draws ``n_seeds`` seeds with replacement; a row sums to ``n_seeds``)."""
    n_seeds = require_int("n_seeds", n_seeds, low=1)
    resamples = require_int("resamples", resamples, low=1)
    rng = np.random.default_rng(seed)
    draws = rng.multinomial(n_seeds, np.full(n_seeds, 1.0 / n_seeds), size=resamples).astype(np.float64)
    return np.concatenate([np.ones((1, n_seeds)), draws], axis=0)


def case_means(data: CaseData, weights: np.ndarray) -> dict[str, np.ndarray]:
    """Weighted per-method means, each (R, M) for weights (R, S): ``success``, the cost axes of
    :data:`AXES` and ``n_exec`` (pooled over calls). nan where a row draws none of a method's seeds."""
    v, mask = data.values, data.mask.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        episodes = weights @ mask.T
        return {
            "success": weights @ v["success"].T / episodes,
            "calls": weights @ v["calls"].T / episodes,
            "nfe": weights @ v["nfe"].T / episodes,
            "calls_per_100_steps": 100.0 * (weights @ v["calls"].T) / (weights @ v["steps"].T),
            "n_exec": (weights @ v["exec_sum"].T) / (weights @ v["exec_count"].T),
        }


def _check_fixed_calls(data: CaseData, fixed: np.ndarray) -> None:
    """Raise if a fixed method has an episode without policy calls: a resample drawing only such seeds would
    put the horizon at cost 0, off the log-cost axis (other methods at cost 0 sit below every horizon)."""
    for i in fixed:
        zero = np.flatnonzero(data.mask[i] & (data.values["calls"][i] <= 0))
        if zero.size:
            j = int(zero[0])
            raise ValueError(
                f"{data.task} / {data.condition}: fixed method {data.methods[i]!r} has an episode with policy_calls=0 "
                f"(seed {int(data.seeds[j])}, steps={int(data.values['steps'][i, j])}); a fixed horizon calls the "
                "policy at least once per episode that runs a step: drop the empty episodes or fix their records")


def omitted_axes(data: CaseData) -> dict[str, str]:
    """The cost axes a case cannot be placed on, each with the reason (a note for the summary).

    NFE: a policy that leaves ``ChunkOutput.nfe`` at its default 0 reports no NFE. An episode that called
    the policy but reports 0 NFE leaves the NFE axis out of the whole case: mean costs of 0 are not on a
    log axis, and mixing reported and unreported NFE would compare methods on different measures.
    """
    unreported = data.mask & (data.values["calls"] > 0) & (data.values["nfe"] <= 0)
    if not unreported.any():
        return {}
    if not (data.mask & (data.values["nfe"] > 0)).any():
        return {"nfe": "no episode reports its NFE (ChunkOutput.nfe left at 0): the NFE axis is left out"}
    methods = [data.methods[i] for i in np.flatnonzero(unreported.any(axis=1))]
    return {"nfe": f"episodes of {methods} call the policy but report NFE 0: the NFE axis is left out"}


def percentile_ci(samples: np.ndarray) -> list[float] | None:
    """The 2.5 / 97.5 percentiles of the finite resamples (B,); None when fewer than max(10, B / 2) are finite."""
    finite = samples[np.isfinite(samples)]
    if finite.size < max(10, samples.size // 2):  # too few usable resamples for a percentile interval
        return None
    lo, hi = np.percentile(finite, [2.5, 97.5])
    return [float(lo), float(hi)]


def _gap_entry(at: np.ndarray, gap: np.ndarray, pos: np.ndarray, i: int, at_name: str) -> dict[str, Any]:
    """Column ``i`` of (1 + B, M) arrays: the point estimate (row 0) and the resamples' CI."""
    finite = bool(np.isfinite(gap[0, i]))
    return {at_name: float(at[0, i]), "gap": float(gap[0, i]), "ci95": percentile_ci(gap[1:, i]) if finite else None,
            "position": POSITION_NAMES[int(pos[0, i])] if finite else None}


def case_frontier(data: CaseData, *, resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_BOOTSTRAP_SEED,
                  baseline: str = DEFAULT_BASELINE, splits: int = DEFAULT_SPLITS) -> dict[str, Any]:
    """Frontier gaps, null gaps and the baseline deltas of every method of one case, with bootstrap CIs.

    Args:
        data: the case (:func:`case_data`). resamples: bootstrap resamples B. seed: with the case's names, the
            bootstrap's stream (:func:`bootstrap_stream`). baseline: the fixed method of ``vs_baseline``.
            splits: the half-splits of the cross-fitted gap (:func:`split_masks`, from the same stream).

    A CI is the 2.5 / 97.5 percentile of the resampled gaps; it is None when fewer than max(10, B / 2)
    resamples give a finite gap (e.g. a method on very few seeds), and for a gap that is itself nan.

    Returns:
        ``{"task", "condition", "n_seeds", "curves", "methods", "boot"}``. ``curves[axis]``: the fixed points
        and the envelope (point estimates), both empty with an ``"omitted"`` note on an axis of
        :func:`omitted_axes` (whose ``frontier[axis]`` entries are None); ``curves["null"]``: the random
        points. ``methods[name]``: ``kind, success, n_exec, <axis> (mean cost), frontier[axis] = {success_at_cost, gap, ci95,
        position}, xfit (the cross-fitted gap on the headline axis: {success_at_cost, gap, ci95}, or None),
        null (or None), vs_baseline (or None)``. ``boot[name]``: the resampled gaps, (B,) per key of
        :data:`GAP_KEYS`, for :func:`pool_cases` (not JSON; drop before writing).
    """
    stream = bootstrap_stream(seed, data.task, data.condition, data.train_seed)
    weights = resample_weights(data.seeds.size, resamples, stream)
    splits = require_int("splits", splits, low=1)
    halves = split_masks(data.seeds.size, splits, [*stream, zlib.crc32(b"xfit")]) if data.seeds.size >= 2 else None
    roles = np.array([kind_role(k) for k in data.kinds])  # the registry's role of each method's strategy
    fixed = np.flatnonzero(roles == FIXED)
    random_ = np.flatnonzero(roles == NULL_MODEL)
    _check_fixed_calls(data, fixed)
    omitted = omitted_axes(data)
    axes = tuple(axis for axis in AXES if axis not in omitted)
    base = data.methods.index(baseline) if baseline in data.methods else None
    if base is not None and roles[base] != FIXED:
        base = None  # the paper-style table compares with a fixed horizon only
    n_rows, n_methods = weights.shape[0], len(data.methods)
    out = {k: np.full((n_rows, n_methods), np.nan) for k in ("success", "n_exec", *AXES)}
    gap = {k: np.full((n_rows, n_methods), np.nan) for k in (*GAP_KEYS, "d_success", "d_calls_pct")}
    at = {k: np.full((n_rows, n_methods), np.nan) for k in (*AXES, "null")}
    pos = {k: np.zeros((n_rows, n_methods), np.int8) for k in (*AXES, "null")}
    # Methods sharing a seed set share one restricted resample; usually every method has every seed.
    groups: dict[bytes, list[int]] = {}
    for i in range(n_methods):
        groups.setdefault(data.mask[i].tobytes(), []).append(i)
    for members in groups.values():
        idx = np.array(members)
        means = case_means(data, weights * data.mask[idx[0]])  # (1 + B, M), restricted to the group's seeds
        for k in out:
            out[k][:, idx] = means[k][:, idx]
        if fixed.size:
            for axis in axes:
                val, where = frontier_at(means[axis][:, fixed], means["success"][:, fixed], means[axis][:, idx])
                at[axis][:, idx], pos[axis][:, idx] = val, where
                gap[axis][:, idx] = means["success"][:, idx] - val
            if halves is not None:  # (K, 2, 1 + B, S) weights: each resample restricted to each half
                w = weights[None, None] * halves[:, :, None, :] * data.mask[idx[0]]
                half = case_means(data, w.reshape(-1, data.seeds.size))
                shape = (splits, 2, n_rows, -1)
                gap["xfit"][:, idx] = crossfit_gaps(
                    half[HEADLINE_AXIS][:, fixed].reshape(shape), half["success"][:, fixed].reshape(shape),
                    half[HEADLINE_AXIS][:, idx].reshape(shape), half["success"][:, idx].reshape(shape))
        if random_.size >= 2:
            val, where = null_curve_at(means["n_exec"][:, random_], means["success"][:, random_], means["n_exec"][:, idx])
            at["null"][:, idx], pos["null"][:, idx] = val, where
            gap["null"][:, idx] = means["success"][:, idx] - val
        if base is not None:
            gap["d_success"][:, idx] = means["success"][:, idx] - means["success"][:, [base]]
            with np.errstate(invalid="ignore", divide="ignore"):
                gap["d_calls_pct"][:, idx] = 100.0 * (means["calls"][:, idx] / means["calls"][:, [base]] - 1.0)

    methods: dict[str, Any] = {}
    for i, name in enumerate(data.methods):
        row: dict[str, Any] = {"kind": data.kinds[i], "episodes": int(data.mask[i].sum()),
                               "success": float(out["success"][0, i]), "n_exec": float(out["n_exec"][0, i])}
        row.update({axis: float(out[axis][0, i]) for axis in AXES})
        row["frontier"] = {axis: None if not fixed.size or axis in omitted else _gap_entry(
            at[axis], gap[axis], pos[axis], i, "success_at_cost") for axis in AXES}
        finite = bool(np.isfinite(gap["xfit"][0, i]))
        row["xfit"] = None if not fixed.size or halves is None else {
            "success_at_cost": float(out["success"][0, i] - gap["xfit"][0, i]), "gap": float(gap["xfit"][0, i]),
            "ci95": percentile_ci(gap["xfit"][1:, i]) if finite else None}
        row["null"] = None if random_.size < 2 or roles[i] == NULL_MODEL else _gap_entry(
            at["null"], gap["null"], pos["null"], i, "success_at_n_exec")
        row["vs_baseline"] = None if base is None else {
            "baseline": baseline, "d_success": float(gap["d_success"][0, i]),
            "d_success_ci95": percentile_ci(gap["d_success"][1:, i]), "d_calls_pct": float(gap["d_calls_pct"][0, i])}
        methods[name] = row

    point = case_means(data, weights[:1])
    curves: dict[str, Any] = {}
    for axis in AXES:
        if axis in omitted:
            curves[axis] = {"fixed_points": [], "envelope": [], "omitted": omitted[axis]}
            continue
        pts = [{"method": data.methods[i], "cost": float(point[axis][0, i]), "success": float(point["success"][0, i])}
               for i in fixed]
        env = envelope_indices([p["cost"] for p in pts], [p["success"] for p in pts]) if pts else []
        curves[axis] = {"fixed_points": pts, "envelope": [pts[j]["method"] for j in env]}
    curves["null"] = {"random_points": sorted(
        ({"method": data.methods[i], "n_exec": float(point["n_exec"][0, i]), "success": float(point["success"][0, i])}
         for i in random_), key=lambda p: p["n_exec"])}
    boot = {name: {k: gap[k][1:, i] for k in GAP_KEYS} for i, name in enumerate(data.methods)}
    return {"task": data.task, "condition": data.condition, "train_seed": data.train_seed,
            "n_seeds": int(data.seeds.size), "curves": curves,
            "methods": methods, "boot": boot}


def pool_cases(cases: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per method, the frontier gaps (every axis) and the null gap averaged over the cases that have them.

    Each case counts once (equal weights). The CI pairs the b-th resample of every case (cases are
    resampled independently, within each case), so it is a bootstrap of the mean of the case gaps.

    Returns:
        ``[{"method", "kind", "cases", "frontier": {axis: {gap, ci95, cases}}, "xfit": {gap, ci95, cases} or
        None, "null": {gap, ci95, cases} or None}]`` in first-seen order.
    """
    names = list(dict.fromkeys(m for case in cases for m in case["methods"]))
    pooled = []
    for name in names:
        having = [c for c in cases if name in c["methods"]]
        entry: dict[str, Any] = {"method": name, "kind": having[0]["methods"][name]["kind"], "cases": len(having)}
        for key in GAP_KEYS:
            entries = [(c, c["methods"][name].get(key) if key in ("null", "xfit")
                        else c["methods"][name]["frontier"][key]) for c in having]
            used = [c for c, e in entries if e is not None and np.isfinite(e["gap"])]
            points = [e["gap"] for _, e in entries if e is not None and np.isfinite(e["gap"])]
            if not used:
                result = None
            else:
                boot = np.mean(np.stack([c["boot"][name][key] for c in used]), axis=0)
                result = {"gap": float(np.mean(points)), "ci95": percentile_ci(boot), "cases": len(used)}
            if key in ("null", "xfit"):
                entry[key] = result
            else:
                entry.setdefault("frontier", {})[key] = result
        pooled.append(entry)
    return pooled
