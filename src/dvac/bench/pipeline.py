"""The embedded benchmark end to end: demonstrations -> a trained flow policy -> evaluation -> report.

``run_bench(preset, run_dir)`` runs every stage, reusing finished ones (a dataset, a checkpoint, recorded
episodes) unless told to redo them, so an interrupted ``dvac bench`` resumes where it stopped.

Run directory::

    RUN_DIR/
      .lock                           held (flock) by the one process evaluating into the run
      run.json                        preset, config, versions, expected units (written first)
      data/<task>/                    demonstrations (Parquet + meta.json)
      checkpoints/<name>/             safetensors + config.json per trained policy
      episodes/<task>__<condition>__<method>.jsonl    one line per finished episode, fingerprinted
      summary.json, report.md, report.html, figures/
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from dvac.execution import parse_method
from dvac.records import atomic_write_json, package_versions, read_jsonl

from .evaluate import EvalConfig, WorkUnit, episodes_path, run_unit
from .presets import PRESETS, BenchPreset, get_preset
from .progress import EpisodeProgress
from .rundir import check_recorded, checkpoint_document, lock_run_dir
from .runner import Runner, make_runner

__all__ = [
    "BenchPreset",
    "PRESETS",
    "get_preset",
    "run_bench",
    "plan_eval",
    "check_writable",
    "prepare_units",
    "write_eval_manifest",
    "run_versions",
    "RUN_FORMAT_VERSION",
]

RUN_FORMAT_VERSION = 1


def run_versions() -> dict[str, str]:
    """Versions recorded in run.json: the platform and every package a run's numbers depend on."""
    names = ("dvac", "numpy", "torch", "metaworld", "mujoco", "gymnasium", "pyarrow", "safetensors", "scipy",
             "matplotlib")
    return {**package_versions(names), "platform": platform.platform()}


def check_writable(directory: str | os.PathLike, what: str = "run directory") -> None:
    """Create ``directory`` and write a probe file there; ValueError naming it (and why) when that fails."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".write-probe-{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as err:
        blocker = next((p for p in (directory, *directory.parents) if p.exists() and not p.is_dir()), None)
        reason = f"{str(blocker)!r} is a file, not a directory" if blocker is not None else err.strerror or err
        raise ValueError(f"{what} {str(directory)!r} is not writable: {reason}") from err


def _checkpoint_name(preset: BenchPreset, task: str | None, seed: int) -> str:
    return f"{'multitask' if task is None else task}-s{seed}"


def _log(message: str) -> None:
    print(f"[dvac] {message}", file=sys.stderr, flush=True)


def prepare_data(
    preset: BenchPreset, run_dir: Path, *, redo: bool = False, progress: bool = True
) -> dict[str, Path]:
    """Collect (or reuse) each task's demonstrations; returns task -> dataset directory."""
    from .data import collect

    out = {}
    for i, task in enumerate(preset.tasks):
        path = run_dir / "data" / task
        _log(f"demonstrations for {task}: {path}")
        collect(
            task,
            preset.demos_per_task,
            seed=1000 * i,
            action_noise_std=preset.demo_action_noise,
            perturb_fraction=preset.demo_perturb_fraction,
            out_dir=path,
            overwrite=redo,
            progress=progress,
        )
        out[task] = path
    return out


def train_policies(
    preset: BenchPreset,
    run_dir: Path,
    datasets: dict[str, Path],
    *,
    redo: bool = False,
    progress: bool = True,
    runner: Runner | None = None,
) -> dict[tuple[str, int], Path]:
    """Train (or reuse) the policies; returns (task, train seed) -> checkpoint directory.

    One torch thread per policy (:data:`~dvac.bench.train.jobs.JOB_THREADS`); with a ``runner`` the
    policies train in parallel as its work units (local processes, Ray tasks), else one after another here.
    """
    from .train.jobs import TrainJob, run_train_job

    checkpoints: dict[tuple[str, int], Path] = {}
    groups: list[tuple[str | None, list[str]]] = (
        [(None, list(preset.tasks))] if preset.multitask else [(t, [t]) for t in preset.tasks]
    )
    jobs: list[tuple[TrainJob, list[str]]] = []
    parallel = runner is not None and len(groups) * len(preset.train_seeds) > 1
    for group_task, tasks in groups:
        for seed in preset.train_seeds:
            name = _checkpoint_name(preset, group_task, seed)
            path = run_dir / "checkpoints" / name
            jobs.append((TrainJob(name=name, datasets=tuple(str(datasets[t]) for t in tasks), out_dir=str(path),
                                  num_steps=preset.num_steps, policy=dict(preset.policy),
                                  train_preset=preset.train_preset, train={**preset.train, "seed": seed},
                                  overwrite=redo, progress=progress and not parallel), tasks))
            _log(f"training {name} on {', '.join(tasks)}: {path}")
            for t in tasks:
                checkpoints[(t, seed)] = path
    by_name = {job.name: tasks for job, tasks in jobs}
    if parallel:
        results = (result for _, result in runner.run(run_train_job, [job for job, _ in jobs]))
    else:
        results = (run_train_job(job) for job, _ in jobs)
    for r in results:
        _log(
            f"  {r['name']} {'reused' if r['reused'] else 'trained'} ({r['frames']} frames of "
            f"{', '.join(by_name[r['name']])}, {r['num_threads']} thread(s)): final loss {r['final_loss']:.4f}, "
            f"{r['samples_per_s']:.0f} samples/s, {r['num_parameters'] / 1e6:.2f}M parameters"
        )
    return checkpoints


def evaluation_units(
    preset: BenchPreset, run_dir: Path, checkpoints: dict[tuple[str, int], Path]
) -> list[WorkUnit]:
    from .envs import evaluation_seeds

    _check_cases(preset)
    seeds = tuple(evaluation_seeds(preset.episodes))
    eval_cfg = dataclasses.asdict(
        EvalConfig(
            num_envs=preset.num_envs, num_steps=preset.num_steps, tail=min(5, preset.num_steps),
            latency_steps=preset.latency_steps,
        )
    )
    units = []
    for task, condition in preset.cases:
        for train_seed in preset.train_seeds:
            for method in preset.methods:
                units.append(
                    WorkUnit(
                        run_dir=str(run_dir),
                        checkpoint=str(checkpoints[(task, train_seed)]),
                        task=task,
                        condition=condition,
                        method=parse_method(method).name,
                        seeds=seeds,
                        env={"max_episode_steps": preset.max_episode_steps},
                        eval=eval_cfg,
                        train_seed=train_seed,
                    )
                )
    return units


def _check_cases(preset: BenchPreset) -> None:
    """Every case's task, condition and step limit, and at least one method: ValueError before any work."""
    from .envs import EnvConfig

    if not preset.methods:
        raise ValueError("methods must name at least one strategy (e.g. fixed-8 dvac-alpha2), got none")
    for task, condition in preset.cases:
        EnvConfig(task=task, condition=condition, max_episode_steps=preset.max_episode_steps)


def prepare_units(units: Sequence[WorkUnit], *, redo: bool = False) -> None:
    """Before a run: with ``redo``, discard the units' recorded episodes; else refuse stale ones.

    Raises :class:`~dvac.bench.rundir.StaleEpisodesError` (one line: the file, the first differing
    fingerprint field, the ways out) when a unit's recorded episodes were made by something else.
    """
    from .evaluate import unit_fingerprint

    for unit in units:
        path = episodes_path(unit.run_dir, unit.task, unit.condition, unit.method, unit.train_seed)
        if redo:
            path.unlink(missing_ok=True)
        else:
            check_recorded(path, read_jsonl(path), unit_fingerprint(unit))


def evaluate_units(units: list[WorkUnit], runner: Runner, *, progress: bool = True) -> None:
    with EpisodeProgress(units, progress):
        for _unit, _result in runner.run(run_unit, units):
            pass


def run_bench(
    preset: BenchPreset | str,
    run_dir: str | os.PathLike,
    *,
    workers: int | None = None,
    redo: bool = False,
    progress: bool = True,
    report: bool = True,
    runner_factory: Callable[[int], Runner] = make_runner,
) -> dict[str, Any]:
    """Run the whole benchmark for ``preset`` into ``run_dir``; returns the summary (also summary.json).

    Holds the run directory's lock throughout; ``redo`` redoes every stage: datasets, checkpoints and
    episodes.
    """
    if isinstance(preset, str):
        preset = get_preset(preset)
    run_dir = Path(run_dir)
    check_writable(run_dir)
    with lock_run_dir(run_dir):
        return _run_bench(preset, run_dir, workers=workers, redo=redo, progress=progress, report=report,
                          runner_factory=runner_factory)


def _run_bench(preset: BenchPreset, run_dir: Path, *, workers: int | None, redo: bool, progress: bool,
               report: bool, runner_factory: Callable[[int], Runner]) -> dict[str, Any]:
    _check_cases(preset)
    started = time.time()
    n_workers = preset.workers if workers is None else workers
    runner = runner_factory(n_workers)
    # One session for every stage (a Ray runner starts its cluster once); training runs on the same runner.
    session = getattr(runner, "session", None)
    stage_s: dict[str, float] = {}  # wall time per stage of this invocation (a resumed stage counts its rest)
    with session() if session is not None else contextlib.nullcontext():
        mark = time.time()
        datasets = prepare_data(preset, run_dir, redo=redo, progress=progress)
        stage_s["data"], mark = time.time() - mark, time.time()
        checkpoints = train_policies(preset, run_dir, datasets, redo=redo, progress=progress,
                                     runner=runner if n_workers > 1 else None)
        stage_s["train"], mark = time.time() - mark, time.time()
        units = evaluation_units(preset, run_dir, checkpoints)
        prepare_units(units, redo=redo)
        write_run_manifest(run_dir, preset, units)
        _log(
            f"evaluating {len(units)} units ({sum(len(u.seeds) for u in units)} episodes) with {n_workers} "
            f"worker(s): {run_dir / 'episodes'}"
        )
        evaluate_units(units, runner, progress=progress)
        stage_s["eval"] = time.time() - mark
    write_run_manifest(run_dir, preset, units, wall_time_s=time.time() - started,
                       stage_s={**stage_s, "workers": n_workers, "runner": type(runner).__name__})
    if report:  # the report writes summary.json too: load and summarize the run once, there
        import json

        from .report import build_report

        paths = build_report(run_dir)
        _log(f"report: {paths.html} and {paths.markdown}")
        summary = json.loads(paths.summary.read_text())
    else:
        from .analysis import load_run, summarize, write_summary

        run = load_run(run_dir)
        summary = summarize(run)
        write_summary(run, summary=summary)
    _log(f"summary: {run_dir / 'summary.json'}")
    return summary


def write_run_manifest(
    run_dir: Path, preset: BenchPreset, units: list[WorkUnit], *, wall_time_s: float | None = None,
    stage_s: dict[str, Any] | None = None,
) -> None:
    """run.json: what the run is, what it expects, and measured timing (policy latency from the episodes;
    ``stage_s``: this invocation's wall seconds per stage, with its worker count and runner)."""
    latency, calls = 0.0, 0
    for u in units:
        for rec in read_jsonl(
            episodes_path(u.run_dir, u.task, u.condition, u.method, u.train_seed)
        ):
            latency += float(rec.get("inference_time_s", 0.0))
            calls += int(rec.get("policy_calls", 0))
    manifest = {
        "format_version": RUN_FORMAT_VERSION,
        "preset": preset.name,
        "config": preset.to_dict(),
        "versions": run_versions(),
        "expected_units": [
            {
                "task": u.task,
                "condition": u.condition,
                "method": u.method,
                "seeds": list(u.seeds),
                "train_seed": u.train_seed,
            }
            for u in units
        ],
        # MetaWorld's control period: frame_skip 5 x MuJoCo timestep 0.0025 s = 12.5 ms.
        "control_period_s": 0.0125,
        "policy_latency_s": latency / calls if calls else None,
        "wall_time_s": wall_time_s,
        "stage_s": stage_s,
        "status": "complete" if wall_time_s is not None else "running",
    }
    atomic_write_json(run_dir / "run.json", manifest)


def plan_eval(
    run_dir: str | os.PathLike,
    checkpoint: str | os.PathLike,
    task: str,
    *,
    condition: str = "clean",
    methods: Sequence[str],
    episodes: int,
    max_episode_steps: int,
    num_envs: int,
    num_steps: int,
    workers: int,
    allow_task_mismatch: bool = False,
    latency_steps: int = 0,
) -> tuple[list[WorkUnit], BenchPreset]:
    """Validate a stand-alone evaluation (one checkpoint, task and condition) and plan its units; writes nothing.

    Raises ValueError (FileNotFoundError for a missing checkpoint) naming the bad argument: an unknown task,
    condition or method, no method, a method that does not fit the checkpoint's chunk size, or a task the
    checkpoint was not trained on (unless ``allow_task_mismatch``; a multi-task checkpoint always refuses one).
    """
    from .envs import resolve_task

    specs = [parse_method(m) for m in methods]
    if not specs:
        raise ValueError("methods must name at least one strategy (e.g. fixed-8 dvac-alpha2), got none")
    task = resolve_task(task)
    checkpoint = Path(checkpoint)
    document = checkpoint_document(checkpoint)
    horizon = int(document["policy_config"].get("chunk_size", 0))
    for spec in specs:
        spec.check_chunk_size(horizon)
    trained = document.get("tasks")
    if trained and task not in trained:
        multi = len(trained) > 1 or int(document["policy_config"].get("num_tasks", 1)) > 1
        if multi or not allow_task_mismatch:
            raise ValueError(
                f"checkpoint {str(checkpoint)!r} was trained on {', '.join(trained)}, not on task={task!r}; "
                + ("a multi-task checkpoint runs only its own tasks" if multi
                   else "evaluate it on its own task, or pass --allow-task-mismatch to run it anyway")
            )
    preset = BenchPreset(
        name="eval",
        cases=((task, condition),),
        demos_per_task=1,
        episodes=episodes,
        methods=tuple(spec.name for spec in specs),
        max_episode_steps=max_episode_steps,
        num_envs=num_envs,
        num_steps=num_steps,
        workers=workers,
        latency_steps=latency_steps,
    )
    units = evaluation_units(preset, Path(run_dir), {(task, 0): checkpoint})
    return units, preset


def write_eval_manifest(
    run_dir: str | os.PathLike,
    checkpoint: str | os.PathLike,
    task: str,
    *,
    redo: bool = False,
    **plan: Any,
) -> tuple[list[WorkUnit], BenchPreset]:
    """:func:`plan_eval`, then :func:`prepare_units` and run.json (the caller holds the run's lock)."""
    units, preset = plan_eval(run_dir, checkpoint, task, **plan)
    run_dir = Path(run_dir)
    check_writable(run_dir)
    prepare_units(units, redo=redo)
    write_run_manifest(run_dir, preset, units)
    return units, preset
