"""Where ``make bench``'s evaluation spends its CPU: the shares per stage of the rollout, per method, side by side.

Runs one real evaluation unit (:func:`dvac.bench.evaluate.run_unit`) per method of a preset (default: quick's 20)
on one case, from a given checkpoint (a trained one: how long episodes run and how often a method replans
depend on the policy), and attributes this process's CPU time (``time.process_time``, so that other jobs on a
loaded machine do not count) to the stages below, each exclusive of the stages nested in it:

* ``setup``: loading the checkpoint, building the unit's environments (and an oracle's look-ahead envs);
* ``policy``: :meth:`FlowChunkPolicy.predict_chunk` (the network, noise, the variance capture);
* ``mw step``: MetaWorld's step around the physics (observation, reward, the wrapper);
* ``physics``: MuJoCo (``mj_step``, ``mj_forward``, ``mj_rnePostConstraint``);
* ``phases``: phase labelling (:class:`~dvac.bench.phases.PhaseLabeler`, every substep);
* ``resets``: episode resets;
* ``snapshot``: the oracle's simulator snapshots (capture and restore);
* ``look-ahead``: the oracle's look-ahead loop itself (bookkeeping around its envs and policy);
* ``executor``: the executor's own bookkeeping (:meth:`ChunkExecutor.act` minus the policy);
* ``rest``: everything else in the unit (noise, records, the loop).

Then the per-stage totals over all methods, which is the evaluation stage of ``make bench`` in miniature
(the preset's seeds, batched as the preset batches them, on fewer seeds and steps). Run, e.g.::

    python benchmarks/bench_profile.py --checkpoint runs/quick/checkpoints/peg-insert-side-v3-s0 \\
        --task peg-insert-side --episodes 8 --steps 150

Shares and the CPU seconds of one run compare across methods; absolute seconds vary with the machine.

``--ab`` runs every method twice, side by side (A then B, per method): A with every policy pass on the full
8-row block (as before :attr:`~dvac.bench.policy.FlowChunkPolicy.compute_block`), B as the code runs now,
and prints both CPU times and B / A per method and in all; the two sides' episodes must be identical (it
checks every record, wall-clock fields aside) or the script stops.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rollout_throughput import _Profiler  # noqa: E402

STAGES = ("setup", "policy", "mw step", "physics", "phases", "resets", "snapshot", "look-ahead", "executor", "rest")


def _wrap_stages(prof: _Profiler) -> None:
    import mujoco

    import dvac.bench.policy as policy_pkg
    from dvac.bench.envs import process_batch
    from dvac.bench.envs.metaworld_env import MetaWorldEnv
    from dvac.bench.phases import PhaseLabeler
    from dvac.bench.policy import FlowChunkPolicy
    from dvac.execution.base import ChunkExecutor
    from dvac.execution.oracle import HindsightOracle

    prof.wrap(process_batch, "make_env_batch", "setup", absorb=True)
    prof.wrap(policy_pkg, "load_checkpoint", "setup", absorb=True)
    prof.wrap(MetaWorldEnv, "__init__", "setup", absorb=True)
    for fn in ("mj_step", "mj_forward", "mj_rnePostConstraint"):
        prof.wrap(mujoco, fn, "physics")
    for fn in ("observe_substep", "label", "reset"):
        prof.wrap(PhaseLabeler, fn, "phases")
    prof.wrap(MetaWorldEnv, "step", "mw step")
    prof.wrap(MetaWorldEnv, "reset", "resets")
    prof.wrap(MetaWorldEnv, "get_state", "snapshot")
    prof.wrap(MetaWorldEnv, "set_state", "snapshot")
    prof.wrap(FlowChunkPolicy, "predict_chunk", "policy")
    prof.wrap(HindsightOracle, "_lookahead", "look-ahead")
    prof.wrap(ChunkExecutor, "act", "executor")


def _full_blocks(on: bool) -> Any:
    """Patch (on) or restore FlowChunkPolicy.compute_block to the full block (the A side of --ab)."""
    from dvac.bench.policy import FlowChunkPolicy

    if not hasattr(_full_blocks, "original"):
        _full_blocks.original = FlowChunkPolicy.compute_block
    FlowChunkPolicy.compute_block = property(lambda self: self.batch_block) if on else _full_blocks.original


def profile_method(args: argparse.Namespace, method: str, run_dir: Path) -> dict[str, Any]:
    """One unit of ``method``: CPU seconds per stage, its total, and the unit's recorded counts."""
    from dvac.bench.envs import evaluation_seeds
    from dvac.bench.evaluate import WorkUnit, run_unit
    from dvac.records import read_jsonl

    unit = WorkUnit(run_dir=str(run_dir), checkpoint=str(args.checkpoint), task=args.task,
                    condition=args.condition, method=method, seeds=tuple(evaluation_seeds(args.episodes)),
                    env={"max_episode_steps": args.steps}, eval={"num_envs": args.num_envs})
    prof = _Profiler(clock=time.process_time)
    _wrap_stages(prof)
    t0 = time.process_time()
    try:
        run_unit(unit)
    finally:
        prof.restore()
    total = time.process_time() - t0
    stages = defaultdict(float, prof.total)
    stages["rest"] = total - sum(v for k, v in stages.items() if k != "rest")
    recs = read_jsonl(unit.path)
    wall = {"inference_time_s", "sim_time_s"}
    lines = [{k: v for k, v in r.items() if k not in wall} for r in recs]
    return {"total": total, "stages": dict(stages), "episodes": len(recs), "steps": sum(r["steps"] for r in recs),
            "calls": sum(r["policy_calls"] for r in recs), "nfe": sum(r["nfe"] for r in recs), "lines": lines}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="a trained checkpoint directory")
    parser.add_argument("--task", default="peg-insert-side")
    parser.add_argument("--condition", default="clean")
    parser.add_argument("--preset", default="quick", help="whose methods to profile (default quick)")
    parser.add_argument("--methods", nargs="*", default=None, help="these methods instead of the preset's")
    parser.add_argument("--episodes", type=int, default=8, help="layout seeds per method (default 8)")
    parser.add_argument("--steps", type=int, default=150, help="episode step limit (default 150)")
    parser.add_argument("--num-envs", type=int, default=8, help="environments per unit (default 8, the preset's)")
    parser.add_argument("--ab", action="store_true", help="A: full 8-row passes, B: compute blocks (see above)")
    args = parser.parse_args()
    import torch

    from dvac.bench.presets import get_preset

    torch.set_num_threads(1)
    methods = args.methods or list(get_preset(args.preset).methods)
    print(f"{args.task} {args.condition}, {args.episodes} seeds x <= {args.steps} steps per method, "
          f"{args.num_envs} envs per unit; CPU seconds of this process (time.process_time)")
    header = f"{'method':22s} {'CPU s':>7s} {'steps':>6s} {'ms/step':>7s} {'calls':>6s} " + " ".join(
        f"{s:>10s}" for s in STAGES)
    print(header)
    sums: dict[str, float] = defaultdict(float)
    ab = defaultdict(float)
    with tempfile.TemporaryDirectory() as tmp:
        for method in methods:
            if args.ab:
                _full_blocks(True)
                try:
                    base = profile_method(args, method, Path(tmp) / f"A-{method}")
                finally:
                    _full_blocks(False)
            out = profile_method(args, method, Path(tmp) / method)
            if args.ab:
                if base["lines"] != out["lines"]:
                    sys.exit(f"{method}: the episodes of A (8-row passes) and B differ")
                ab["A"] += base["total"]
                ab["B"] += out["total"]
                ab["A policy"] += base["stages"].get("policy", 0.0)
                ab["B policy"] += out["stages"].get("policy", 0.0)
                print(f"{'  A: 8-row passes':22s} {base['total']:7.2f} CPU s, policy {base['stages'].get('policy', 0):6.2f}; "
                      f"B: {out['total']:7.2f}, policy {out['stages'].get('policy', 0):6.2f}; B / A "
                      f"{out['total'] / base['total']:.3f} (policy {out['stages'].get('policy', 0) / max(base['stages'].get('policy', 0), 1e-9):.3f}); "
                      "episodes identical")
            total = out["total"]
            shares = " ".join(f"{100 * out['stages'].get(s, 0.0) / total:9.1f}%" for s in STAGES)
            print(f"{method:22s} {total:7.2f} {out['steps']:6d} {1000 * total / max(out['steps'], 1):7.2f} "
                  f"{out['calls']:6d} {shares}", flush=True)
            sums["total"] += total
            for s in STAGES:
                sums[s] += out["stages"].get(s, 0.0)
    shares = " ".join(f"{100 * sums[s] / sums['total']:9.1f}%" for s in STAGES)
    print(f"{'all methods':22s} {sums['total']:7.2f} {'':6s} {'':7s} {'':6s} {shares}")
    if args.ab:
        print(f"A (8-row passes) {ab['A']:.2f} CPU s (policy {ab['A policy']:.2f}), B {ab['B']:.2f} (policy "
              f"{ab['B policy']:.2f}): B / A {ab['B'] / ab['A']:.3f} (policy {ab['B policy'] / ab['A policy']:.3f})")


if __name__ == "__main__":
    main()
