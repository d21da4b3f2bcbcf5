"""End-to-end wall time of ``dvac bench``, side by side: quiet vs one busy background process, and 1 vs N workers.

Each side runs the real command line (``dvac bench --preset P ...``) from scratch in its own temporary run
directory (data, training, evaluation, report) and reads the per-stage wall times the run writes to
``run.json`` (``stage_s``). Sides:

* ``--load``: the same run quiet, then with one busy background process (a Python busy loop, as a
  competing job would be); prints the loaded/quiet ratio per stage (target for ``make bench``: <= 1.5x,
  which is the fair share of 2 cores among 3 runnable processes);
* ``--workers 1 2``: the same run with each worker count (``--runner ray`` for Ray tasks); prints the
  speed-up per stage, from which a user with more cores can extrapolate (evaluation units and training
  jobs are independent, so the evaluation stage scales with min(workers, units) until memory or the
  policy's own threads bind).

A reduced run keeps a preset's structure (cases, methods, seeds, multi-task) on smaller budgets:
``--episodes``, ``--demos``, ``--train-steps`` and ``--tasks`` are passed to ``dvac bench``.

Run, e.g.::

    python benchmarks/bench_wall.py --preset quick --episodes 4 --demos 10 --train-steps 300 --load
    python benchmarks/bench_wall.py --preset full --tasks reach push --episodes 4 --demos 10 \\
        --train-steps 300 --runner ray --workers 1 2

The machine must otherwise be quiet: every number here is a wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGES = ("data", "train", "eval")


def _busy_loop() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def run_side(args: argparse.Namespace, workers: int, loaded: bool, tmp: Path) -> dict[str, float]:
    """One ``dvac bench`` from scratch; its total wall time and the stage times of its run.json."""
    run_dir = tmp / f"w{workers}-{'loaded' if loaded else 'quiet'}"
    cmd = [sys.executable, "-m", "dvac.cli", "bench", "--preset", args.preset, "--run-dir", str(run_dir),
           "--workers", str(workers), "--runner", args.runner, "--no-progress"]
    for flag, value in (("--episodes", args.episodes), ("--demos", args.demos), ("--train-steps", args.train_steps)):
        if value is not None:
            cmd += [flag, str(value)]
    if args.tasks:
        cmd += ["--tasks", *args.tasks]
    hog = _busy_loop() if loaded else None
    try:
        t0 = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    if done.returncode != 0:
        sys.exit(f"dvac bench failed (rc {done.returncode}):\n{done.stderr[-3000:]}")
    manifest = json.loads((run_dir / "run.json").read_text())
    stages = manifest["stage_s"]
    episodes = sum(len(u["seeds"]) for u in manifest["expected_units"])
    return {"total": wall, **{s: float(stages[s]) for s in STAGES}, "episodes": episodes,
            "units": len(manifest["expected_units"])}


def _line(label: str, side: dict[str, float]) -> str:
    parts = ", ".join(f"{s} {side[s]:7.1f} s" for s in STAGES)
    return f"  {label:28s}: total {side['total']:7.1f} s ({parts}; {side['units']} units, {side['episodes']} episodes)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--tasks", nargs="*", default=None)
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--demos", type=int, default=None)
    parser.add_argument("--train-steps", type=int, default=None)
    parser.add_argument("--runner", default="local", choices=("local", "ray"))
    parser.add_argument("--workers", type=int, nargs="+", default=[2], help="worker counts to compare")
    parser.add_argument("--load", action="store_true", help="also run each worker count with a busy process")
    args = parser.parse_args()
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    print(f"dvac bench --preset {args.preset} (tasks {args.tasks or 'preset'}, episodes {args.episodes or 'preset'}, "
          f"demos {args.demos or 'preset'}, train steps {args.train_steps or 'preset'}), runner {args.runner}, "
          f"{os.cpu_count()} cores; each side from scratch")
    results: dict[tuple[int, bool], dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in args.workers:
            for loaded in (False, True) if args.load else (False,):
                side = run_side(args, workers, loaded, Path(tmp))
                results[(workers, loaded)] = side
                label = f"{workers} worker(s), {'1 busy process' if loaded else 'quiet'}"
                print(_line(label, side), flush=True)
    for workers in args.workers:
        if (workers, True) in results:
            q, ld = results[(workers, False)], results[(workers, True)]
            ratios = ", ".join(f"{s} {ld[s] / q[s]:.2f}x" for s in STAGES if q[s] > 0)
            print(f"loaded / quiet, {workers} worker(s): total {ld['total'] / q['total']:.2f}x ({ratios})"
                  "   (target <= 1.5x)")
    base = args.workers[0]
    for workers in args.workers[1:]:
        a, b = results[(base, False)], results[(workers, False)]
        speedups = ", ".join(f"{s} {a[s] / b[s]:.2f}x" for s in STAGES if b[s] > 0)
        print(f"speed-up {base} -> {workers} workers: total {a['total'] / b['total']:.2f}x ({speedups})")


if __name__ == "__main__":
    main()
