"""Makespan of a benchmark run's jobs on N workers, with the stages one after the other or as one graph.

A simulation, not a run: nothing is trained or evaluated. The graph is the one ``dvac bench`` builds
(:func:`dvac.bench.pipeline.job_graph`: its training jobs and units, in its order), played on N simulated
workers by :func:`dvac.bench.runner.simulate`, so it follows the code's own scheduling rules:

* ``staged``: every unit waits for every training job (all training, then all evaluation: ``dvac bench``
  before the two ran in one pool, and still with a runner without ``run_graph``);
* ``graph``: a case's units wait only for its own training; a free worker takes a ready training job
  first, else the dearest ready unit (``dvac bench`` with a local pool of several workers).

Durations:

* ``RUN_DIR`` of a finished run with per-job timings (``run.json``'s ``job_s``, written when training and
  evaluation ran as one graph): each job's measured wall seconds (end - start). The two schedules are
  played with the same durations, so the difference is the schedule's alone; durations measured beside
  other work (a loaded machine) are what they were.
* ``--preset NAME --train-s T --eval-core-s E``: a model of a preset's schedule with no per-job
  measurements: every training job takes T seconds, and the units share E seconds of one-core work in
  proportion to :func:`~dvac.bench.pipeline.unit_cost` (a rough estimate of their relative CPU time, so
  the split between units is a model, not a measurement).

Run: ``python benchmarks/schedule_sim.py RUN_DIR [--workers 2]`` or ``python benchmarks/schedule_sim.py
--preset quick --train-s 660 --eval-core-s 1860 [--workers 2]``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path
from typing import Any

from dvac.bench.pipeline import evaluation_units, job_graph, training_jobs, unit_cost
from dvac.bench.presets import BenchPreset, get_preset
from dvac.bench.runner import Job, simulate


def preset_of_run(run_dir: Path) -> tuple[BenchPreset, dict[str, Any]]:
    """The run's preset (rebuilt from run.json's config) and run.json itself."""
    manifest = json.loads((run_dir / "run.json").read_text())
    config = {k: tuple(tuple(c) if isinstance(c, list) else c for c in v) if isinstance(v, list) else v
              for k, v in manifest["config"].items()}
    return BenchPreset(**config), manifest


def _graph(preset: BenchPreset, run_dir: Path, staged: bool):
    datasets = {task: run_dir / "data" / task for task in preset.tasks}
    with contextlib.redirect_stderr(io.StringIO()):  # its "training ..." lines: nothing is trained here
        jobs, checkpoints = training_jobs(preset, run_dir, datasets)
    units = evaluation_units(preset, run_dir, checkpoints)
    return job_graph(jobs, units, after_all_training=staged, check=False), units


def _is_training(job: Job) -> bool:
    return not hasattr(job.item, "seeds")


def makespans(preset: BenchPreset, run_dir: Path, workers: int, duration) -> dict[str, dict[str, float]]:
    """Per schedule: the makespan, when the last training ends, and the idle worker-seconds."""
    out = {}
    for name, staged in (("staged", True), ("graph", False)):
        graph, _ = _graph(preset, run_dir, staged)
        total = simulate(graph, workers, duration)
        busy = sum(job.end_s - job.start_s for job in graph.jobs)
        out[name] = {"makespan_s": total,
                     "train_end_s": max(j.end_s for j in graph.jobs if _is_training(j)),
                     "idle_worker_s": workers * total - busy}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", nargs="?", type=Path, help="a finished run with run.json's job_s")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--preset", help="model a preset instead of a run (needs --train-s and --eval-core-s)")
    parser.add_argument("--train-s", type=float, help="model: seconds of every training job")
    parser.add_argument("--eval-core-s", type=float, help="model: one-core seconds of all units together")
    args = parser.parse_args()
    if (args.run_dir is None) == (args.preset is None):
        sys.exit("give either RUN_DIR or --preset (with --train-s and --eval-core-s)")
    if args.preset is not None:
        if args.train_s is None or args.eval_core_s is None:
            sys.exit("--preset needs --train-s and --eval-core-s")
        preset, run_dir = get_preset(args.preset), Path("model")
        _, units = _graph(preset, run_dir, False)
        scale = args.eval_core_s / sum(unit_cost(u) for u in units)

        def duration(job: Job) -> float:
            return args.train_s if _is_training(job) else unit_cost(job.item) * scale

        source = (f"model of preset {preset.name!r}: {len(preset.tasks)} training job(s) x {args.train_s:g} s, "
                  f"{len(units)} units sharing {args.eval_core_s:g} core-s by unit_cost")
    else:
        preset, manifest = preset_of_run(args.run_dir)
        run_dir = args.run_dir
        if "job_s" not in manifest:
            sys.exit(f"{run_dir / 'run.json'} has no job_s (per-job timings): it was not run as one graph")
        measured = {t["name"]: t["end_s"] - t["start_s"] for t in manifest["job_s"]}

        def duration(job: Job) -> float:
            if job.name not in measured:
                sys.exit(f"{run_dir / 'run.json'}: job_s has no timing of job {job.name!r}")
            return measured[job.name]

        train = [measured[t["name"]] for t in manifest["job_s"] if t["kind"] == "train"]
        evals = [measured[t["name"]] for t in manifest["job_s"] if t["kind"] == "eval"]
        ran = max(t["end_s"] for t in manifest["job_s"])
        source = (f"measured durations of {run_dir}: {len(train)} training job(s) "
                  f"({', '.join(f'{s:.1f}' for s in train)} s), {len(evals)} units ({sum(evals):.1f} s "
                  f"together); the run's own graph makespan {ran:.1f} s")
    print(f"simulation on {args.workers} worker(s), {source}")
    result = makespans(preset, run_dir, args.workers, duration)
    for name, row in result.items():
        print(f"  {name:7s}: makespan {row['makespan_s']:8.1f} s, last training ends {row['train_end_s']:8.1f} s, "
              f"idle {row['idle_worker_s']:8.1f} worker-s")
    before, after = result["staged"]["makespan_s"], result["graph"]["makespan_s"]
    print(f"  graph / staged: {after / before:.3f} ({before - after:+.1f} s)")


if __name__ == "__main__":
    main()
