"""A reduced pilot of issue 18's pipeline on one task: demonstrations -> policy -> oracle-labelled decisions on
training layouts -> signal map -> fitted gate -> the gate beside fixed horizons and DVAC on evaluation layouts.

A pilot, not the measurement: one task, a short training, few episodes (say so wherever its numbers go).

    PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/gate_pilot.py --out /tmp/gate/pilot \
        --task push-v3 --train-steps 1000 --label-episodes 12 --eval-episodes 12 --max-steps 150
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--condition", default="clean")
    parser.add_argument("--demos", type=int, default=40)
    parser.add_argument("--train-steps", type=int, default=1000)
    parser.add_argument("--label-episodes", type=int, default=12)
    parser.add_argument("--eval-episodes", type=int, default=12)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--costs", type=float, nargs="+", default=[0.3, 0.5, 0.7])
    parser.add_argument("--methods", nargs="+", default=["fixed-1", "fixed-2", "fixed-4", "fixed-8", "fixed-16",
                                                         "dvac-alpha2", "random-1-16", "random-2-8"])
    args = parser.parse_args()

    from dvac.bench.analysis import analyze, load_run
    from dvac.bench.analysis.summary import summarize
    from dvac.bench.envs import evaluation_seeds
    from dvac.bench.evaluate import WorkUnit, run_unit
    from dvac.bench.gate_fit import write_gates
    from dvac.bench.labelling import label_units, run_labelling
    from dvac.bench.pipeline import run_versions
    from dvac.cli import main as dvac
    from dvac.execution.gate import register_gate
    from dvac.records import atomic_write_json
    from dvac.rundir import PlannedUnit, write_plan

    out = args.out
    times: dict[str, float] = {}

    def stage(name: str, t0: float) -> None:
        times[name] = time.process_time() - t0
        print(f"[pilot] {name}: {times[name]:.1f} s CPU", flush=True)

    t0 = time.process_time()
    data, ckpt = out / "data", out / "ckpt"
    assert dvac(["collect", args.task, "--episodes", str(args.demos), "--out", str(data)]) == 0
    stage("collect", t0)
    t0 = time.process_time()
    assert dvac(["train", str(data), "--out", str(ckpt), "--steps", str(args.train_steps)]) == 0
    stage("train", t0)

    t0 = time.process_time()
    env = {"max_episode_steps": args.max_steps}
    units = label_units(out / "label", ckpt, [args.task], condition=args.condition, episodes=args.label_episodes,
                        env=env, eval_config={"num_envs": 4})
    run_labelling(units)
    stage("label", t0)
    t0 = time.process_time()
    signal = analyze(out / "label")["signal_map"]
    atomic_write_json(out / "signal_map.json", signal)
    stage("signal map", t0)

    t0 = time.process_time()
    gate_path = write_gates(out / "label", out / "gates")[0]
    gate = register_gate(gate_path)
    stage("fit", t0)

    t0 = time.process_time()
    methods = [*args.methods, *(gate.method_name(c) for c in args.costs)]
    seeds = tuple(evaluation_seeds(args.eval_episodes))
    eval_dir = out / "eval"
    eval_units = [WorkUnit(run_dir=str(eval_dir), checkpoint=str(ckpt), task=args.task, condition=args.condition,
                           method=m, seeds=seeds, env=env, eval={"num_envs": 4}) for m in methods]
    write_plan(eval_dir, kind="eval", preset="gate-pilot", config={"methods": methods}, versions=run_versions(),
               units=[PlannedUnit(u.unit_key, seeds) for u in eval_units], control_period_s=0.0125)
    for unit in eval_units:
        run_unit(unit)
    stage("evaluate", t0)
    summary = summarize(load_run(eval_dir), resamples=1000)
    atomic_write_json(out / "summary.json", summary)
    rows = [{k: r.get(k) for k in ("method", "success_rate", "replans_mean", "frontier_gap", "frontier_gap_ci95",
                                    "frontier_gap_xfit", "frontier_gap_xfit_ci95", "null_gap", "null_gap_ci95")}
            for r in summary["rows"]]
    pooled = signal["pooled"]
    report = {"times_cpu_s": times, "signal_pooled": {k: pooled[k] for k in pooled if k != "auc"},
              "auc": pooled["auc"], "gate": str(gate_path), "rows": rows,
              "calibration": summary["frontier"]["calibration"]}
    atomic_write_json(out / "pilot.json", report)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
