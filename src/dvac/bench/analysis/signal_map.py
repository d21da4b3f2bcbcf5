"""The signal map: which zero-extra-NFE feature predicts when a short N beats a long one?

Pure functions on a :class:`~dvac.bench.decisions.Decisions` table (oracle-labelled decisions). Per task
(task, condition, training seed) and pooled over them:

* ``share_changes``: decisions where the choice of N changes the look-ahead outcome at all;
* ``share_differs``: where the best short arm (N <= ``short``) and the best long arm (N >= ``long``) differ by
  a success, its step, or a reward gap > ``reward_margin``; ``share_short_wins``: of those, where short wins;
* per feature, the AUC of "short is better than long" among the decisions where they differ (0.5: no
  information; below 0.5 the feature predicts the other way), with a 95 % percentile CI of a bootstrap over
  *episodes* (the decisions of one episode are not independent); and the same for the DVAC rule's own
  decision (score ``-N_exec`` of DVAC at alpha = 2, i.e. ``-max(v_first_cross, 1)``: a shorter cut predicts
  "short is better").

The AUC with ties counted half (Mann-Whitney); the bootstrap draws episodes with replacement as integer
weights, and a weighted AUC on the same sorted values keeps it vectorised.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from dvac._validate import require_int

from ..decisions import Decisions, arms
from .frontier import DEFAULT_BOOTSTRAP_SEED

__all__ = ["weighted_auc", "signal_map", "DVAC_SCORE", "DEFAULT_SIGNAL_RESAMPLES"]

DVAC_SCORE = "dvac_rule"
"""Name of the DVAC rule's own decision among the scored signals (``-max(v_first_cross, 1)``)."""
DEFAULT_SIGNAL_RESAMPLES = 1000


def weighted_auc(scores: np.ndarray, positive: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """AUC of ``scores`` for ``positive`` per weight row, ties counted half.

    Args:
        scores: (n,) float (nan rows are dropped). positive: (n,) bool. weights: (R, n) >= 0 (row 0 of ones
            is the plain AUC).

    Returns:
        float64 (R,): P(score of a positive > score of a negative) + 0.5 P(equal), each pair weighted by the
        product of its weights; nan where a row has no positive or no negative weight.
    """
    x = np.asarray(scores, dtype=np.float64)
    y = np.asarray(positive, dtype=bool)
    w = np.atleast_2d(np.asarray(weights, dtype=np.float64))
    if x.shape != y.shape or x.ndim != 1 or w.shape[1] != x.size:
        raise ValueError(f"scores and positive must be (n,) and weights (R, n), got {x.shape}, {y.shape}, {w.shape}")
    keep = np.isfinite(x)
    x, y, w = x[keep], y[keep], w[:, keep]
    values, group = np.unique(x, return_inverse=True)
    onehot = np.zeros((x.size, values.size))
    onehot[np.arange(x.size), group] = 1.0
    neg = (w * ~y) @ onehot  # (R, G) negative weight per distinct value
    pos = (w * y) @ onehot
    below = np.cumsum(neg, axis=1) - neg  # negative weight strictly below each value
    with np.errstate(invalid="ignore", divide="ignore"):
        return (pos * (below + 0.5 * neg)).sum(axis=1) / (pos.sum(axis=1) * neg.sum(axis=1))


def _ci(samples: np.ndarray) -> list[float] | None:
    finite = samples[np.isfinite(samples)]
    if finite.size < max(10, samples.size // 2):
        return None
    lo, hi = np.percentile(finite, [2.5, 97.5])
    return [float(lo), float(hi)]


def _scores(decisions: Decisions) -> dict[str, np.ndarray]:
    names = list(decisions.feature_names)
    out = {name: decisions.features[:, i] for i, name in enumerate(names)}
    if "v_first_cross" in names:
        out[DVAC_SCORE] = -np.maximum(decisions.features[:, names.index("v_first_cross")], 1.0)
    return out


def _block(decisions: Decisions, resamples: int, stream: list[int], short: int, long: int,
           reward_margin: float) -> dict[str, Any]:
    a = arms(decisions, short=short, long=long, reward_margin=reward_margin)
    ids = decisions.episode_ids()
    n_episodes = int(ids.max()) + 1 if ids.size else 0
    rng = np.random.default_rng(stream)
    draws = rng.multinomial(n_episodes, np.full(n_episodes, 1.0 / n_episodes), size=resamples) if n_episodes else \
        np.zeros((resamples, 0))
    weights = np.concatenate([np.ones((1, n_episodes)), draws], axis=0)[:, ids]  # (1 + B, D) per decision
    differ = a["differs"]
    out: dict[str, Any] = {
        "decisions": len(decisions), "episodes": n_episodes,
        "share_changes": float(a["changes"].mean()) if len(decisions) else None,
        "share_differs": float(differ.mean()) if len(decisions) else None,
        "differs": int(differ.sum()), "short_wins": int(a["short_better"].sum()),
        "share_short_wins": float(a["short_better"].sum() / differ.sum()) if differ.any() else None,
        "auc": {},
    }
    for name, score in _scores(decisions).items():
        auc = weighted_auc(score[differ], a["short_better"][differ], weights[:, differ])
        out["auc"][name] = {"auc": None if not np.isfinite(auc[0]) else float(auc[0]), "ci95": _ci(auc[1:])}
    return out


def signal_map(decisions: Decisions, *, short: int = 4, long: int = 8, reward_margin: float = 0.5,
               resamples: int = DEFAULT_SIGNAL_RESAMPLES, seed: int = DEFAULT_BOOTSTRAP_SEED) -> dict[str, Any]:
    """The signal map of oracle-labelled decisions, per task and pooled (see the module docstring).

    Returns:
        ``{"method", "short", "long", "reward_margin", "resamples", "features", "tasks": [{task, condition,
        train_seed, decisions, episodes, share_changes, share_differs, differs, short_wins, share_short_wins,
        auc: {name: {auc, ci95}}}], "pooled": {...}}``; the pooled block resamples episodes of every task.
    """
    resamples = require_int("resamples", resamples, low=1)
    seed = require_int("seed", seed, low=0)
    cases = sorted({(str(t), str(c), int(s)) for t, c, s in zip(decisions.task, decisions.condition,
                                                                decisions.train_seed, strict=True)})
    tasks = []
    for task, condition, train_seed in cases:
        rows = (decisions.task == task) & (decisions.condition == condition) & (decisions.train_seed == train_seed)
        stream = [seed, zlib.crc32(task.encode()), zlib.crc32(condition.encode()), train_seed]
        tasks.append({"task": task, "condition": condition, "train_seed": train_seed,
                      **_block(decisions.subset(rows), resamples, stream, short, long, reward_margin)})
    pooled = _block(decisions, resamples, [seed, zlib.crc32(b"pooled")], short, long, reward_margin)
    return {"method": __doc__.split("\n\n")[0], "short": short, "long": long, "reward_margin": reward_margin,
            "resamples": resamples, "features": [*decisions.feature_names, DVAC_SCORE], "tasks": tasks,
            "pooled": pooled, "provenance": {"decisions_fingerprint_sha256": decisions.fingerprint_sha256,
                                              "replicates": decisions.replicates,
                                              "criterion": decisions.criterion}}


def signal_rows(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Flat rows (scope, feature, auc, ci95) of a :func:`signal_map` result, for a report table."""
    rows = []
    for scope, block in [*((f"{t['task']} / {t['condition']}", t) for t in result["tasks"]), ("pooled", result["pooled"])]:
        for name, entry in block["auc"].items():
            rows.append({"scope": scope, "feature": name, **entry})
    return rows
