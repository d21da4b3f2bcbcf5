"""Rollout throughput: one env at a time, 8 batched in-process, 8 batched with worker processes, vs the bound.

Every side runs the real evaluation loop (:func:`dvac.bench.evaluate.run_unit`) on the same layout seeds
with the benchmark's policy architecture (random weights: throughput does not depend on skill), side by
side in one run (sides interleaved over ``--rounds`` rounds; the best round of each is reported):

* ``one at a time``: ``num_envs=1``;
* ``batched xB``: ``num_envs=B`` in one process (:class:`~dvac.bench.envs.SeededEnvBatch`);
* ``batched xB, W env workers``: ``num_envs=B``, environments stepped in W processes
  (:class:`~dvac.bench.envs.process_batch.ProcessEnvBatch`, ``EvalConfig.env_workers=W``).

Then one more in-process batched rollout is profiled (exclusive time per component, per env step):
physics (MuJoCo), phase labelling, MetaWorld's step around the physics (observation, reward,
wrappers), resets, policy, executor bookkeeping, and the rest of the loop (noise, records, I/O).
The bound is the total single-core work per step divided over the cores: cores x the in-process
batched throughput. Target: the worker-process side at >= 70 % of it.

Run: ``python benchmarks/rollout_throughput.py [--episodes 8] [--steps 150] [--rounds 2] [--env-workers 2]``.
Timings on a shared machine are contaminated: compare sides of one run only.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from dvac.bench.envs import evaluation_seeds
from dvac.bench.evaluate import WorkUnit, run_unit
from dvac.bench.policy import FlowPolicy, PolicyConfig, save_checkpoint
from dvac.records import read_jsonl
from dvac.rundir import UnitKey, episodes_path


def _run(ckpt: Path, run_dir: Path, args: argparse.Namespace, num_envs: int, env_workers: int,
         prof: _Profiler | None = None) -> dict[str, float]:
    """One side: the rollout's wall time (environment and model set-up excluded) and its counts."""
    import dvac.bench.policy as policy_pkg
    from dvac.bench.envs import process_batch

    unit = WorkUnit(run_dir=str(run_dir), checkpoint=str(ckpt), task=args.task, condition="clean",
                    method=args.method, seeds=tuple(evaluation_seeds(args.episodes)),
                    env={"max_episode_steps": args.steps, "terminate_on_success": False},
                    eval={"num_envs": num_envs, "torch_threads": args.threads, "env_workers": env_workers})
    prof = prof or _Profiler()
    prof.wrap(process_batch, "make_env_batch", "setup", absorb=True)
    prof.wrap(policy_pkg, "load_checkpoint", "setup", absorb=True)
    t0 = time.perf_counter()
    try:
        run_unit(unit)
    finally:
        prof.restore()
    wall = time.perf_counter() - t0 - prof.total["setup"]
    task = args.task if args.task.endswith("-v3") else args.task + "-v3"
    recs = read_jsonl(episodes_path(run_dir, UnitKey(task, "clean", args.method)))
    return {"wall": wall, "setup": prof.total["setup"], "steps": sum(r["steps"] for r in recs),
            "policy": sum(r["inference_time_s"] for r in recs), "calls": sum(r["policy_calls"] for r in recs)}


def _timed_unit(job: tuple[Path, Path, argparse.Namespace, int]) -> dict[str, float]:
    """In a worker process: one in-process batched side, with its rollout's start and end (wall clock)."""
    ckpt, run_dir, args, num_envs = job
    torch.set_num_threads(args.threads)
    start = time.time()
    out = _run(ckpt, run_dir, args, num_envs, 0)
    end = time.time()
    return {**out, "start": start + out["setup"], "end": end}  # set-up comes first in run_unit


class _Profiler:
    """Exclusive wall time per category: a wrapped call's time counts for its category, minus nested ones.

    An ``absorb`` category (set-up) takes its whole inclusive time: nothing inside it counts elsewhere.
    ``clock``: wall time by default; ``time.process_time`` measures this process's CPU time instead (what a
    loaded machine leaves comparable).
    """

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self.clock = clock
        self.total: dict[str, float] = defaultdict(float)
        self._stack: list[list[float]] = []  # per active call: [time spent in nested wrapped calls]
        self._absorbing = 0
        self._undo: list[Callable[[], None]] = []

    def wrap(self, owner: Any, name: str, category: str, *, absorb: bool = False) -> None:
        original = getattr(owner, name)
        stack, total, clock = self._stack, self.total, self.clock

        def timed(*a: Any, **k: Any) -> Any:
            if self._absorbing:  # inside an absorbing call: it takes the whole time
                return original(*a, **k)
            self._absorbing += absorb
            stack.append([0.0])
            t0 = clock()
            try:
                return original(*a, **k)
            finally:
                elapsed = clock() - t0
                nested = stack.pop()[0]
                self._absorbing -= absorb
                total[category] += elapsed if absorb else elapsed - nested
                if stack:
                    stack[-1][0] += elapsed

        setattr(owner, name, timed)
        self._undo.append(lambda: setattr(owner, name, original))

    def restore(self) -> None:
        for undo in reversed(self._undo):
            undo()
        self._undo.clear()


def _profile(ckpt: Path, run_dir: Path, args: argparse.Namespace) -> tuple[dict[str, float], dict[str, float]]:
    import mujoco

    from dvac.bench.envs.metaworld_env import MetaWorldEnv
    from dvac.bench.phases import PhaseLabeler
    from dvac.bench.policy import FlowChunkPolicy
    from dvac.execution.base import ChunkExecutor

    prof = _Profiler()
    for fn in ("mj_step", "mj_forward", "mj_rnePostConstraint"):
        prof.wrap(mujoco, fn, "physics (MuJoCo)")
    for fn in ("observe_substep", "label", "reset"):
        prof.wrap(PhaseLabeler, fn, "phase labelling")
    prof.wrap(MetaWorldEnv, "step", "MetaWorld step around physics (observation, reward)")
    prof.wrap(MetaWorldEnv, "reset", "episode resets (MetaWorld, around physics)")
    prof.wrap(FlowChunkPolicy, "predict_chunk", "policy")
    prof.wrap(ChunkExecutor, "act", "executor bookkeeping")
    out = _run(ckpt, run_dir, args, args.episodes, 0, prof)
    return out, {k: v for k, v in prof.total.items() if k != "setup"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=8, help="episodes per side = B, the batch (default 8)")
    parser.add_argument("--steps", type=int, default=150, help="steps per episode (default 150)")
    parser.add_argument("--method", default="fixed-4", help="execution strategy (default fixed-4)")
    parser.add_argument("--task", default="peg-insert-side", help="MetaWorld task (default peg-insert-side)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as evaluation workers use)")
    parser.add_argument("--env-workers", type=int, default=os.cpu_count() or 2,
                        help="environment worker processes of the process-batched side (default: the cores)")
    parser.add_argument("--cores", type=int, default=os.cpu_count() or 2, help="cores the bound divides over")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds; the best of each side counts")
    parser.add_argument("--units", type=int, default=os.cpu_count() or 2,
                        help="last side: this many whole units (B envs each) in parallel processes (1: skip)")
    args = parser.parse_args()
    torch.manual_seed(0)
    config = PolicyConfig(obs_dim=39, action_dim=4)  # the benchmark's default architecture
    b = args.episodes
    sides = [("one at a time", 1, 0), (f"batched x{b}", b, 0), (f"batched x{b}, {args.env_workers} env workers", b,
                                                                 args.env_workers)]
    best: dict[str, dict[str, float]] = {}
    parallel_label = f"{args.units} units x batched x{b} in parallel"
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = save_checkpoint(FlowPolicy(config), config, Path(tmp) / "policy")
        for r in range(args.rounds):
            for label, num_envs, workers in sides:
                out = _run(ckpt, Path(tmp) / f"r{r}-{num_envs}-{workers}", args, num_envs, workers)
                if label not in best or out["wall"] < best[label]["wall"]:
                    best[label] = out
            if args.units > 1:  # whole units in parallel processes, each batching B in-process
                from dvac.bench.runner import LocalProcessRunner

                jobs = [(ckpt, Path(tmp) / f"r{r}-units-{u}", args, b) for u in range(args.units)]
                outs = [o for _, o in LocalProcessRunner(args.units).run(_timed_unit, jobs)]
                wall = max(o["end"] for o in outs) - min(o["start"] for o in outs)
                out = {"wall": wall, "setup": float("nan"), "steps": sum(o["steps"] for o in outs),
                       "policy": sum(o["policy"] for o in outs), "calls": sum(o["calls"] for o in outs)}
                label = parallel_label
                if label not in best or out["wall"] < best[label]["wall"]:
                    best[label] = out
        prof_out, parts = _profile(ckpt, Path(tmp) / "profile", args)

    print(f"task {args.task}, method {args.method}, {b} episodes x {args.steps} steps per side, "
          f"torch threads {args.threads}, best of {args.rounds} interleaved rounds")
    rate = {}
    for label, _, _ in sides:
        o = best[label]
        rate[label] = o["steps"] / o["wall"]
        print(f"  {label:32s}: {o['steps']} env steps in {o['wall']:6.2f} s = {rate[label]:7.1f} steps/s "
              f"(policy {o['policy']:5.2f} s over {o['calls']} chunk calls; set-up {o['setup']:.2f} s excluded)")

    steps, wall = prof_out["steps"], prof_out["wall"]
    parts["rest of the loop (noise, records, I/O)"] = wall - sum(parts.values())
    print(f"per-step breakdown, in-process batched x{b} (profiled run: {steps} steps in {wall:.2f} s; "
          "timers add a little)")
    for name, seconds in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"  {name:52s} {1e6 * seconds / steps:8.1f} us/step  {100 * seconds / wall:5.1f} %")
    if parallel_label in best:
        o = best[parallel_label]
        rate[parallel_label] = o["steps"] / o["wall"]
        print(f"  {parallel_label:32s}: {o['steps']} env steps in {o['wall']:6.2f} s = {rate[parallel_label]:7.1f} "
              f"steps/s (from the first rollout's start to the last one's end; set-up excluded)")
    single = rate[sides[1][0]]
    bound = args.cores * single
    par = rate[sides[2][0]]
    print(f"bound = {args.cores} cores x {single:.1f} steps/s of single-core work = {bound:.1f} steps/s")
    print(f"batched x{b} in-process / one at a time: {single / rate[sides[0][0]]:.2f}x")
    print(f"process-batched (env workers) / in-process batched: {par / single:.2f}x = {100 * par / bound:.0f} % "
          "of the bound   (target >= 70 %)")
    if parallel_label in best:
        print(f"{parallel_label}: {100 * rate[parallel_label] / bound:.0f} % of the bound")
    env_share = sum(v for k, v in parts.items() if k.startswith(("physics", "MetaWorld", "phase", "episode")))
    print(f"environment share of the single-core work: {100 * env_share / wall:.0f} %: stepping environments in "
          f"{args.env_workers} processes can at best reach "
          f"{100 / (args.cores * (1 - env_share / wall + env_share / wall / args.env_workers)):.0f} % of the bound "
          "(the policy and the loop stay serial in the unit's process)")


if __name__ == "__main__":
    main()
