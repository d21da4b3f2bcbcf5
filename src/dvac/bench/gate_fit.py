"""``dvac fit-gate``: fit the learned replanning gate on oracle-labelled decisions (scikit-learn), write it as
a plain-number artifact (:class:`dvac.execution.gate.GateModel`, JSON, no pickle).

Label of a decision (:func:`dvac.bench.decisions.arms`): 1 when the best short arm (N <= ``short``) beats the
best long arm (N >= ``long``) by a success, an earlier success, or a reward gap > ``reward_margin`` (on expected
labels, ``oracle-label-e<R>``: by a success rate, an earlier mean success step, or a mean-reward gap); else 0
(a tie goes to the long arm: it costs fewer calls). Model: scikit-learn's ``LogisticRegression`` (L2, ``C``,
``class_weight="balanced"``, so that p = 0.5 weighs both kinds of mistake alike whatever the base rate) on
features standardised by the training decisions' mean and standard deviation. Leave-one-task-out writes one
artifact per task, each fitted on the other tasks' decisions only and recording the all-task artifact's SHA-256,
so that ``gate-<sha8 of gate.json>-loto-c<C>`` runs, on each task, the one that left it out.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dvac._validate import require_float
from dvac.execution.features import FEATURE_NAMES, FeatureConfig
from dvac.execution.gate import ALL_TASKS_KEY, GateModel
from dvac.records import atomic_write_json

from .decisions import Decisions, arms, load_decisions

__all__ = ["fit_gate", "write_gates", "GATE_FILE"]

GATE_FILE = "gate.json"
"""The artifact fitted on every task; leave-one-task-out ones are ``gate-without-<task>.json``."""


def fit_gate(decisions: Decisions, *, short: int = 4, long: int = 8, reward_margin: float = 0.5, c: float = 1.0,
             leave_out: str | None = None, features: Sequence[str] | None = None,
             run_dir: str | None = None, all_tasks: GateModel | None = None) -> GateModel:
    """Fit the gate on ``decisions`` (without task ``leave_out``'s); returns the model with its provenance.

    ``all_tasks``: with ``leave_out``, the artifact of the same fit on every task, whose SHA-256 the held-out
    artifact records (:data:`dvac.execution.gate.ALL_TASKS_KEY`): what ``gate-<sha8>-loto-c<C>`` resolves by.

    Raises ValueError when the training decisions hold only one label (nothing to learn), or when a named
    feature is unknown or ``leave_out`` is not one of the tasks.
    """
    import sklearn
    from sklearn.linear_model import LogisticRegression

    c = require_float("c", c, positive=True)
    names = tuple(features or decisions.feature_names)
    unknown = [n for n in names if n not in decisions.feature_names or n not in FEATURE_NAMES]
    if unknown:
        raise ValueError(f"features {unknown} are not in the decisions' features {list(decisions.feature_names)}")
    tasks = sorted(set(decisions.task.tolist()))
    if leave_out is not None and leave_out not in tasks:
        raise ValueError(f"leave_out must be one of the decisions' tasks {tasks}, got leave_out={leave_out!r}")
    train = decisions if leave_out is None else decisions.subset(decisions.task != leave_out)
    y = arms(train, short=short, long=long, reward_margin=reward_margin)["short_better"]
    if y.all() or not y.any():
        raise ValueError(f"the {len(train)} training decisions hold only one label (short better: {int(y.sum())}): "
                         "nothing to fit; label more episodes or other tasks")
    x = train.features[:, [list(train.feature_names).index(n) for n in names]]
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)  # a constant feature stays at 0 after centring
    model = LogisticRegression(C=c, class_weight="balanced", max_iter=2000).fit((x - mean) / scale, y)
    provenance: dict[str, Any] = {
        "training_decisions_fingerprint_sha256": decisions.fingerprint_sha256, "run_dir": run_dir,
        "tasks": sorted(set(train.task.tolist())), "left_out_task": leave_out, "decisions": len(train),
        "episodes": int(np.unique(train.episode_ids()).size), "positives": int(y.sum()),
        "library": "scikit-learn", "library_version": sklearn.__version__,
        "model": f"LogisticRegression(C={c}, class_weight='balanced', penalty='l2') on standardised features",
        "label": {"short": short, "long": long, "reward_margin": reward_margin,
                  "rule": "1 when the best N <= short beats the best N >= long (oracle order), else 0"},
    }
    if all_tasks is not None:
        if leave_out is None:
            raise ValueError("all_tasks names the all-task artifact of a leave-one-task-out fit: give leave_out too")
        provenance[ALL_TASKS_KEY] = all_tasks.sha256
    if decisions.criterion != "final":  # the default labels keep the provenance (and artifact bytes) they had
        provenance["label"]["criterion"] = f"{decisions.criterion} reward over the look-ahead"
    if decisions.replicates is not None:
        provenance["label"]["outcomes"] = (f"expected over {decisions.replicates} fresh-noise look-ahead replicates "
                                           "(success rate, mean success step, mean final reward)")
    return GateModel(feature_names=names, mean=mean, scale=scale, coef=model.coef_[0], intercept=float(model.intercept_[0]),
                     short_n=short, long_n=long, feature_config=FeatureConfig(), provenance=provenance)


def write_gates(run_dir: str | os.PathLike[str], out: str | os.PathLike[str], *, leave_one_task_out: bool = False,
                **options: Any) -> list[Path]:
    """Fit on a labelling run and write ``OUT/gate.json`` (every task), plus ``OUT/gate-without-<task>.json``
    per task with ``leave_one_task_out``; each atomically. Returns the paths written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out must be a directory, got out={str(out)!r}, which is a file")
    decisions = load_decisions(run_dir)
    everything = fit_gate(decisions, run_dir=str(run_dir), **options)
    written = [atomic_write_json(out / GATE_FILE, everything.to_document())]
    if leave_one_task_out:
        for task in sorted(set(decisions.task.tolist())):
            model = fit_gate(decisions, leave_out=task, run_dir=str(run_dir), all_tasks=everything, **options)
            written.append(atomic_write_json(out / f"gate-without-{task}.json", model.to_document()))
    return written
