"""Run the labelling oracle (``oracle-label``) on training layouts: plan the units and run them.

The units are ordinary work units (:class:`dvac.bench.evaluate.WorkUnit`) on
:func:`dvac.bench.decisions.labelling_seeds`; :func:`run_labelling` writes the run's ``run.json`` and runs each
with :func:`~dvac.bench.evaluate.run_unit`, so the decisions are written, fingerprinted and resumed like every
episode. Read them back with :func:`dvac.bench.decisions.load_decisions`.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dvac._validate import require_int

from .decisions import LABEL_KIND, labelling_seeds

__all__ = ["label_units", "run_labelling", "label_bench_run"]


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


def run_labelling(units: Sequence[Any], runner: Any = None, *, progress: bool = False,
                  source: Mapping[str, Any] | None = None) -> list[Any]:
    """Plan (``run.json``, kind ``eval``, preset ``oracle-label``) and run the labelling units of one run
    directory (resumable: a second call runs what is left). Without a ``runner`` each unit runs here with
    :func:`dvac.bench.evaluate.run_unit`; with one (``dvac.bench.runner.make_runner``) on its workers, the dearest
    first (their processes register the labelling family themselves). ``source``: where the units' policies
    come from, recorded in ``run.json``."""
    from dvac.execution.labelling import labelling_registered
    from dvac.rundir import PlannedUnit, lock_run_dir, write_plan

    from .evaluate import run_unit
    from .pipeline import evaluate_units, prepare_units, run_versions

    if not units or len({u.run_dir for u in units}) != 1:
        raise ValueError(f"units must be non-empty and share one run_dir, got {sorted({u.run_dir for u in units})}")
    run_dir = units[0].run_dir
    started = time.time()
    with lock_run_dir(run_dir), labelling_registered():
        config: dict[str, Any] = {"units": [u.to_dict() for u in units]}
        if source is not None:
            config["source"] = dict(source)

        def plan(**timing: Any) -> None:
            write_plan(run_dir, kind="eval", preset=LABEL_KIND, config=config,
                       versions=run_versions(), units=[PlannedUnit(u.unit_key, tuple(u.seeds)) for u in units],
                       control_period_s=0.0125, **timing)

        plan(status="running")
        if runner is None:
            results = [run_unit(unit) for unit in units]
        else:
            prepare_units(list(units))  # stale records (another policy, other settings) are refused before any work
            evaluate_units(list(units), runner, progress=progress)
            results = []
        # Only a run whose every unit finished says so (an interrupted one stays "running" and resumes).
        plan(wall_time_s=time.time() - started, status="complete")
        return results


def label_bench_run(bench_dir: str | os.PathLike[str], out: str | os.PathLike[str], *, episodes: int = 50,
                    method: str = "oracle-label", tasks: Sequence[str] | None = None, seed_offset: int = 0,
                    workers: int = 1, progress: bool = True) -> Path:
    """Label the decisions of a ``dvac bench`` run's own policies on training layouts, into ``out``.

    Every case (task, condition, training seed) of the bench run (or of ``tasks`` among them) gets one unit of
    ``method`` (an ``oracle-label`` name) on :func:`~dvac.bench.decisions.labelling_seeds` (``episodes``
    layouts from ``seed_offset``, disjoint from the evaluation seeds), with the run's checkpoint of that case
    and its evaluation settings (step limit, environments per batch, M, L), so a gate fitted on them
    (``dvac fit-gate OUT``) is fitted on the policy and settings it will be evaluated with. Resumable.

    Raises:
        ValueError: ``bench_dir`` is not a bench run, a checkpoint is missing or unfinished, ``tasks`` names
            a task the run does not have, or ``method`` is no ``oracle-label`` method.
    """
    from dvac.execution import parse_method
    from dvac.execution.labelling import labelling_registered
    from dvac.rundir import read_plan

    from .pipeline import _checkpoint_name, evaluation_units
    from .presets import BenchPreset
    from .runner import make_runner
    from .train import TRAIN_RESULT_FILE

    bench_dir, out = Path(bench_dir), Path(out)
    plan = read_plan(bench_dir)
    if plan.kind != "bench":
        raise ValueError(f"bench_dir {str(bench_dir)!r} was written by `dvac {plan.kind}`, not `dvac bench`: "
                         "labelling uses a bench run's checkpoints")
    with labelling_registered():
        spec = parse_method(method)
        if spec.kind != LABEL_KIND:
            raise ValueError(f"method must be an {LABEL_KIND} method (e.g. oracle-label-k10), got method={method!r}")
        name = spec.name
        preset = BenchPreset.from_dict(plan.config)
        if tasks is not None:
            from .envs import resolve_task

            wanted = [resolve_task(t) for t in tasks]
            unknown = sorted(set(wanted) - set(preset.tasks))
            if unknown or not wanted:
                raise ValueError(f"tasks must name tasks of the bench run {list(preset.tasks)}, got tasks={list(tasks)}")
            # The kept tasks keep their demonstration seeds (a merged run lists every task's: the rest are refused).
            kept = tuple(c for c in preset.cases if c[0] in wanted)
            preset = dataclasses.replace(preset, cases=kept, demo_seeds=tuple(
                (t, preset.demo_seed(t)) for t in dict.fromkeys(task for task, _ in kept)))
        preset = dataclasses.replace(preset, methods=(name,), gate_dirs=())
        checkpoints = {}
        for task in preset.tasks:
            for seed in preset.train_seeds:
                path = bench_dir / "checkpoints" / _checkpoint_name(None if preset.multitask else task, seed)
                if not (path / TRAIN_RESULT_FILE).is_file():
                    raise ValueError(f"the bench run has no finished checkpoint for ({task}, train seed {seed}): "
                                     f"{str(path)!r}; finish `dvac bench` first")
                checkpoints[(task, seed)] = path
        seeds = labelling_seeds(require_int("episodes", episodes, low=1), seed_offset)
        units = evaluation_units(preset, out, checkpoints, seeds=seeds)
    source = {"bench_dir": str(bench_dir), "preset": plan.preset, "method": name, "episodes": episodes,
              "seed_offset": seed_offset}
    runner = make_runner(require_int("workers", workers, low=1)) if workers > 1 else None
    run_labelling(units, runner, progress=progress, source=source)
    return out
