"""Test fixture: a fake but internally consistent benchmark run directory, written like the evaluation's.

Episodes go through the evaluation's own writer (:func:`dvac.records.episode_record`,
:func:`dvac.records.trace_entry`, :func:`dvac.records.write_episodes`), so what the analysis reads here
is what it reads from a real run. Import it as ``from bench.synthetic import write_synthetic_run`` (the
way ``tests/integrations`` imports ``integrations._replicas``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dvac import DVAC
from dvac._validate import require_int
from dvac.bench.analysis import ReplaySettings
from dvac.records import atomic_write_json, episode_record, trace_entry, write_episodes
from dvac.rundir import EPISODES_DIR, FORMAT_VERSION, UnitKey, episodes_path

__all__ = ["DEFAULT_SYNTHETIC_METHODS", "PEER_SYNTHETIC_METHODS", "write_synthetic_run"]

DEFAULT_SYNTHETIC_METHODS: dict[str, dict[str, Any]] = {
    "fixed-1": {"kind": "fixed", "n": 1},
    "fixed-2": {"kind": "fixed", "n": 2},
    "fixed-4": {"kind": "fixed", "n": 4},
    "fixed-8": {"kind": "fixed", "n": 8},
    "fixed-16": {"kind": "fixed", "n": 16},
    "dvac-alpha1": {"kind": "dvac", "alpha": 1.0, "tau": None, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    "dvac-alpha2": {"kind": "dvac", "alpha": 2.0, "tau": None, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    "dvac-alpha3": {"kind": "dvac", "alpha": 3.0, "tau": None, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    "dvac-tau0.003": {"kind": "dvac", "alpha": None, "tau": 0.003, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    "dvac-tau0.01": {"kind": "dvac", "alpha": None, "tau": 0.01, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
}
"""A quick-preset-like method list: 5 fixed horizons and 5 DVAC settings."""

PEER_SYNTHETIC_METHODS: dict[str, dict[str, Any]] = {
    "random-1-4": {"kind": "random", "n_min": 1, "n_max": 4},
    "random-2-8": {"kind": "random", "n_min": 2, "n_max": 8},
    "random-6-16": {"kind": "random", "n_min": 6, "n_max": 16},
    "oracle-phase": {"kind": "oracle-phase", "short": 1, "long": 16},
}
"""Peer kinds the fixture also executes: ``random`` (N_exec uniform in [n_min, n_max], seeded per episode and
method) and a phase oracle (``short`` actions per call while OPERATING, ``long`` while MOVING: it knows the
label the synthetic success model rewards, so it has headroom over every fixed horizon)."""


def _synthetic_phases(rng: np.random.Generator, max_steps: int) -> np.ndarray:
    """int8 (max_steps,): MOVING with 1-3 OPERATING segments of 8-30 steps (approach, grasp, place...)."""
    labels = np.zeros(max_steps, dtype=np.int8)
    for _ in range(int(rng.integers(1, 4))):
        length = int(rng.integers(8, 31))
        start = int(rng.integers(5, max(6, max_steps - length)))
        labels[start : start + length] = 1
    return labels


def write_synthetic_run(
    run_dir: str | os.PathLike[str],
    *,
    tasks: Sequence[str] = ("reach-v3", "peg-insert-side-v3", "drawer-open-v3"),
    conditions: Sequence[str] = ("clean",),
    methods: Mapping[str, Mapping[str, Any]] | None = None,
    episodes_per_unit: int = 10,
    chunk_size: int = 16,
    max_steps: int = 150,
    num_steps: int = 10,
    policy_latency_s: float = 0.02,
    control_period_s: float = 0.0125,
    seed: int = 0,
    train_seeds: Sequence[int] = (0,),
) -> Path:
    """Write a fake but internally consistent run directory (format_version 1).

    The process, all seeded from ``seed``: per (task, condition, episode seed) a phase layout and a
    variance field ``V_t(k) = s * (1 + 9 * operating[t + k]) * (1 + 0.05 k) * exp(0.3 * noise[t, k])``
    with an episode scale ``s = 10**U(-3.5, -2)`` (scale varies across episodes, as the paper observes),
    identical for every method so that seeds pair. Each method is then executed online: fixed-``n``
    executes ``n`` actions per call; DVAC methods decide with :class:`dvac.DVAC` on the variance of the
    state they reach; ``random`` and ``oracle-phase`` methods as in :data:`PEER_SYNTHETIC_METHODS` (adding
    them leaves every other method's episodes unchanged). Success is Bernoulli with a probability that falls with the mean executed length
    during OPERATING calls. ``steps_to_success`` is the end of the last OPERATING segment plus a few
    steps; successful episodes stop 3 steps after it, failures run ``max_steps``. A unit's episode file
    is replaced if it exists. With several ``train_seeds`` every (task, condition, method) has one unit per
    training seed, on the same layouts, with its own success draws (as if each seed's policy differed).

    Returns:
        The run directory path.
    """
    require_int("episodes_per_unit", episodes_per_unit, low=1)
    require_int("chunk_size", chunk_size, low=1)
    require_int("max_steps", max_steps, low=40)
    methods = dict(DEFAULT_SYNTHETIC_METHODS if methods is None else methods)
    run_dir = Path(run_dir)
    (run_dir / EPISODES_DIR).mkdir(parents=True, exist_ok=True)
    seeds = [1_000_000 + 7 * i for i in range(episodes_per_unit)]
    units = []
    for t_index, task in enumerate(tasks):
        for c_index, condition in enumerate(conditions):
            for train_seed in train_seeds:
                draws = [train_seed] if train_seed else []
                for m_index, (method, strategy) in enumerate(methods.items()):
                    units.append({"task": task, "condition": condition, "method": method, "seeds": seeds,
                                  "train_seed": train_seed})
                    records = []
                    for episode_seed in seeds:
                        world = np.random.default_rng([seed, t_index, c_index, episode_seed])
                        phases = _synthetic_phases(world, max_steps)
                        scale = 10.0 ** world.uniform(-3.5, -2.0)
                        noise = world.normal(size=(max_steps, chunk_size))
                        future = np.minimum(np.arange(max_steps)[:, None] + np.arange(chunk_size)[None, :], max_steps - 1)
                        field_v = scale * (1 + 9.0 * phases[future]) * (1 + 0.05 * np.arange(chunk_size)) * np.exp(0.3 * noise)
                        if strategy["kind"] == "dvac":
                            rule = DVAC(**ReplaySettings.from_mapping(strategy).rule_kwargs(), num_envs=1)
                        lengths = np.random.default_rng([seed, t_index, c_index, episode_seed, m_index, 2])
                        calls = []  # (step, n_exec, tau, variance) per policy call
                        step = 0
                        while step < max_steps:  # execute over the full horizon, truncate once the outcome is known
                            variance = field_v[step]
                            if strategy["kind"] == "dvac":
                                decision = rule.decide_detailed(variance[None, :])
                                n, tau = int(decision.n_exec[0]), float(decision.tau[0])
                            elif strategy["kind"] == "random":
                                n, tau = int(lengths.integers(strategy["n_min"], strategy["n_max"] + 1)), None
                            elif strategy["kind"] == "oracle-phase":
                                n = strategy["short"] if phases[step] else strategy["long"]
                                upcoming = np.flatnonzero(phases[step : step + n])  # stop before OPERATING begins
                                n, tau = (int(upcoming[0]) if upcoming.size and upcoming[0] > 0 else n), None
                            else:
                                n, tau = int(strategy["n"]), None
                            calls.append((step, n, tau, variance))
                            step += n
                        operating_calls = [n for s, n, _, _ in calls if phases[s] == 1]
                        mean_operating_len = float(np.mean(operating_calls)) if operating_calls else 1.0
                        p_success = 0.95 - 0.5 * (mean_operating_len - 1) / max(chunk_size - 1, 1)
                        outcome = np.random.default_rng([seed, t_index, c_index, episode_seed, m_index, 1, *draws])
                        success = bool(outcome.random() < p_success)
                        last_op = int(np.flatnonzero(phases)[-1]) if phases.any() else max_steps // 2
                        steps_to_success = min(max_steps - 1, last_op + 1 + int(outcome.integers(0, 5))) if success else None
                        steps = min(max_steps, steps_to_success + 3) if success else max_steps
                        calls = [c for c in calls if c[0] < steps]
                        records.append(episode_record(
                            task=task, condition=condition, method=method, strategy=strategy, seed=episode_seed,
                            success=success, steps=steps, steps_to_success=steps_to_success, policy_calls=len(calls),
                            nfe=len(calls) * num_steps, exec_lengths=[min(n, steps - s) for s, n, _, _ in calls],
                            inference_time_s=round(len(calls) * policy_latency_s * float(outcome.uniform(0.9, 1.1)), 6),
                            sim_time_s=round(steps * 0.003, 6), chunk_size=chunk_size, operating=phases[:steps],
                            trace=[trace_entry(step=s, n_exec=n, tau=tau, v_total=float(v.sum()), variance=v)
                                   for s, n, tau, v in calls],
                        ))
                    path = episodes_path(run_dir, UnitKey(task, condition, method, train_seed))
                    path.unlink(missing_ok=True)  # write_episodes appends: start the unit's file afresh
                    write_episodes(path, records)
    atomic_write_json(run_dir / "run.json", {
        "format_version": FORMAT_VERSION,
        "preset": "synthetic",
        "config": {"synthetic": True, "seed": seed, "chunk_size": chunk_size, "max_steps": max_steps,
                   "num_steps": num_steps, "episodes_per_unit": episodes_per_unit},
        "versions": {"dvac": "synthetic", "numpy": np.__version__},
        "expected_units": units,
        "policy_latency_s": policy_latency_s,
        "control_period_s": control_period_s,
    })
    return run_dir
