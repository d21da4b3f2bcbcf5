"""Scripted-expert demonstrations: rollouts with DART noise and :func:`collect`.

:func:`collect` rolls out MetaWorld's scripted expert (:func:`dvac.bench.envs.expert_policy`)
with DART-style noise injection (Laskey et al., 2017): at every step the *executed* action is
``clip(expert(obs) + N(0, action_noise_std^2), -1, 1)``, while the *recorded label* is the
expert's clean action ``expert(obs)``. The noise makes the demonstrations visit the states a
slightly-off learned policy drifts into, and the clean labels show how to recover from them.
Each episode has its own layout seed; it is cut ``steps_after_success`` steps after its first
success (so a chunk that ends at the goal still has a few "hold still" actions to learn),
and an episode that never succeeds within ``max_episode_steps`` is dropped and counted.

Recovery demonstrations (``perturb_fraction`` > 0): a share of the attempts run under the
``perturbed`` condition of the same :class:`~dvac.bench.envs.EnvConfig` (its window, magnitude
and count): the object is displaced at a step drawn from the window and the closed-loop expert,
which reads the object's position from every observation, recovers and finishes. An attempt is
perturbed while fewer than ``perturb_fraction * (kept + 1)`` of the kept episodes are (so the
kept share is ``floor(perturb_fraction * num_episodes)``, interleaved with clean ones); a failed
recovery is dropped and counted like any failed demonstration, and ``meta.json`` records every
perturbed episode, its displacements and the expert's success on perturbed attempts. With
``perturb_fraction=0`` (the default) the dataset and its metadata are the ones collected
before the option existed, bit for bit.

Seed scheme (disjoint train/evaluation layouts): demonstration attempt ``i`` of a collection with
seed ``s`` uses layout seed ``s + i``, and every such seed must be below
:data:`dvac.bench.envs.EVAL_SEED_BASE` (1_000_000); evaluation draws its layouts from seeds
``EVAL_SEED_BASE, EVAL_SEED_BASE + 1, ...`` (:func:`dvac.bench.envs.evaluation_seeds`). The DART
noise of attempt i has its own RNG, seeded from ``(s + i, DART stream)``.

The result is stored by :mod:`dvac.bench.data.storage` (Parquet + ``meta.json``, written
atomically); a finished dataset is reused unless ``overwrite=True``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from dvac._validate import require_bool, require_float, require_int
from dvac.bench.data.episode import ExpertEpisode
from dvac.bench.data.recovery import RecoveryLog
from dvac.bench.data.storage import (
    DATASET_FORMAT,
    episodes_to_table,
    holds_anything,
    reuse_dataset,
    write_dataset_atomically,
)
from dvac.bench.envs import (
    ACTION_DIM,
    EVAL_SEED_BASE,
    OBSERVATION_DIM,
    EnvConfig,
    expert_policy,
    make_env,
    resolve_task,
)
from dvac.bench.envs.modes import (
    DETOUR_OFFSET_M,
    MAX_DETOUR_STEPS,
    MAX_MODES,
    MODE_TASKS,
    VIA_TOLERANCE_M,
    ModalExpert,
    mode_names,
)
from dvac.records import package_versions

__all__ = [
    "DEFAULT_ACTION_NOISE_STD",
    "ExpertEpisode",
    "collect",
    "rollout_expert",
]

DEFAULT_ACTION_NOISE_STD = 0.1
"""DART noise std of :func:`collect`. Measured on 100 layouts per task (500-step limit), the
expert's success with this noise: peg-insert-side 0.86 (0.88 without noise), door-open 0.97,
push 0.99, and 1.00 on pick-place, button-press-topdown, drawer-open, reach, assembly and
hammer; 0.2 drops assembly to 0.86 and pick-place to 0.95."""
_DART_STREAM = 0xDA27  # mixed into the layout seed for the noise RNG


def rollout_expert(
    env, expert, layout_seed: int, *, action_noise_std: float, steps_after_success: int | None
) -> ExpertEpisode:
    """One expert episode in ``env`` (a :class:`~dvac.bench.envs.MetaWorldEnv`).

    The env should not terminate on success (``EnvConfig.terminate_on_success=False``) when
    ``steps_after_success`` is used. The episode stops ``steps_after_success`` steps after the first
    success (None: at the first success), or when the env truncates.
    """
    noise_rng = np.random.default_rng(np.random.SeedSequence([int(layout_seed), _DART_STREAM]))
    obs, _ = env.reset(seed=int(layout_seed))
    modal = isinstance(expert, ModalExpert)
    if modal:
        expert.begin_episode(int(layout_seed))
    observations, labels, executed, rewards, successes, operating = [], [], [], [], [], []
    first_success: int | None = None
    stop_after = 0 if steps_after_success is None else int(steps_after_success)
    while True:
        label = expert(obs)
        noisy = (
            label + noise_rng.normal(0.0, action_noise_std, ACTION_DIM)
            if action_noise_std
            else label
        )
        action = np.clip(noisy, -1.0, 1.0).astype(np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        observations.append(np.asarray(obs, dtype=np.float32))
        labels.append(label)
        executed.append(info["executed_action"])
        rewards.append(reward)
        successes.append(info["success"])
        operating.append(info["operating_raw"])
        step = len(labels) - 1
        if info["success"] and first_success is None:
            first_success = step
        obs = next_obs
        if first_success is not None and step >= first_success + stop_after:
            break
        if terminated or truncated:
            break
    return ExpertEpisode(
        layout_seed=int(layout_seed),
        success=first_success is not None,
        first_success_step=first_success,
        perturbed=env.perturbation is not None,
        observations=np.stack(observations).astype(np.float32),
        actions=np.stack(labels).astype(np.float32),
        executed_actions=np.stack(executed).astype(np.float32),
        rewards=np.asarray(rewards, dtype=np.float32),
        successes=np.asarray(successes, dtype=bool),
        operating_raw=np.asarray(operating, dtype=bool),
        perturbations=env.perturbations,
        mode=expert.mode if modal else None,
        choice_window=_window_within(expert.choice_window if modal else None, len(labels)),
    )


def _window_within(window: tuple[int, int] | None, steps: int) -> tuple[int, int] | None:
    """A choice window cut at the episode's end (``steps`` frames); None stays None."""
    return None if window is None else (int(window[0]), min(int(window[1]), int(steps)))


def collect(
    task: str,
    num_episodes: int,
    seed: int,
    *,
    out_dir: str | os.PathLike,
    action_noise_std: float = DEFAULT_ACTION_NOISE_STD,
    steps_after_success: int = 5,
    env_config: EnvConfig | None = None,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = False,
    perturb_fraction: float = 0.0,
    modes: int = 1,
) -> Path:
    """Collect ``num_episodes`` successful scripted-expert demonstrations of ``task``.

    Args:
        task: MetaWorld task (``-v3`` optional).
        num_episodes: successful episodes to keep (failed attempts are dropped and counted).
        seed: layout seed of the first attempt; attempt i uses ``seed + i`` (< EVAL_SEED_BASE).
        out_dir: dataset directory (``data.parquet`` + ``meta.json``), created atomically.
        action_noise_std: DART noise std added to the executed (not the recorded) actions.
        steps_after_success: frames kept after the first successful one.
        env_config: condition and step limit (default ``EnvConfig(task)``); its task must be
            ``task``; it never terminates on success here (the episode is cut instead).
        max_attempts: give up after this many attempts (default ``3 * num_episodes + 10``).
        overwrite: recollect even if ``out_dir`` holds a finished dataset.
        progress: show a tqdm progress bar.
        perturb_fraction: share of the kept demonstrations that are recovery demonstrations
            (in [0, 1]; see the module docstring); needs a ``clean`` ``env_config``, whose
            perturbation fields (window, magnitude, count) the perturbed attempts use.
        modes: K, the number of expert modes (:mod:`dvac.bench.envs.modes`); each attempt's mode is
            drawn from its layout seed. 1 (the default): MetaWorld's expert unchanged, and the dataset
            and its metadata are the ones collected before the option existed, bit for bit. K > 1
            needs a task of :data:`dvac.bench.envs.modes.MODE_TASKS`; ``meta.json`` then records
            every kept demonstration's mode and choice window, and its ``request`` records K.

    Returns:
        The dataset directory (load it with :func:`load_dataset`).

    Raises:
        ValueError: bad arguments; ``out_dir`` holds a different or broken dataset and
            ``overwrite`` is False; the seeds would reach the evaluation range.
        RuntimeError: fewer than ``num_episodes`` successes within ``max_attempts`` attempts.
    """
    task = resolve_task(task)
    max_attempts = _checked_attempt_budget(num_episodes, seed, action_noise_std, steps_after_success, max_attempts)
    overwrite = require_bool("overwrite", overwrite)
    perturb_fraction = require_float("perturb_fraction", perturb_fraction, low=0.0, high=1.0)
    modes = _checked_modes(task, modes)
    config, perturbed_config = _collection_configs(task, env_config, perturb_fraction)
    out_dir = Path(out_dir)
    request = _collection_request(task, num_episodes, seed, action_noise_std, steps_after_success, config,
                                  perturb_fraction, modes)
    if holds_anything(out_dir) and not overwrite:
        return reuse_dataset(out_dir, request)

    started = time.perf_counter()
    attempts = _run_attempts(
        task,
        config,
        perturbed_config,
        num_episodes=int(num_episodes),
        seed=int(seed),
        max_attempts=int(max_attempts),
        action_noise_std=action_noise_std,
        steps_after_success=steps_after_success,
        perturb_fraction=perturb_fraction,
        progress=progress,
        modes=modes,
    )
    kept, dropped = attempts.kept, attempts.dropped
    if len(kept) < num_episodes:
        raise RuntimeError(
            f"the {task} expert succeeded on only {len(kept)} of {len(kept) + len(dropped)} layouts "
            f"(needed {num_episodes}); raise max_attempts or lower action_noise_std "
            f"(={action_noise_std})"
        )
    table = episodes_to_table(task, kept, attempts.control_dt)
    meta = _dataset_meta(task, request, int(max_attempts), attempts, table.num_rows, action_noise_std, started)
    if perturbed_config is not None:
        meta["perturbation"] = attempts.recovery.to_meta(perturb_fraction, perturbed_config)
    if modes > 1:
        meta["modes"] = _modes_meta(modes, kept)
    write_dataset_atomically(out_dir, table, meta, overwrite=overwrite)
    return out_dir


def _checked_attempt_budget(
    num_episodes: int, seed: int, action_noise_std: float, steps_after_success: int, max_attempts: int | None
) -> int:
    """:func:`collect`'s counts checked; returns ``max_attempts`` (default ``3 * num_episodes + 10``).

    Raises ValueError when the attempts' layout seeds would reach the evaluation range.
    """
    require_int("num_episodes", num_episodes, low=1)
    require_int("seed", seed, low=0)
    require_float("action_noise_std", action_noise_std, low=0.0)
    require_int("steps_after_success", steps_after_success, low=0)
    if max_attempts is None:
        max_attempts = 3 * int(num_episodes) + 10
    require_int("max_attempts", max_attempts, low=int(num_episodes))
    if int(seed) + int(max_attempts) > EVAL_SEED_BASE:
        raise ValueError(
            f"seed={seed} with max_attempts={max_attempts} would use layout seeds >= "
            f"EVAL_SEED_BASE={EVAL_SEED_BASE}, which are reserved for evaluation"
        )
    return max_attempts


def _collection_configs(
    task: str, env_config: EnvConfig | None, perturb_fraction: float
) -> tuple[EnvConfig, EnvConfig | None]:
    """``(config of the clean attempts, config of the perturbed ones or None)``; neither ends on success."""
    config = replace(_env_config_for(task, env_config), terminate_on_success=False)
    if perturb_fraction <= 0:
        return config, None
    if config.condition != "clean":
        raise ValueError(
            f"perturb_fraction={perturb_fraction} needs a clean env_config (its perturbed "
            f"attempts use the perturbed condition), got condition={config.condition!r}"
        )
    return config, replace(config, condition="perturbed")


def _collection_request(
    task: str,
    num_episodes: int,
    seed: int,
    action_noise_std: float,
    steps_after_success: int,
    config: EnvConfig,
    perturb_fraction: float,
    modes: int = 1,
) -> dict[str, Any]:
    """``meta.json``'s ``request``: what determines the contents (max_attempts only decides whether collect
    gives up), so that a reused dataset is the one asked for."""
    request = {
        "task": task,
        "num_episodes": int(num_episodes),
        "seed": int(seed),
        "action_noise_std": float(action_noise_std),
        "steps_after_success": int(steps_after_success),
        "env_config": config.to_dict(),
    }
    if perturb_fraction > 0:  # absent at 0, so older datasets keep matching their request
        request["perturb_fraction"] = perturb_fraction
    if modes > 1:  # absent at 1 likewise, so a K-mode dataset never passes for a unimodal one
        request["modes"] = modes
    return request


def _checked_modes(task: str, modes: int) -> int:
    """``modes`` checked: an int in [1, MAX_MODES], and K > 1 only for a task that has modes."""
    modes = require_int("modes", modes, low=1, high=MAX_MODES)
    if modes > 1 and task not in MODE_TASKS:
        raise ValueError(f"modes={modes} needs a task with modes ({sorted(MODE_TASKS)}), got task={task!r}")
    return modes


def _modes_meta(modes: int, kept: list[ExpertEpisode]) -> dict[str, Any]:
    """``meta.json``'s ``modes`` section: K, the modes' names and every kept demonstration's mode and window."""
    return {
        "num_modes": modes,
        "names": list(mode_names(modes)),
        "draw": "mode = numpy default_rng(SeedSequence([layout_seed, 0x30DE])).integers(num_modes)",
        "detour": {"offset_m": DETOUR_OFFSET_M, "via_tolerance_m": VIA_TOLERANCE_M,
                   "max_detour_steps": MAX_DETOUR_STEPS},
        "choice_window": "[start, stop): start = the step the detour began, stop = the step it reached its "
                         "via-point plus as many steps again; null where the detour did not finish",
        "episode_modes": [int(e.mode) for e in kept],
        "choice_windows": [None if e.choice_window is None else [int(e.choice_window[0]), int(e.choice_window[1])]
                           for e in kept],
    }


@dataclass(frozen=True)
class _Attempts:
    """What the attempt loop of :func:`collect` produced."""

    kept: list[ExpertEpisode]
    dropped: list[int]  # layout seeds of the failed attempts, in order
    recovery: RecoveryLog
    control_dt: float


def _run_attempts(
    task: str,
    config: EnvConfig,
    perturbed_config: EnvConfig | None,
    *,
    num_episodes: int,
    seed: int,
    max_attempts: int,
    action_noise_std: float,
    steps_after_success: int,
    perturb_fraction: float,
    progress: bool,
    modes: int = 1,
) -> _Attempts:
    """Roll out attempts ``seed, seed + 1, ...`` until ``num_episodes`` succeed or ``max_attempts`` are spent."""
    env = make_env(config, seed=seed)
    perturbed_env = None if perturbed_config is None else make_env(perturbed_config, seed=seed)
    expert = expert_policy(task) if modes == 1 else ModalExpert(task, modes)
    kept: list[ExpertEpisode] = []
    dropped: list[int] = []
    recovery = RecoveryLog()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_episodes, desc=f"collect {task}", unit="demo")
    try:
        for attempt in range(max_attempts):
            if len(kept) == num_episodes:
                break
            perturb = perturbed_env is not None and recovery.perturb_next(
                perturb_fraction, len(kept)
            )
            episode = rollout_expert(
                perturbed_env if perturb else env,
                expert,
                seed + attempt,
                action_noise_std=action_noise_std,
                steps_after_success=steps_after_success,
            )
            if perturb:
                recovery.count(episode, episode_index=len(kept))
            if episode.success:
                kept.append(episode)
                if bar is not None:
                    bar.update(1)
            else:
                dropped.append(episode.layout_seed)
        control_dt = float(env.metaworld_env.dt)
    finally:
        env.close()
        if perturbed_env is not None:
            perturbed_env.close()
        if bar is not None:
            bar.close()
    return _Attempts(kept, dropped, recovery, control_dt)


def _dataset_meta(
    task: str,
    request: dict[str, Any],
    max_attempts: int,
    attempts: _Attempts,
    frames: int,
    action_noise_std: float,
    started: float,
) -> dict[str, Any]:
    """``meta.json`` of a finished collection, less its checksum and perturbation sections."""
    kept = attempts.kept
    return {
        "format": DATASET_FORMAT,
        "storage": "Parquet via pyarrow (the storage format of LeRobot datasets), one row per frame",
        "tasks": [task],
        "request": request,
        "max_attempts": max_attempts,
        "seed_scheme": (
            f"attempt i uses layout seed seed + i; training seeds are < {EVAL_SEED_BASE}, "
            f"evaluation seeds start at {EVAL_SEED_BASE} (dvac.bench.envs.evaluation_seeds)"
        ),
        "seeds": {"kept": [e.layout_seed for e in kept], "dropped": attempts.dropped},
        "counts": {
            "episodes_kept": len(kept),
            "episodes_dropped": len(attempts.dropped),
            "attempts": len(kept) + len(attempts.dropped),
            "frames": frames,
        },
        "episode_lengths": [int(e.actions.shape[0]) for e in kept],
        "first_success_steps": [int(e.first_success_step) for e in kept],
        "observation_space": {
            "shape": [OBSERVATION_DIM],
            "dtype": "float32",
            "low": None,
            "high": None,
            "note": "MetaWorld state vector: hand xyz, gripper opening, object 1/2 pose, previous "
            "frame's 18 entries, goal xyz; unbounded",
        },
        "action_space": {"shape": [ACTION_DIM], "dtype": "float32", "low": -1.0, "high": 1.0},
        "control_dt_s": attempts.control_dt,
        "noise": {
            "kind": "DART: executed = clip(expert + N(0, std^2), -1, 1); recorded label = expert",
            "action_noise_std": float(action_noise_std),
            "rng": "numpy default_rng(SeedSequence([layout_seed, 0xDA27]))",
        },
        "versions": package_versions(("metaworld", "mujoco", "numpy", "pyarrow", "gymnasium", "dvac")),
        "collection_time_s": round(time.perf_counter() - started, 3),
    }


def _env_config_for(task: str, env_config: EnvConfig | None) -> EnvConfig:
    """``env_config`` checked against ``task`` (None: ``EnvConfig(task)``)."""
    if env_config is None:
        return EnvConfig(task)
    if not isinstance(env_config, EnvConfig):
        raise ValueError(f"env_config must be an EnvConfig, got {type(env_config).__name__}")
    if env_config.task != task:
        raise ValueError(f"env_config.task={env_config.task!r} does not match task={task!r}")
    return env_config
