"""Oracle-labelled decisions: run ``oracle-label`` on training layouts and read its decisions back as arrays.

The labelling layouts are drawn from :data:`LABEL_SEED_BASE` on: below the evaluation seeds
(:data:`dvac.bench.envs.EVAL_SEED_BASE`, 1,000,000 and up), so a gate fitted on them never saw an evaluation
layout, and far above the demonstrations' seeds (0 and up), so they are not the layouts the policy was
trained on either. Episodes are written by :func:`dvac.bench.evaluate.run_unit` like every unit's (atomic
appends through :mod:`dvac.records`, fingerprinted, resumable; :mod:`dvac.bench.labelling` plans and runs
them); :func:`load_decisions` reads the
``oracle-label`` units of a run directory into one :class:`Decisions` table.

Outcome of a candidate (the oracle's own order, :func:`dvac.execution.oracle.best_candidate`): success in the
look-ahead first (earlier is better), else the MetaWorld reward at its last step. A decision's *short* arm is
the best candidate with N <= ``short``, its *long* arm the best with N >= ``long``.

Labels of the expected-outcome oracle (``oracle-label-e<R>``: every candidate judged over R replicates of fresh
flow noise and condition RNG instead of the realized ones) read the same way, in its order
(:func:`dvac.execution.oracle.expected_candidate`): the success rate over the replicates first, then the earlier
mean success step, else the mean final reward. A table holds one kind of label: realized or expected with one R.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvac._validate import require_float, require_int
from dvac.execution.oracle import CRITERIA, expected_scores, outcome_keys
from dvac.records import canonical_json, read_jsonl
from dvac.rundir import episodes_path

__all__ = ["LABEL_SEED_BASE", "LABEL_KIND", "MAX_REPLICATES", "labelling_seeds", "Decisions", "load_decisions",
           "outcome_score", "arms"]

LABEL_SEED_BASE = 500_000
"""First labelling layout seed (training range: below the evaluation seeds, above the demonstrations')."""
LABEL_KIND = "oracle-label"
"""``strategy.kind`` of the labelling oracle's episodes."""
_SUCCESS_SCORE = 1e6
"""A success outscores any reward (MetaWorld's are 0..10); an earlier success outscores a later one. Under R
replicates a success rate r > 0 scores r * 1e6 - mean step: a rate 1/R higher outscores any step difference
while 1e6 / R exceeds the look-ahead's length, hence :data:`MAX_REPLICATES`."""
MAX_REPLICATES = 1000
"""The most replicates whose success rates the scalar score orders exactly (1e6 / R > any look-ahead)."""


def labelling_seeds(num_episodes: int, offset: int = 0) -> list[int]:
    """Layout seeds for labelling: ``LABEL_SEED_BASE + offset + i`` for ``i < num_episodes`` (all below the
    evaluation seeds; ValueError when they would reach them)."""
    from .envs import EVAL_SEED_BASE

    num_episodes = require_int("num_episodes", num_episodes, low=0)
    offset = require_int("offset", offset, low=0)
    if LABEL_SEED_BASE + offset + num_episodes > EVAL_SEED_BASE:
        raise ValueError(f"labelling seeds must stay below the evaluation seeds ({EVAL_SEED_BASE}), got "
                         f"num_episodes={num_episodes}, offset={offset}")
    return [LABEL_SEED_BASE + offset + i for i in range(num_episodes)]


@dataclass(frozen=True, eq=False)
class Decisions:
    """D oracle-labelled decisions (K candidates, F features), one row per decision."""

    task: np.ndarray
    """str (D,) the decision's task."""
    condition: np.ndarray
    """str (D,)."""
    train_seed: np.ndarray
    """int64 (D,) training seed of the policy."""
    seed: np.ndarray
    """int64 (D,) layout seed of the decision's episode (the bootstrap resamples episodes by it)."""
    step: np.ndarray
    """int64 (D,) control step of the decision."""
    n_exec: np.ndarray
    """int64 (D,) the oracle's committed N."""
    candidates: np.ndarray
    """int64 (K,) the candidate N (every decision of a table shares them)."""
    success_step: np.ndarray
    """float64 (D, K): look-ahead step of the first success per candidate, nan where it did not succeed (expected
    labels: the mean over the replicates that succeeded, nan where none did)."""
    reward: np.ndarray
    """float64 (D, K): reward at the look-ahead's last step per candidate, or its mean over the look-ahead's
    steps under ``criterion="mean"`` (expected labels: the mean of that over all replicates)."""
    features: np.ndarray
    """float64 (D, F) in ``feature_names`` order."""
    feature_names: tuple[str, ...]
    fingerprint_sha256: str
    """SHA-256 of the sorted distinct episode fingerprints that produced the table (its provenance)."""
    replicates: int | None = None
    """None: the realized look-ahead's outcomes (``oracle-label``); R: the expected outcome over R fresh-noise
    replicates (``oracle-label-e<R>``)."""
    success_rate: np.ndarray | None = None
    """float64 (D, K): share of the replicates whose look-ahead succeeded (realized labels: 1 where
    ``success_step`` is finite, else 0, which is what None gives)."""
    criterion: str = "final"
    """The reward the labelling oracle judged by (``HindsightConfig.criterion``): ``"final"``, the look-ahead's
    last step's; ``"mean"`` (``oracle-label-rmean``), its mean over the look-ahead's steps (``reward`` holds it)."""

    def __post_init__(self) -> None:
        if self.replicates is not None:
            require_int("replicates", self.replicates, low=1, high=MAX_REPLICATES)
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {list(CRITERIA)}, got criterion={self.criterion!r}")
        if self.success_rate is None:
            object.__setattr__(self, "success_rate", np.isfinite(np.asarray(self.success_step, dtype=np.float64))
                               .astype(np.float64))
        elif np.shape(self.success_rate) != np.shape(self.success_step):
            raise ValueError(f"success_rate must have success_step's shape {np.shape(self.success_step)}, got "
                             f"{np.shape(self.success_rate)}")

    def __len__(self) -> int:
        return int(self.step.size)

    def episode_ids(self) -> np.ndarray:
        """int64 (D,): one id per (task, condition, train seed, layout seed) episode, for resampling."""
        keys = [f"{t}|{c}|{s}|{e}" for t, c, s, e in zip(self.task, self.condition, self.train_seed, self.seed,
                                                          strict=True)]
        _, ids = np.unique(np.asarray(keys), return_inverse=True)
        return ids.astype(np.int64).reshape(-1)

    def subset(self, rows: np.ndarray) -> Decisions:
        """The decisions ``rows`` (bool (D,) or indices)."""
        r = np.asarray(rows)
        pick = {name: getattr(self, name)[r] for name in ("task", "condition", "train_seed", "seed", "step", "n_exec",
                                                           "success_step", "reward", "features", "success_rate")}
        return Decisions(candidates=self.candidates, feature_names=self.feature_names,
                         fingerprint_sha256=self.fingerprint_sha256, replicates=self.replicates,
                         criterion=self.criterion, **pick)


def outcome_score(success_step: np.ndarray, reward: np.ndarray, success_rate: np.ndarray | None = None) -> np.ndarray:
    """(D, K) scalar in the oracle's order: ``1e6 - step`` for a success, else the final reward.

    With ``success_rate`` (expected labels, (D, K)): ``rate * 1e6 - mean step`` where the rate is > 0, else
    the mean reward: the order of :func:`dvac.execution.oracle.expected_candidate` (rate, then the earlier mean
    step, then the reward where nothing succeeded); with rates of 0 and 1 it is the realized score."""
    s = np.asarray(success_step, dtype=np.float64)
    r = np.asarray(reward, dtype=np.float64)
    if success_rate is None:
        return np.where(np.isfinite(s), _SUCCESS_SCORE - np.nan_to_num(s), r)
    rate = np.asarray(success_rate, dtype=np.float64)
    return np.where(rate > 0, rate * _SUCCESS_SCORE - np.nan_to_num(s), r)


def arms(decisions: Decisions, *, short: int = 4, long: int = 8, reward_margin: float = 0.5
         ) -> dict[str, np.ndarray]:
    """Per decision, whether N matters and which arm wins.

    Returns bool (D,) arrays: ``changes`` (some two candidates' outcomes differ at all: success, its step or
    the reward), ``differs`` (the best short and best long arm differ by a success, a success step, or a
    reward gap > ``reward_margin`` when neither succeeds; for expected labels by a success rate, a mean
    success step, or a mean-reward gap > ``reward_margin`` when neither succeeds in any replicate),
    ``short_better`` (``differs`` and the short arm wins).
    """
    short = require_int("short", short, low=1)
    long = require_int("long", long, low=short + 1)
    reward_margin = require_float("reward_margin", reward_margin, low=0.0)
    c = decisions.candidates
    if not (c <= short).any() or not (c >= long).any():
        raise ValueError(f"candidates {c.tolist()} need some N <= short={short} and some N >= long={long}")
    score = outcome_score(decisions.success_step, decisions.reward, decisions.success_rate)
    rate = np.asarray(decisions.success_rate, dtype=np.float64)

    def best(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The arm's best score and whether its best candidate succeeded (in some replicate), (D,) each."""
        column = np.argmax(score[:, mask], axis=1)[:, None]
        return (np.take_along_axis(score[:, mask], column, axis=1)[:, 0],
                np.take_along_axis(rate[:, mask], column, axis=1)[:, 0] > 0)

    (best_short, success_short), (best_long, success_long) = best(c <= short), best(c >= long)
    gap = best_short - best_long
    differs = (success_short != success_long) | ((success_short & success_long) & (gap != 0)) | (
        ~success_short & ~success_long & (np.abs(gap) > reward_margin))
    changes = (score != score[:, :1]).any(axis=1)
    return {"changes": changes, "differs": differs, "short_better": differs & (gap > 0)}


def _fingerprint_sha256(fingerprints: Sequence[Any]) -> str:
    distinct = sorted({json.dumps(canonical_json(f), sort_keys=True) for f in fingerprints})
    return hashlib.sha256("\n".join(distinct).encode()).hexdigest()


def load_decisions(run_dir: str | os.PathLike[str]) -> Decisions:
    """Every ``oracle-label`` decision of a run directory (all tasks, conditions and training seeds).

    Raises ValueError when the run has no such episode, or its episodes disagree on the candidates or the
    feature names (one table, one schema)."""
    from dvac.rundir import read_plan

    plan = read_plan(run_dir)
    cols: dict[str, list[Any]] = {k: [] for k in ("task", "condition", "train_seed", "seed", "step", "n_exec",
                                                  "success_step", "reward", "success_rate", "features")}
    candidates: list[int] | None = None
    names: list[str] | None = None
    replicates: int | None = None
    criterion = "final"
    fingerprints = []
    for key in (unit.key for unit in plan.units):
        for record in read_jsonl(episodes_path(run_dir, key)):
            strategy = record.get("strategy", {})
            if strategy.get("kind") != LABEL_KIND:
                break
            where = f"{episodes_path(run_dir, key)} seed {record.get('seed')}"
            if candidates is None:
                candidates, names = list(strategy["candidates"]), list(strategy["features"])
                replicates, criterion = strategy.get("replicates"), strategy.get("criterion", "final")
            elif list(strategy["candidates"]) != candidates or list(strategy["features"]) != names:
                raise ValueError(f"{where}: candidates {strategy['candidates']} / features differ from the run's "
                                 f"first oracle-label unit ({candidates}): one table needs one schema")
            elif strategy.get("replicates") != replicates:
                raise ValueError(f"{where}: labelled with replicates={strategy.get('replicates')}, the run's first "
                                 f"oracle-label unit with replicates={replicates} (None: the realized outcomes): one "
                                 "table holds one kind of label")
            elif strategy.get("criterion", "final") != criterion:
                raise ValueError(f"{where}: labelled by criterion={strategy.get('criterion', 'final')!r}, the run's "
                                 f"first oracle-label unit by criterion={criterion!r}: one table holds one kind of label")
            fingerprints.append(record.get("fingerprint"))
            outcomes = outcome_keys(replicates, criterion)
            for entry in record["trace"]:
                if "features" not in entry or outcomes[1] not in entry:
                    raise ValueError(f"{where}: trace entry at step {entry.get('step')} lacks features or outcomes "
                                     f"({outcomes[1]})")
                cols["task"].append(key.task)
                cols["condition"].append(key.condition)
                cols["train_seed"].append(key.train_seed)
                cols["seed"].append(int(record["seed"]))
                cols["step"].append(int(entry["step"]))
                cols["n_exec"].append(int(entry["n_exec"]))
                if replicates is None:
                    cols["success_step"].append([np.nan if s is None else float(s) for s in entry[outcomes[0]]])
                    cols["reward"].append([float(r) for r in entry[outcomes[1]]])
                    cols["success_rate"].append([0.0 if s is None else 1.0 for s in entry[outcomes[0]]])
                else:
                    rate, mean_step, mean_reward = expected_scores(entry[outcomes[0]], entry[outcomes[1]])
                    if len(entry[outcomes[1]]) != replicates:
                        raise ValueError(f"{where}: trace entry at step {entry.get('step')} holds "
                                         f"{len(entry[outcomes[1]])} replicates, its strategy says {replicates}")
                    cols["success_step"].append(np.where(rate > 0, mean_step, np.nan).tolist())
                    cols["reward"].append(mean_reward.tolist())
                    cols["success_rate"].append(rate.tolist())
                cols["features"].append([float(x) for x in entry["features"]])
    if candidates is None or names is None:
        raise ValueError(f"the run at {str(run_dir)!r} has no {LABEL_KIND} episodes: run "
                         f"dvac.bench.labelling.run_labelling (oracle-label on training layouts) first")
    k, f = len(candidates), len(names)
    return Decisions(
        task=np.asarray(cols["task"], dtype=str), condition=np.asarray(cols["condition"], dtype=str),
        train_seed=np.asarray(cols["train_seed"], dtype=np.int64), seed=np.asarray(cols["seed"], dtype=np.int64),
        step=np.asarray(cols["step"], dtype=np.int64), n_exec=np.asarray(cols["n_exec"], dtype=np.int64),
        candidates=np.asarray(candidates, dtype=np.int64),
        success_step=np.asarray(cols["success_step"], dtype=np.float64).reshape(-1, k),
        reward=np.asarray(cols["reward"], dtype=np.float64).reshape(-1, k),
        features=np.asarray(cols["features"], dtype=np.float64).reshape(-1, f), feature_names=tuple(names),
        fingerprint_sha256=_fingerprint_sha256(fingerprints), replicates=replicates, criterion=criterion,
        success_rate=np.asarray(cols["success_rate"], dtype=np.float64).reshape(-1, k))
