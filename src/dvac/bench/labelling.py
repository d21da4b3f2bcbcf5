"""Run the labelling oracle (``oracle-label``) on training layouts: plan the units and run them.

The units are ordinary work units (:class:`dvac.bench.evaluate.WorkUnit`) on
:func:`dvac.bench.decisions.labelling_seeds`; :func:`run_labelling` writes the run's ``run.json`` and runs each
with :func:`~dvac.bench.evaluate.run_unit`, so the decisions are written, fingerprinted and resumed like every
episode. Read them back with :func:`dvac.bench.decisions.load_decisions`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from .decisions import LABEL_KIND, labelling_seeds

__all__ = ["label_units", "run_labelling"]


def label_units(run_dir: str | os.PathLike[str], checkpoint: str | os.PathLike[str], tasks: Sequence[str], *,
                condition: str = "clean", episodes: int = 20, seed_offset: int = 0, method: str = "oracle-label",
                env: dict[str, Any] | None = None, eval_config: dict[str, Any] | None = None,
                train_seed: int = 0) -> list[Any]:
    """The labelling work units (one per task): ``method`` (an ``oracle-label`` name) on
    :func:`labelling_seeds`; run each with :func:`dvac.bench.evaluate.run_unit` (resumable)."""
    from dvac.execution import parse_method
    from dvac.execution.labelling import labelling_registered

    from .evaluate import WorkUnit

    with labelling_registered():
        spec = parse_method(method)
        if spec.kind != LABEL_KIND:
            raise ValueError(f"method must be an {LABEL_KIND} method (e.g. oracle-label-k10), got method={method!r}")
        name = spec.name
    seeds = tuple(labelling_seeds(episodes, seed_offset))
    return [WorkUnit(run_dir=str(run_dir), checkpoint=str(checkpoint), task=task, condition=condition,
                     method=name, seeds=seeds, env=dict(env or {}), eval=dict(eval_config or {}),
                     train_seed=train_seed) for task in tasks]


def run_labelling(units: Sequence[Any]) -> list[Any]:
    """Plan (``run.json``, kind ``eval``, preset ``oracle-label``) and run the labelling units of one run
    directory, each with :func:`dvac.bench.evaluate.run_unit` (resumable: a second call runs what is left)."""
    from dvac.execution.labelling import labelling_registered
    from dvac.rundir import PlannedUnit, lock_run_dir, write_plan

    from .evaluate import run_unit
    from .pipeline import run_versions

    if not units or len({u.run_dir for u in units}) != 1:
        raise ValueError(f"units must be non-empty and share one run_dir, got {sorted({u.run_dir for u in units})}")
    run_dir = units[0].run_dir
    with lock_run_dir(run_dir), labelling_registered():
        write_plan(run_dir, kind="eval", preset=LABEL_KIND, config={"units": [u.to_dict() for u in units]},
                   versions=run_versions(), units=[PlannedUnit(u.unit_key, tuple(u.seeds)) for u in units],
                   control_period_s=0.0125, status="running")
        return [run_unit(unit) for unit in units]
