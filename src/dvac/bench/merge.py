"""Benchmark runs made in slices, merged into the one run they add up to.

A sweep too long for one machine or one sitting is run in slices: ``dvac bench --preset P --tasks A`` on one
machine, ``--tasks B`` on another (or later). :func:`merge_runs` makes of them the run directory that
``dvac bench --preset P --tasks A B`` would have written: the union of their plans, their episode files,
checkpoints, demonstrations, gate artifacts and mode-template caches, copied as they are. Its analysis, report,
``dvac compare-trainings`` and ``dvac label`` then treat the slices as one run (pooled gaps over every case),
and ``dvac bench`` on it with the same preset and tasks resumes it like any run.

Refused, naming the difference, because the merged numbers would then not be one run's:

* a source that is not a finished bench run, or is being written (its lock is held);
* recipes that differ in anything but the cases, the worker count, the environments stepped together and the
  gate directories (none of which changes an episode; ``num_envs`` is outside every episode's fingerprint);
* the versions of a package in the episode fingerprint (dvac, MetaWorld, MuJoCo, torch, NumPy) or the control
  period;
* a case (task, condition) in two sources, and a multi-task recipe (its one policy is trained on every case of
  a slice, so two slices hold two different policies);
* an output directory that exists.

Labelling runs (``dvac label``) of disjoint cases merge the same way, into the one labelling run whose decisions
``dvac analyze`` and ``dvac fit-gate`` read as one table: their units must share the labelling method, the
layout seeds and the evaluation settings (one kind of label, one schema), and the same package versions.

The merge is written into a temporary sibling directory and renamed into place, so an interrupted merge leaves
no half-written run. ``run.json`` records each source (path, versions, wall time) in ``merged_from``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from dvac.rundir import (
    EPISODES_DIR,
    GATES_DIR,
    Plan,
    PlannedUnit,
    lock_run_dir,
    read_plan,
    write_plan,
)

from .decisions import LABEL_KIND
from .fingerprint import FINGERPRINT_PACKAGES
from .pipeline import _checkpoint_name, recorded_inference
from .presets import BenchPreset

__all__ = ["MERGE_EXEMPT_FIELDS", "merge_runs"]

MERGE_EXEMPT_FIELDS = frozenset({"cases", "demo_seeds", "workers", "num_envs", "gate_dirs"})
"""The recipe fields slices may differ in: which cases they ran (and their tasks' demonstration seeds), and
settings that change no episode."""


def _check_sources(plans: Sequence[Plan]) -> dict[str, int]:
    """Refuse sources that are not slices of one run (the module docstring's list); return task -> the seed
    its demonstrations were collected from, the same in every source that has the task."""
    first = plans[0]
    for plan in plans:
        where = str(plan.path.parent)
        if plan.kind != "bench":
            raise ValueError(f"sources must be `dvac bench` runs; {where!r} was written by `dvac {plan.kind}`")
        if plan.document.get("status") != "complete":
            raise ValueError(f"source {where!r} is not finished (status={plan.document.get('status')!r}): "
                             "resume it with the same `dvac bench` command first")
        if plan.config.get("multitask"):
            raise ValueError(f"source {where!r} trains one multi-task policy on its cases: slices of such a "
                             "run hold different policies and cannot be merged")
        if plan.preset != first.preset:
            raise ValueError(f"sources ran different presets: {first.preset!r} ({str(first.path.parent)!r}) "
                             f"vs {plan.preset!r} ({where!r})")
        differ = sorted(k for k in set(plan.config) | set(first.config)
                        if k not in MERGE_EXEMPT_FIELDS and plan.config.get(k) != first.config.get(k))
        if differ:
            name = differ[0]
            raise ValueError(f"sources differ in their recipe's {', '.join(differ)}: {name}="
                             f"{first.config.get(name)!r} in {str(first.path.parent)!r} vs "
                             f"{plan.config.get(name)!r} in {where!r}")
        _check_versions(plan, first)
        if plan.document.get("control_period_s") != first.document.get("control_period_s"):
            raise ValueError(f"sources differ in control_period_s: {first.document.get('control_period_s')!r} vs "
                             f"{plan.document.get('control_period_s')!r} in {where!r}")
    seeds: dict[str, tuple[int, str]] = {}
    for plan in plans:
        where, preset = str(plan.path.parent), BenchPreset.from_dict(dict(plan.config))
        for task in preset.tasks:
            seed = preset.demo_seed(task)
            if seeds.setdefault(task, (seed, where))[0] != seed:
                raise ValueError(f"{task}'s demonstrations were collected from seed {seeds[task][0]} in "
                                 f"{seeds[task][1]!r} and from seed {seed} in {where!r}: two different policies")
    owner: dict[tuple[str, str], str] = {}
    for plan in plans:
        for task, condition in plan.config["cases"]:
            where = str(plan.path.parent)
            if (task, condition) in owner:
                raise ValueError(f"case ({task}, {condition}) is in two sources, {owner[(task, condition)]!r} "
                                 f"and {where!r}: slices to merge must hold disjoint cases")
            owner[(task, condition)] = where
    return {task: seed for task, (seed, _) in seeds.items()}


def _check_versions(plan: Plan, first: Plan) -> None:
    """Refuse a source that ran other versions of a package in the episode fingerprint than the first."""
    for package in FINGERPRINT_PACKAGES:
        if plan.versions.get(package) != first.versions.get(package):
            raise ValueError(f"sources ran different {package} versions: {first.versions.get(package)!r} in "
                             f"{str(first.path.parent)!r} vs {plan.versions.get(package)!r} in "
                             f"{str(plan.path.parent)!r}")


def _copy_file(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(src, dst)


def _copy_episodes(source: Path, plan: Plan, staging: Path) -> None:
    """Copy the episode file of every unit ``plan`` lists (a unit without one has none yet)."""
    for unit in plan.units:
        path = source / EPISODES_DIR / unit.key.filename
        if path.is_file():
            _copy_file(path, staging / EPISODES_DIR / unit.key.filename)


def _copy_source(source: Path, plan: Plan, staging: Path) -> None:
    """Copy what the run of ``plan`` consists of: its planned units' episode files, and for its tasks the
    demonstrations, the checkpoints of every training seed and the mode templates; every gate artifact."""
    from .analysis.choice_window import TEMPLATES_DIR

    _copy_episodes(source, plan, staging)
    tasks = list(dict.fromkeys(task for task, _ in plan.config["cases"]))
    seeds = list(plan.config.get("train_seeds", [0]))
    for task in tasks:
        trees = [Path("data") / task, *(Path("checkpoints") / _checkpoint_name(task, s) for s in seeds)]
        for tree in trees:
            if (staging / tree).is_dir():  # the task's other conditions came from an earlier source
                _check_same_tree(staging / tree, source / tree)
            elif (source / tree).is_dir():
                shutil.copytree(source / tree, staging / tree)
        templates = source / TEMPLATES_DIR / f"{task}.json"
        if templates.is_file():
            _copy_file(templates, staging / TEMPLATES_DIR / templates.name)
    gates = source / GATES_DIR
    for artifact in sorted(gates.glob("*.json")) if gates.is_dir() else ():
        target = staging / GATES_DIR / artifact.name
        if target.exists():  # named by its SHA-256: the same name is the same artifact
            if target.read_bytes() != artifact.read_bytes():
                raise ValueError(f"gate artifact {artifact.name} differs between sources ({artifact})")
            continue
        _copy_file(artifact, target)


def _check_same_tree(copied: Path, other: Path) -> None:
    """Refuse a second copy of a task's demonstrations or checkpoint unless its files are the first's."""
    files = sorted(p.relative_to(copied) for p in copied.rglob("*") if p.is_file())
    theirs = sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file()) if other.is_dir() else []
    if files != theirs or any((copied / f).read_bytes() != (other / f).read_bytes() for f in files):
        raise ValueError(f"{other} differs from the copy of it in another source: the slices' cases of this task "
                         "were not run with the same demonstrations or policy")


def merge_runs(sources: Sequence[str | os.PathLike], out: str | os.PathLike) -> Path:
    """Merge finished bench runs of disjoint cases (slices of one recipe) into the new run directory ``out``.

    The merged ``run.json`` plans every source's units (in the sources' order), holds the recipe with the
    cases of every source (and the first source's worker count, environments per batch and gate
    directories, which change no episode), and the policy latency over all their calls; ``merged_from`` lists
    each source's path, versions, wall time and stage times. Its summary and report are not written here
    (``dvac report OUT``).

    Raises:
        ValueError: fewer than two sources, a source listed twice, ``out`` exists, or anything in the module
            docstring's list of refusals.
        FileNotFoundError: a source is no run directory.
    """
    paths = [Path(s) for s in sources]
    if len(paths) < 2:
        raise ValueError(f"sources must name at least two runs to merge, got {len(paths)}")
    if len({p.resolve() for p in paths}) != len(paths):
        raise ValueError(f"sources must be distinct, got {[str(p) for p in paths]}")
    out = Path(out)
    if out.exists():
        raise ValueError(f"out={str(out)!r} exists: the merged run is written into a new directory")
    plans = [read_plan(p) for p in paths]
    if any(_is_labelling(plan) for plan in plans):
        _check_labelling_sources(plans)
        return _staged(paths, out, _build_labelling)
    _check_sources(plans)
    return _staged(paths, out, _build_bench)


def _staged(paths: Sequence[Path], out: Path,
            build: Callable[[Path, Path, Sequence[Plan], Sequence[Path]], None]) -> Path:
    """Lock every source (refused at once where another process writes one), read their plans again under the
    locks (nobody wrote in between), ``build(staging, out, plans, paths)`` into a temporary sibling of ``out``, and
    rename it into place; an interrupted or refused build leaves nothing behind."""
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.merging-", dir=out.parent))
    try:
        with contextlib.ExitStack() as locks:
            for path in paths:
                locks.enter_context(lock_run_dir(path))
            build(staging, out, [read_plan(p) for p in paths], paths)
        os.rename(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def _build_bench(staging: Path, out: Path, plans: Sequence[Plan], paths: Sequence[Path]) -> None:
    """:func:`merge_runs` for bench runs: every source's files (:func:`_copy_source`) and the merged plan."""
    seeds = _check_sources(plans)
    for path, plan in zip(paths, plans, strict=True):
        _copy_source(path, plan, staging)
    seconds, calls = recorded_inference(path / EPISODES_DIR / unit.key.filename
                                        for path, plan in zip(paths, plans, strict=True) for unit in plan.units)
    first = plans[0]
    config = dict(first.config)
    config["cases"] = [list(case) for plan in plans for case in plan.config["cases"]]
    config["demo_seeds"] = [[task, seed] for task, seed in seeds.items()]
    units: list[PlannedUnit] = [unit for plan in plans for unit in plan.units]
    write_plan(
        staging, kind="bench", preset=first.preset, config=config, versions=dict(first.versions), units=units,
        control_period_s=first.document.get("control_period_s"),
        policy_latency_s=seconds / calls if calls else None,
        status="complete",
        merged_from=[_provenance(path, plan, plan.config["cases"]) for path, plan in zip(paths, plans, strict=True)],
    )


def _provenance(path: Path, plan: Plan, cases: Sequence[Sequence[Any]]) -> dict[str, Any]:
    doc = plan.document
    return {"run_dir": str(path.resolve()), "cases": [list(c) for c in cases],
            "versions": dict(plan.versions), "wall_time_s": doc.get("wall_time_s"), "stage_s": doc.get("stage_s")}


LABEL_UNIT_SHARED = ("method", "seeds", "env", "eval")
"""What every unit of merged labelling runs shares: the labelling oracle, its layouts and its settings."""


def _is_labelling(plan: Plan) -> bool:
    return plan.kind == "eval" and plan.preset == LABEL_KIND


def _check_labelling_sources(plans: Sequence[Plan]) -> None:
    """Refuse labelling runs whose decisions do not make one table: a source that is no finished labelling
    run, other versions, units that differ in :data:`LABEL_UNIT_SHARED`, a case in two sources."""
    for plan in plans:
        if not _is_labelling(plan):
            raise ValueError(f"sources must all be `dvac label` runs or all `dvac bench` runs; "
                             f"{str(plan.path.parent)!r} is a `dvac {plan.kind}` run (preset {plan.preset!r})")
    first = plans[0]
    first_unit = first.config["units"][0]
    owner: dict[Any, str] = {}
    for plan in plans:
        where = str(plan.path.parent)
        if plan.document.get("status") != "complete":
            raise ValueError(f"source {where!r} is not finished (status={plan.document.get('status')!r}): "
                             "resume it with the same `dvac label` command first")
        _check_versions(plan, first)
        for unit in plan.config["units"]:
            for name in LABEL_UNIT_SHARED:
                if unit.get(name) != first_unit.get(name):
                    raise ValueError(f"labelling units differ in {name}: {first_unit.get(name)!r} in "
                                     f"{str(first.path.parent)!r} vs {unit.get(name)!r} in {where!r}: one table "
                                     "needs one labelling oracle, layouts and settings")
        for planned in plan.units:
            if planned.key in owner:
                raise ValueError(f"case ({planned.key.task}, {planned.key.condition}, train seed "
                                 f"{planned.key.train_seed}) is labelled in two sources, {owner[planned.key]!r} and "
                                 f"{where!r}: labelling runs to merge must hold disjoint cases")
            owner[planned.key] = where


def _build_labelling(staging: Path, out: Path, plans: Sequence[Plan], paths: Sequence[Path]) -> None:
    """:func:`merge_runs` for labelling runs: the union of their units and episode files, each unit's policy
    (its checkpoint) as its source recorded it; ``config["source"]`` lists every source's."""
    _check_labelling_sources(plans)
    for path, plan in zip(paths, plans, strict=True):
        _copy_episodes(path, plan, staging)
    first = plans[0]
    config = {"units": [{**unit, "run_dir": str(out)}
                        for plan in plans for unit in plan.config["units"]],
              "source": [plan.config.get("source") for plan in plans]}
    write_plan(
        staging, kind=first.kind, preset=first.preset, config=config, versions=dict(first.versions),
        units=[unit for plan in plans for unit in plan.units],
        control_period_s=first.document.get("control_period_s"), status="complete",
        merged_from=[_provenance(path, plan, [[u.key.task, u.key.condition, u.key.train_seed] for u in plan.units])
                     for path, plan in zip(paths, plans, strict=True)],
    )
