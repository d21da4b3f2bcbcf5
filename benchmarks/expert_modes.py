"""Multimodal experts: each mode's success and how far apart the modes' paths are (dvac.bench.envs.modes).

For every task with modes and every mode of K = 3 (left, right, above; K = 2 uses the first two):

* success: the mode's expert on ``--layouts`` training layouts (seeds 0, 1, ...) under the collection's
  DART noise (std 0.1, the default of ``dvac collect``), in the benchmark's 300-step episodes; the
  unchanged expert (K = 1) beside it;
* distinctness: noise-free rollouts of every mode on the same layouts; per layout and pair of modes the
  mean end-effector distance (metres) at matched steps over the union of the two choice windows, and
  the largest distance; reported as the mean over layouts (and its min over layouts).

Run (one core, about 2 minutes per task at 30 layouts)::

    PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/expert_modes.py --layouts 30 [--tasks push-v3 ...]
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np

from dvac.bench.data.collection import DEFAULT_ACTION_NOISE_STD, rollout_expert
from dvac.bench.envs import EnvConfig, expert_policy, make_env
from dvac.bench.envs.modes import MAX_MODES, MODE_TASKS, ModalExpert, mode_names


class _FixedMode(ModalExpert):
    """A :class:`ModalExpert` whose every episode takes one given mode (not the seed's)."""

    def __init__(self, task: str, mode: int) -> None:
        super().__init__(task, MAX_MODES)
        self._fixed = mode

    def begin_episode(self, layout_seed: int, mode: int | None = None) -> int:
        return super().begin_episode(layout_seed, self._fixed)


def measure(task: str, layouts: int) -> dict:
    env = make_env(EnvConfig(task, terminate_on_success=False), seed=0)
    seeds = range(layouts)
    out: dict = {"task": task, "layouts": layouts}
    plain = expert_policy(task)
    out["expert_success"] = float(np.mean([
        rollout_expert(env, plain, s, action_noise_std=DEFAULT_ACTION_NOISE_STD, steps_after_success=0).success
        for s in seeds]))
    paths: dict[int, list] = {}
    for mode, name in enumerate(mode_names(MAX_MODES)):
        expert = _FixedMode(task, mode)
        noisy = [rollout_expert(env, expert, s, action_noise_std=DEFAULT_ACTION_NOISE_STD, steps_after_success=0)
                 for s in seeds]
        clean = [rollout_expert(env, expert, s, action_noise_std=0.0, steps_after_success=0) for s in seeds]
        windows = [e.choice_window for e in clean if e.choice_window is not None]
        out[f"{name}_success"] = float(np.mean([e.success for e in noisy]))
        out[f"{name}_clean_success"] = float(np.mean([e.success for e in clean]))
        out[f"{name}_window_start_mean"] = float(np.mean([w[0] for w in windows])) if windows else None
        out[f"{name}_window_len_mean"] = float(np.mean([w[1] - w[0] for w in windows])) if windows else None
        paths[mode] = [(e.observations[:, :3], e.choice_window) for e in clean]
    for a, b in itertools.combinations(range(MAX_MODES), 2):
        means, peaks = [], []
        for (pa, wa), (pb, wb) in zip(paths[a], paths[b], strict=True):
            if wa is None or wb is None:
                continue
            start, stop = min(wa[0], wb[0]), min(max(wa[1], wb[1]), len(pa), len(pb))
            if stop <= start:
                continue
            d = np.linalg.norm(pa[start:stop] - pb[start:stop], axis=1)
            means.append(float(d.mean()))
            peaks.append(float(d.max()))
        names = mode_names(MAX_MODES)
        key = f"{names[a]}-{names[b]}"
        out[f"dist_{key}_mean_m"] = float(np.mean(means)) if means else None
        out[f"dist_{key}_min_over_layouts_m"] = float(np.min(means)) if means else None
        out[f"dist_{key}_peak_m"] = float(np.mean(peaks)) if peaks else None
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", type=int, default=30)
    parser.add_argument("--tasks", nargs="*", default=sorted(MODE_TASKS))
    args = parser.parse_args()
    for task in args.tasks:
        t0 = time.process_time()
        row = measure(task, args.layouts)
        row["cpu_s"] = round(time.process_time() - t0, 1)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
