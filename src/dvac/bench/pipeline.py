"""The embedded benchmark end to end: demonstrations -> a trained flow policy -> evaluation -> report.

The one place evaluation is orchestrated, for ``dvac bench`` (:func:`run_bench`) and ``dvac eval``
(:func:`run_eval`)::

    check everything (cases, methods, chunk size, latency, checkpoint, run kind)   nothing written yet
    -> data/<task>/ (collect) -> checkpoints/<name>/ (train)                       bench only, reused
    -> plan the units -> refuse stale episodes -> gates/, run.json (the plan)      dvac.rundir
    -> the runner runs each unit: episodes/<unit>.jsonl, one line per episode     evaluate.run_unit
    -> run.json (timings) -> summary.json (+ report.md, report.html)              analysis, report

With several workers (and a runner that runs a :class:`~dvac.bench.runner.JobGraph`), ``dvac bench``
trains and evaluates in one pool (:func:`train_and_evaluate`): run.json's plan is written before training,
and a case's units start as soon as its checkpoint is done, while other policies still train.

Every stage reuses what is finished (a dataset, a checkpoint, recorded episodes) unless told to redo it,
so an interrupted run resumes where it stopped. The directory's layout is :mod:`dvac.rundir`'s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dvac.execution import MethodSpec, parse_method
from dvac.execution.gate_store import gate_document, resolve_gates, store_gates, stored_documents
from dvac.execution.oracle import HindsightConfig
from dvac.records import package_versions, read_jsonl
from dvac.rundir import PlannedUnit, check_kind, lock_run_dir, write_plan, write_summary

from .evaluate import EvalConfig, WorkUnit, run_unit
from .fingerprint import check_checkpoint, check_recorded
from .presets import PRESETS, BenchPreset, get_preset
from .progress import EpisodeProgress
from .runner import Runner, make_runner

if TYPE_CHECKING:
    from .runner import JobGraph
    from .train.jobs import TrainJob

__all__ = [
    "BenchPreset",
    "PRESETS",
    "get_preset",
    "run_bench",
    "run_eval",
    "plan_eval",
    "training_jobs",
    "train_policies",
    "train_and_evaluate",
    "job_graph",
    "check_methods",
    "check_writable",
    "prepare_units",
    "finish_run",
    "run_versions",
]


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
        try:
            probe.write_text("ok")
        finally:  # a full disk fails the write after creating the file: leave nothing behind
            probe.unlink(missing_ok=True)
    except OSError as err:
        blocker = next((p for p in (directory, *directory.parents) if p.exists() and not p.is_dir()), None)
        reason = f"{str(blocker)!r} is a file, not a directory" if blocker is not None else err.strerror or err
        raise ValueError(f"{what} {str(directory)!r} is not writable: {reason}") from err


def _checkpoint_name(task: str | None, seed: int) -> str:
    return f"{'multitask' if task is None else task}-s{seed}"


def _log(message: str) -> None:
    print(f"[dvac] {message}", file=sys.stderr, flush=True)


def prepare_data(
    preset: BenchPreset, run_dir: Path, *, redo: bool = False, progress: bool = True
) -> dict[str, Path]:
    """Collect (or reuse) each task's demonstrations; returns task -> dataset directory."""
    from .data import collect

    out = {}
    for task in preset.tasks:
        path = run_dir / "data" / task
        _log(f"demonstrations for {task}: {path}")
        collect(
            task,
            preset.demos_per_task,
            seed=preset.demo_seed(task),
            action_noise_std=preset.demo_action_noise,
            perturb_fraction=preset.demo_perturb_fraction,
            modes=preset.demo_modes,
            out_dir=path,
            overwrite=redo,
            progress=progress,
        )
        out[task] = path
    return out


def training_jobs(
    preset: BenchPreset, run_dir: Path, datasets: dict[str, Path], *, redo: bool = False, progress: bool = True
) -> tuple[list[TrainJob], dict[tuple[str, int], Path]]:
    """The preset's training jobs (one per task, or one multi-task policy, per training seed) and
    (task, train seed) -> checkpoint directory."""
    from .train.jobs import TrainJob

    checkpoints: dict[tuple[str, int], Path] = {}
    groups: list[tuple[str | None, list[str]]] = (
        [(None, list(preset.tasks))] if preset.multitask else [(t, [t]) for t in preset.tasks]
    )
    jobs: list[TrainJob] = []
    for group_task, tasks in groups:
        for seed in preset.train_seeds:
            name = _checkpoint_name(group_task, seed)
            path = run_dir / "checkpoints" / name
            jobs.append(TrainJob(name=name, datasets=tuple(str(datasets[t]) for t in tasks), out_dir=str(path),
                                 num_steps=preset.num_steps, policy=dict(preset.policy),
                                 train_preset=preset.train_preset, train={**preset.train, "seed": seed},
                                 overwrite=redo, progress=progress))
            _log(f"training {name} on {', '.join(tasks)}: {path}")
            for t in tasks:
                checkpoints[(t, seed)] = path
    return jobs, checkpoints


def _log_trained(r: dict[str, Any]) -> None:
    _log(
        f"  {r['name']} {'reused' if r['reused'] else 'trained'} ({r['frames']} frames of "
        f"{', '.join(r['tasks'])}, {r['num_threads']} thread(s)): final loss {r['final_loss']:.4f}, "
        f"{r['samples_per_s']:.0f} samples/s, {r['num_parameters'] / 1e6:.2f}M parameters"
    )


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
    from .train.jobs import run_train_job

    groups = 1 if preset.multitask else len(preset.tasks)
    parallel = runner is not None and groups * len(preset.train_seeds) > 1
    jobs, checkpoints = training_jobs(preset, run_dir, datasets, redo=redo, progress=progress and not parallel)
    if parallel:
        results = (result for _, result in runner.run(run_train_job, jobs))
    else:
        results = (run_train_job(job) for job in jobs)
    for r in results:
        _log_trained(r)
    return checkpoints


def job_graph(jobs: Sequence[TrainJob], units: Sequence[WorkUnit], *, after_all_training: bool = False,
              check: bool = True) -> JobGraph:
    """The graph :func:`train_and_evaluate` runs: the training jobs (rank 0, in order), then the units in
    :func:`schedule`'s order (rank 1), each needing the job that trains its checkpoint.

    ``after_all_training``: each unit needs every training job instead, i.e. all training, then all
    evaluation (what a run does without ``run_graph``), for comparing the two on the same durations
    (:func:`~dvac.bench.runner.simulate`). ``check``: refuse a unit's stale episodes when it is taken
    (off for a simulation, which reads no files).
    """
    from .runner import JobGraph
    from .train.jobs import run_train_job

    graph = JobGraph()
    trained = {job.out_dir: graph.add(job.name, run_train_job, job, rank=0) for job in jobs}
    for unit in schedule(units):
        if unit.checkpoint not in trained:
            raise ValueError(f"unit {unit.key} evaluates checkpoint {unit.checkpoint!r}, which no training job "
                             f"writes (jobs write {sorted(trained)})")
        graph.add(unit.key, run_unit, unit, needs=tuple(trained.values()) if after_all_training
                  else (trained[unit.checkpoint],), rank=1,
                  check=functools.partial(prepare_units, [unit]) if check else None)
    return graph


def train_and_evaluate(
    preset: BenchPreset,
    run_dir: Path,
    datasets: dict[str, Path],
    runner: Runner,
    *,
    redo: bool = False,
    progress: bool = True,
) -> tuple[list[WorkUnit], list[dict[str, Any]]]:
    """Training and evaluation as one :class:`~dvac.bench.runner.JobGraph` on ``runner`` (its ``run_graph``).

    A case's units become ready when its checkpoint is done; a free worker takes a ready training job first
    (they are long and gate everything after them), else the dearest ready unit (:func:`schedule`). So
    with more trainings than workers, a worker whose training finished evaluates that case while the
    others still train, instead of idling until the last training ends. Nothing a result depends on
    changes: each training job is the same one-thread job, each unit's episodes are its own whatever runs
    beside it, and finished checkpoints and episodes are reused. A unit's recorded episodes are checked
    against its fingerprint (which hashes the checkpoint) just before it starts; a stale file refuses
    that unit and is raised, as :class:`~dvac.bench.fingerprint.StaleEpisodesError`, after the rest.

    Writes run.json's plan first. Returns the units and each job's timing (``name``, ``kind``:
    ``train``/``eval``, ``start_s``, ``end_s``: wall seconds since the first job started).
    """
    from .train.jobs import run_train_job

    jobs, checkpoints = training_jobs(preset, run_dir, datasets, redo=redo, progress=False)
    units = evaluation_units(preset, run_dir, checkpoints)
    if redo:
        prepare_units(units, redo=True)
    _store_unit_gates(run_dir, units)
    write_run_manifest(run_dir, "bench", preset, units)
    graph = job_graph(jobs, units)
    _log(
        f"evaluating {len(units)} units ({sum(len(u.seeds) for u in units)} episodes) with "
        f"{getattr(runner, 'num_workers', '?')} worker(s) as their policies finish: {run_dir / 'episodes'}"
    )
    with EpisodeProgress(units, progress):
        for job, result in runner.run_graph(graph):
            if job.fn is run_train_job:
                _log_trained(result)
    timings = [{"name": j.name, "kind": "train" if j.fn is run_train_job else "eval",
                "start_s": round(j.start_s, 3), "end_s": round(j.end_s, 3)}
               for j in graph.jobs if j.start_s is not None and j.end_s is not None]
    return units, timings


def check_methods(methods: Sequence[str], *, chunk_size: int, num_steps: int, latency_steps: int) -> list[MethodSpec]:
    """Every method parsed and checked against the policy's H, M and the latency d, before any work.

    Raises one ValueError naming every method that cannot run (and why), so a run is never refused half-way
    through; a latency that excludes some methods says which, so they can be dropped with ``--methods``.
    """
    if not methods:
        raise ValueError("methods must name at least one strategy (e.g. fixed-8 dvac-alpha2), got none")
    specs = [parse_method(m) for m in methods]
    problems = []
    for spec in specs:
        tail = spec.variance_tail
        try:
            spec.check_chunk_size(chunk_size)
            if tail is not None and not 2 <= tail <= num_steps:
                raise ValueError(f"its tail L={tail} needs 2 <= L <= num_steps={num_steps}")
            spec.check_latency(chunk_size, latency_steps)
        except ValueError as err:
            problems.append(f"{spec.name} ({err})")
    if problems:
        where = f"chunk size H={chunk_size}, num_steps={num_steps}" + (
            f", latency_steps={latency_steps}" if latency_steps else "")
        raise ValueError(f"{len(problems)} method(s) cannot run with {where}: " + "; ".join(problems)
                         + "; drop them from --methods" + (" or lower --latency-steps" if latency_steps else ""))
    return specs


def _check_preset(preset: BenchPreset, run_dir: Path) -> None:
    """Every check of a benchmark run that needs no data or checkpoint: cases, the training recipe, the gate
    methods' artifacts (found in ``preset.gate_dirs`` and ``RUN_DIR/gates``, then loaded), methods against H,
    M and the latency."""
    from .envs import EnvConfig
    from .policy.config import PolicyConfig
    from .train.config import TrainConfig

    for task, condition in preset.cases:
        EnvConfig(task=task, condition=condition, max_episode_steps=preset.max_episode_steps)
    for seed in preset.train_seeds:  # the recipe of every training job (e.g. warmup_steps <= steps)
        TrainConfig.preset(preset.train_preset, **{**preset.train, "seed": seed})
    resolve_gates(preset.methods, preset.gate_dirs, run_dir)
    chunk_size = int(preset.policy.get("chunk_size", PolicyConfig.chunk_size))
    check_methods(preset.methods, chunk_size=chunk_size, num_steps=preset.num_steps,
                  latency_steps=preset.latency_steps)


def evaluation_units(
    preset: BenchPreset, run_dir: Path, checkpoints: dict[tuple[str, int], Path], *,
    seeds: Sequence[int] | None = None,
) -> list[WorkUnit]:
    """The preset's units, each with the seeds its method runs (a method may cap them, e.g. the hindsight
    oracle's first K), so the plan says exactly what will be run, and a gate method's artifact document
    (loaded by :func:`~dvac.execution.gate_store.resolve_gates` first), which its workers build it from.
    ``seeds``: the layouts (default: the preset's ``episodes`` evaluation seeds; labelling passes training
    layouts, :func:`~dvac.bench.labelling.label_bench_run`)."""
    from .envs import evaluation_seeds

    seeds = tuple(evaluation_seeds(preset.episodes)) if seeds is None else tuple(int(s) for s in seeds)
    eval_cfg = dataclasses.asdict(
        EvalConfig(
            num_envs=preset.num_envs, num_steps=preset.num_steps, tail=min(5, preset.num_steps),
            latency_steps=preset.latency_steps, record_hand_path=preset.record_hand_path,
        )
    )
    if not preset.record_hand_path:  # absent when off: the units and fingerprints of other runs stay as they were
        del eval_cfg["record_hand_path"]
    units = []
    for task, condition in preset.cases:
        for train_seed in preset.train_seeds:
            for method in preset.methods:
                spec = parse_method(method)
                limit = spec.max_seeds
                units.append(
                    WorkUnit(
                        run_dir=str(run_dir),
                        checkpoint=str(checkpoints[(task, train_seed)]),
                        task=task,
                        condition=condition,
                        method=spec.name,
                        seeds=seeds if limit is None else seeds[:limit],
                        env={"max_episode_steps": preset.max_episode_steps},
                        eval=eval_cfg,
                        train_seed=train_seed,
                        gate=gate_document(spec.name, task),
                    )
                )
    return units


def prepare_units(units: Sequence[WorkUnit], *, redo: bool = False) -> None:
    """Before a run: with ``redo``, discard the units' recorded episodes; else refuse stale ones.

    Raises :class:`~dvac.bench.fingerprint.StaleEpisodesError` (one line: the file, the first differing
    fingerprint field, the ways out) when a unit's recorded episodes were made by something else.
    """
    from .evaluate import unit_fingerprint

    for unit in units:
        if redo:
            unit.path.unlink(missing_ok=True)
        else:
            check_recorded(unit.path, read_jsonl(unit.path), unit_fingerprint(unit))


def _store_unit_gates(run_dir: str | os.PathLike, units: Sequence[WorkUnit]) -> None:
    """Keep in ``RUN_DIR/gates`` every gate artifact the units carry, and those their names resolve through
    (:func:`~dvac.execution.gate_store.stored_documents`): a resume needs no ``--gates``."""
    store_gates(run_dir, stored_documents((u.method, u.gate) for u in units))


def evaluate_units(units: list[WorkUnit], runner: Runner, *, progress: bool = True) -> None:
    """Run every unit on ``runner``, the dearest first (:func:`schedule`); each unit's episodes are its own,
    whatever the order."""
    with EpisodeProgress(units, progress):
        for _unit, _result in runner.run(run_unit, schedule(units)):
            pass


LOOKAHEAD_COST = 40.0
"""A simulator-backed strategy's cost per episode step, in plain episode steps: ``oracle-hindsight`` steps
5 candidates x 32 look-ahead steps (and their policy calls) at each decision."""

POLICY_COST = 4.0
"""One policy query per step per environment, in plain environment steps (a call of the benchmark's policy
on a block of 8 rows costs about as much CPU as 4 x 8 environment steps)."""


def unit_cost(unit: WorkUnit) -> float:
    """A rough relative estimate of a unit's CPU time (seeds x per-step cost), to order the units; never
    part of a result. Per step: an environment step, plus the method's queries per step (fixed-N: 1/N;
    temporal ensembling and the shadow oracle: every step; the adaptive ones: about 1/4) x samples x
    :data:`POLICY_COST`; a method that needs the simulator costs :data:`LOOKAHEAD_COST` steps per step."""
    spec = parse_method(unit.method)
    if spec.needs.simulator:
        return _lookahead_cost(spec.config, len(unit.seeds))
    if spec.kind == "fixed":
        per_step = 1.0 / spec.config.n
    elif spec.kind in ("te", "oracle-shadow"):
        per_step = 1.0
    else:
        per_step = 0.25
    return len(unit.seeds) * (1.0 + POLICY_COST * spec.needs.samples * per_step)


def _lookahead_cost(config: Any, seeds: int) -> float:
    """:data:`LOOKAHEAD_COST` per seed, scaled for the hindsight oracles by what their look-ahead does: the
    seeds they evaluate (``-k``), candidates x look-ahead steps against the default 5 x 32, and R replicates
    (``-e``); another simulator-backed strategy costs :data:`LOOKAHEAD_COST` per seed."""
    if not isinstance(config, HindsightConfig):
        return seeds * LOOKAHEAD_COST
    default = HindsightConfig()
    if config.max_seeds is not None:
        seeds = min(seeds, config.max_seeds)
    work = len(config.candidates) * config.horizon / (len(default.candidates) * default.horizon)
    return seeds * LOOKAHEAD_COST * work * (config.replicates or 1)


def schedule(units: Sequence[WorkUnit]) -> list[WorkUnit]:
    """The order to start ``units`` in: longest first by :func:`unit_cost` (ties in the plan's order), so
    that a pool of workers ends on short units together instead of one worker finishing the dearest unit
    (the hindsight oracle, last in the plan) while the others idle."""
    return sorted(units, key=unit_cost, reverse=True)


_WAY_OUT = "use another --run-dir"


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

    Every check runs first (nothing is written before they pass); then the run holds the directory's lock
    throughout. ``redo`` redoes every stage: datasets, checkpoints and episodes.
    """
    if isinstance(preset, str):
        preset = get_preset(preset)
    _check_preset(preset, Path(run_dir))
    n_workers = preset.workers if workers is None else workers
    runner = runner_factory(n_workers)
    run_dir = Path(run_dir)
    check_kind(run_dir, "bench", way_out=_WAY_OUT)
    check_writable(run_dir)
    with lock_run_dir(run_dir):
        check_kind(run_dir, "bench", way_out=_WAY_OUT)  # again under the lock: nobody wrote in between
        return _run_bench(preset, run_dir, n_workers=n_workers, runner=runner, redo=redo, progress=progress,
                          report=report)


def _run_bench(preset: BenchPreset, run_dir: Path, *, n_workers: int, runner: Runner, redo: bool, progress: bool,
               report: bool) -> dict[str, Any]:
    started = time.time()
    # One session for every stage (a Ray runner starts its cluster once); training runs on the same runner.
    session = getattr(runner, "session", None)
    stage_s: dict[str, float] = {}  # wall time per stage of this invocation (a resumed stage counts its rest)
    extra: dict[str, Any] = {}
    with session() if session is not None else contextlib.nullcontext():
        mark = time.time()
        datasets = prepare_data(preset, run_dir, redo=redo, progress=progress)
        stage_s["data"], mark = time.time() - mark, time.time()
        if n_workers > 1 and hasattr(runner, "run_graph"):
            # One pool for both stages: a case is evaluated as soon as its policy is trained.
            units, timings = train_and_evaluate(preset, run_dir, datasets, runner, redo=redo, progress=progress)
            graph_s = time.time() - mark
            trained = max((t["end_s"] for t in timings if t["kind"] == "train"), default=0.0)
            # "train": until the last training ended; "eval": the evaluation left after it.
            stage_s.update(train=trained, eval=max(0.0, graph_s - trained), overlapped=True)
            extra["job_s"] = timings
        else:  # one worker, or a runner without run_graph: all training, then all evaluation
            checkpoints = train_policies(preset, run_dir, datasets, redo=redo, progress=progress,
                                         runner=runner if n_workers > 1 else None)
            stage_s["train"], mark = time.time() - mark, time.time()
            units = evaluation_units(preset, run_dir, checkpoints)
            prepare_units(units, redo=redo)
            _store_unit_gates(run_dir, units)
            write_run_manifest(run_dir, "bench", preset, units)
            _log(
                f"evaluating {len(units)} units ({sum(len(u.seeds) for u in units)} episodes) with {n_workers} "
                f"worker(s): {run_dir / 'episodes'}"
            )
            evaluate_units(units, runner, progress=progress)
            stage_s["eval"] = time.time() - mark
    write_run_manifest(run_dir, "bench", preset, units, wall_time_s=time.time() - started,
                       stage_s={**stage_s, "workers": n_workers, "runner": type(runner).__name__}, **extra)
    summary, _notes = finish_run(run_dir, report=report)
    return summary


def finish_run(run_dir: str | os.PathLike, *, report: bool) -> tuple[dict[str, Any], tuple[str, ...]]:
    """Load the finished run once and write ``summary.json`` (and, with ``report``, the report files).

    Returns the summary and the loading notes (a truncated line, episodes outside the plan, ...).
    """
    from .analysis import load_run, summarize

    run = load_run(run_dir)
    if report:
        from .report import build_report

        paths = build_report(run)
        _log(f"report: {paths.html} and {paths.markdown}")
        summary = json.loads(paths.summary.read_text())
    else:
        summary = summarize(run)
        write_summary(run.run_dir, summary)
    _log(f"summary: {Path(run_dir) / 'summary.json'}")
    return summary, run.notes


def recorded_inference(paths: Iterable[str | os.PathLike]) -> tuple[float, int]:
    """(inference seconds, policy calls) summed over the episodes recorded in ``paths`` (absent files: none);
    their ratio is a run's measured latency per policy call."""
    seconds, calls = 0.0, 0
    for path in paths:
        for rec in read_jsonl(path):
            seconds += float(rec.get("inference_time_s", 0.0))
            calls += int(rec.get("policy_calls", 0))
    return seconds, calls


def write_run_manifest(
    run_dir: Path, kind: str, preset: BenchPreset, units: list[WorkUnit], *, wall_time_s: float | None = None,
    stage_s: dict[str, Any] | None = None, job_s: list[dict[str, Any]] | None = None,
) -> None:
    """run.json: what the run is, what it plans, and measured timing (policy latency from the episodes;
    ``stage_s``: this invocation's wall seconds per stage, with its worker count and runner; ``job_s``:
    each job's start and end when training and evaluation ran as one graph, :func:`train_and_evaluate`)."""
    latency, calls = recorded_inference(u.path for u in units)
    write_plan(
        run_dir, kind=kind, preset=preset.name, config=preset.to_dict(), versions=run_versions(),
        units=[PlannedUnit(u.unit_key, tuple(u.seeds)) for u in units],
        # MetaWorld's control period: frame_skip 5 x MuJoCo timestep 0.0025 s = 12.5 ms.
        control_period_s=0.0125,
        policy_latency_s=latency / calls if calls else None,
        wall_time_s=wall_time_s,
        stage_s=stage_s,
        **({} if job_s is None else {"job_s": job_s}),
        status="complete" if wall_time_s is not None else "running",
    )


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
    gate_dirs: Sequence[str | os.PathLike] = (),
) -> tuple[list[WorkUnit], BenchPreset]:
    """Validate a stand-alone evaluation (one checkpoint, task and condition) and plan its units; writes nothing.

    Raises ValueError (FileNotFoundError for a missing checkpoint) naming the bad argument: an unknown task,
    condition or method, no method, a method that does not fit the checkpoint's chunk size, the Euler steps
    or the latency, a corrupt checkpoint, or a task the checkpoint was not trained on (unless
    ``allow_task_mismatch``; a multi-task checkpoint always refuses one), or a gate method whose artifact
    is in neither ``gate_dirs`` nor ``RUN_DIR/gates`` (see :func:`dvac.execution.gate_store.resolve_gates`;
    the artifacts found are loaded into this process).
    """
    from .envs import EnvConfig, resolve_task

    task = resolve_task(task)
    EnvConfig(task=task, condition=condition, max_episode_steps=max_episode_steps)
    for method in methods:  # a misspelt method is refused before the checkpoint is read
        parse_method(method)
    if isinstance(gate_dirs, str | os.PathLike):
        raise ValueError(f"gate_dirs must be a sequence of directories, got gate_dirs={str(gate_dirs)!r}")
    gate_dirs = tuple(str(d) for d in gate_dirs)
    resolve_gates(methods, gate_dirs, run_dir)
    checkpoint = Path(checkpoint)
    document = check_checkpoint(checkpoint)
    horizon = int(document["policy_config"].get("chunk_size", 0))
    specs = check_methods(methods, chunk_size=horizon, num_steps=num_steps, latency_steps=latency_steps)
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
        gate_dirs=gate_dirs,
    )
    units = evaluation_units(preset, Path(run_dir), {(task, 0): checkpoint})
    return units, preset


def run_eval(
    run_dir: str | os.PathLike,
    checkpoint: str | os.PathLike,
    task: str,
    *,
    runner: Runner,
    redo: bool = False,
    progress: bool = True,
    **plan: Any,
) -> tuple[dict[str, Any], tuple[str, ...]]:
    """``dvac eval``: plan (every check first), then, holding the run's lock, refuse stale episodes, write the
    plan, evaluate, and write the summary. Returns the summary and the run's loading notes."""
    started = time.time()
    units, preset = plan_eval(run_dir, checkpoint, task, **plan)
    run_dir = Path(run_dir)
    check_kind(run_dir, "eval", way_out=_WAY_OUT)
    check_writable(run_dir)
    with lock_run_dir(run_dir):
        check_kind(run_dir, "eval", way_out=_WAY_OUT)
        prepare_units(units, redo=redo)
        _store_unit_gates(run_dir, units)
        write_run_manifest(run_dir, "eval", preset, units)
        evaluate_units(units, runner, progress=progress)
        write_run_manifest(run_dir, "eval", preset, units, wall_time_s=time.time() - started)
        return finish_run(run_dir, report=False)
