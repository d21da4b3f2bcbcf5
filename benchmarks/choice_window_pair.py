"""A multimodal run beside its unimodal control: success, calls, frontier and null gaps, the choice window and mode
switches per method.

Both runs must have the same tasks, methods and evaluation layouts (``dvac bench --preset multimodal`` and
``--preset multimodal-control`` with the same overrides). The choice windows and mode templates are the
multimodal run's (its K; rolled out once and cached in its ``choice_window/``) and apply to the control's
episodes on the same layouts, so the control's V is read at the same steps.

    PYTHONPATH=src python benchmarks/choice_window_pair.py runs/multimodal runs/multimodal-control
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from dvac.bench.analysis import load_run, summarize
from dvac.bench.analysis.choice_window import (
    cached_templates,
    choice_window_summary,
    run_num_modes,
    step_matched_contrast,
)


def _per_method(summary, task):
    """Per method of ``task``: episodes, success, calls, and the frontier and null gaps with their CIs."""
    keep = ("episodes", "success_rate", "replans_mean", "exec_len_mean", "frontier_gap", "frontier_gap_ci95",
            "null_gap", "null_gap_ci95")
    return {r["method"]: {k: r.get(k) for k in keep} for r in summary["rows"] if r["task"] == task}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("multimodal")
    parser.add_argument("control")
    parser.add_argument("--resamples", type=int, default=2000)
    args = parser.parse_args()
    run_a, run_b = load_run(args.multimodal), load_run(args.control)
    num_modes = run_num_modes(run_a)
    if num_modes < 2:
        raise SystemExit(f"{args.multimodal} was not trained on multimodal demonstrations (demo_modes=1)")
    max_steps = int(run_a.config.get("max_episode_steps", 300))
    out = {"num_modes": num_modes, "tasks": []}
    summaries = {"multimodal": summarize(run_a, resamples=args.resamples),
                 "control": summarize(run_b, resamples=args.resamples)}
    for task in run_a.tasks:
        eps_a = [e for k in run_a.units if k.task == task for e in run_a.episodes[k]]
        eps_b = [e for k in run_b.units if k.task == task for e in run_b.episodes[k]]
        seeds = sorted({int(e.seed) for e in eps_a})
        templates = cached_templates(run_a.run_dir, task, seeds, num_modes, max_steps)
        windows = {s: t.window for s, t in templates.items()}
        control = dataclasses.replace(run_b, config={**run_b.config, "demo_modes": num_modes})
        out["tasks"].append({
            "task": task,
            "outcomes": {side: _per_method(summary, task) for side, summary in summaries.items()},
            "window_multimodal": choice_window_summary(run_a, templates={task: templates},
                                                       resamples=args.resamples)["cases"],
            "window_control": choice_window_summary(control, templates={task: templates},
                                                    resamples=args.resamples)["cases"],
            "step_matched": step_matched_contrast(eps_a, eps_b, windows, resamples=args.resamples),
        })
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
