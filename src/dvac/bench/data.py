"""Scripted-expert demonstrations for the benchmark, stored as Parquet.

:func:`collect` rolls out MetaWorld's scripted expert (:func:`dvac.bench.envs.expert_policy`)
with DART-style noise injection (Laskey et al., 2017): at every step the *executed* action is
``clip(expert(obs) + N(0, action_noise_std^2), -1, 1)``, while the *recorded label* is the
expert's clean action ``expert(obs)``. The noise makes the demonstrations visit the states a
slightly-off learned policy drifts into, and the clean labels show how to recover from them.
Each episode has its own layout seed; it is cut ``steps_after_success`` steps after its first
success (so a chunk that ends at the goal still has a few "hold still" actions to learn),
and an episode that never succeeds within ``max_episode_steps`` is dropped and counted.

Seed scheme (disjoint train/evaluation layouts): demonstration attempt ``i`` of a collection with
seed ``s`` uses layout seed ``s + i``, and every such seed must be below
:data:`dvac.bench.envs.EVAL_SEED_BASE` (1_000_000); evaluation draws its layouts from seeds
``EVAL_SEED_BASE, EVAL_SEED_BASE + 1, ...`` (:func:`dvac.bench.envs.evaluation_seeds`). The DART
noise of attempt i has its own RNG, seeded from ``(s + i, DART stream)``.

Storage: one directory per dataset holding ``data.parquet`` (one row per frame; Parquet via
pyarrow, the storage format of LeRobot datasets) and ``meta.json``. Columns:

==================  =========================  ==========================================
column              type                       meaning
==================  =========================  ==========================================
episode_index       int64                      0, 1, ... over the kept episodes
frame_index         int64                      0, 1, ... within the episode
timestamp           float32                    frame_index * control period (s)
task                string                     MetaWorld task name
layout_seed         int64                      the episode's layout seed
observation         fixed_size_list<f32>[39]   what the expert saw
action              fixed_size_list<f32>[4]    the expert's clean action (the label)
executed_action     fixed_size_list<f32>[4]    the noisy action that was executed
reward              float32                    MetaWorld reward of the step
success             bool                       MetaWorld success after the step
operating_raw       bool                       raw phase label (dvac.bench.phases)
operating           bool                       smoothed phase label of the episode
==================  =========================  ==========================================

``meta.json`` records the tasks, the request (so a reused dataset is the one asked for), the kept
and dropped layout seeds, counts, observation and action spaces, package versions, noise
settings and the SHA-256 of ``data.parquet``. Both files are written into a temporary directory
that is renamed into place at the end, so an interrupted :func:`collect` leaves nothing that
:func:`load_dataset` accepts; a finished dataset is reused unless ``overwrite=True``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dvac.bench.envs import (
    ACTION_DIM,
    EVAL_SEED_BASE,
    OBSERVATION_DIM,
    EnvConfig,
    expert_policy,
    make_env,
    resolve_task,
)
from dvac.bench.phases import smooth_phase_labels

from .checks import require_float, require_int
from .records import package_versions

DATASET_FORMAT = "dvac-demonstrations/1"
DATA_FILE = "data.parquet"
META_FILE = "meta.json"
DEFAULT_ACTION_NOISE_STD = 0.1
"""DART noise std of :func:`collect`. Measured on 100 layouts per task (500-step limit), the
expert's success with this noise: peg-insert-side 0.86 (0.88 without noise), door-open 0.97,
push 0.99, and 1.00 on pick-place, button-press-topdown, drawer-open, reach, assembly and
hammer; 0.2 drops assembly to 0.86 and pick-place to 0.95."""
_DART_STREAM = 0xDA27  # mixed into the layout seed for the noise RNG


@dataclass(frozen=True)
class Dataset:
    """Demonstration frames of one or more tasks, as flat arrays (row = frame).

    Rows are grouped by episode and ordered by frame within each episode.
    """

    observations: np.ndarray
    """``(N, O)`` float32."""
    actions: np.ndarray
    """``(N, A)`` float32, the expert's clean actions (the training labels)."""
    episode_index: np.ndarray
    """``(N,)`` int64, unique across all tasks of the dataset."""
    frame_index: np.ndarray
    """``(N,)`` int64, 0, 1, ... within each episode."""
    task_index: np.ndarray
    """``(N,)`` int64, index into ``tasks``."""
    tasks: tuple[str, ...]
    """Task names."""
    metadata: dict = field(default_factory=dict, compare=False)
    """``meta.json`` of the source (``{"sources": [...]}`` for a concatenation)."""

    def __post_init__(self) -> None:
        for name in ("observations", "actions", "episode_index", "frame_index", "task_index"):
            if not isinstance(getattr(self, name), np.ndarray):
                raise ValueError(f"{name} must be a numpy array, got {type(getattr(self, name))}")
        if self.observations.ndim != 2 or self.observations.dtype != np.float32:
            raise ValueError(
                "observations must be a (N, O) float32 array, got "
                f"{self.observations.dtype} {self.observations.shape}"
            )
        n = self.observations.shape[0]
        if self.actions.ndim != 2 or self.actions.shape[0] != n or self.actions.dtype != np.float32:
            raise ValueError(
                f"actions must be a ({n}, A) float32 array, got {self.actions.dtype} "
                f"{self.actions.shape}"
            )
        for name in ("episode_index", "frame_index", "task_index"):
            column = getattr(self, name)
            if column.shape != (n,) or column.dtype != np.int64:
                raise ValueError(
                    f"{name} must be a ({n},) int64 array, got {column.dtype} {column.shape}"
                )
        if not isinstance(self.tasks, tuple) or not all(isinstance(t, str) for t in self.tasks):
            raise ValueError(f"tasks must be a tuple of str, got {self.tasks!r}")
        if n == 0:
            return
        if self.task_index.min() < 0 or self.task_index.max() >= len(self.tasks):
            raise ValueError(
                f"task_index must lie in [0, {len(self.tasks)}) for tasks {self.tasks}"
            )
        rows = np.arange(n)
        new_episode = np.r_[True, self.episode_index[1:] != self.episode_index[:-1]]
        episode_start = np.maximum.accumulate(np.where(new_episode, rows, 0))  # (N,) first row
        if np.unique(self.episode_index).size != int(new_episode.sum()):
            raise ValueError("each episode's rows must be contiguous (an episode_index reappears)")
        if not np.array_equal(self.frame_index, rows - episode_start):
            raise ValueError("frame_index must count 0, 1, ... within each episode")
        if not np.array_equal(self.task_index, self.task_index[episode_start]):
            raise ValueError("every episode must belong to a single task")

    @property
    def num_frames(self) -> int:
        return int(self.observations.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(np.unique(self.episode_index).size)

    def episode_bounds(self) -> np.ndarray:
        """``(E, 2)`` int64 half-open row ranges ``[start, stop)`` of the episodes, in row order."""
        n = self.num_frames
        if n == 0:
            return np.zeros((0, 2), dtype=np.int64)
        starts = np.flatnonzero(np.r_[True, self.episode_index[1:] != self.episode_index[:-1]])
        return np.stack([starts, np.r_[starts[1:], n]], axis=1).astype(np.int64)


@dataclass(frozen=True)
class ExpertEpisode:
    """One scripted-expert rollout (arrays are per frame, ``T`` frames)."""

    layout_seed: int
    success: bool
    first_success_step: int | None
    perturbed: bool  # the ``perturbed`` condition displaced something in this episode
    observations: np.ndarray  # (T, 39) float32
    actions: np.ndarray  # (T, 4) float32, clean expert labels
    executed_actions: np.ndarray  # (T, 4) float32
    rewards: np.ndarray  # (T,) float32
    successes: np.ndarray  # (T,) bool
    operating_raw: np.ndarray  # (T,) bool


@dataclass(frozen=True)
class ExpertStatistics:
    """Success and speed of the scripted expert on a set of layouts."""

    task: str
    condition: str
    action_noise_std: float
    max_episode_steps: int
    seeds: tuple[int, ...]
    successes: int
    steps_to_success: tuple[int, ...]
    """Number of steps up to and including the first success, of every successful episode."""
    perturbed_episodes: int
    """Episodes in which the ``perturbed`` condition actually displaced something (it waits
    while the gripper touches the object, so a late window may never fire)."""
    wall_time_s: float

    @property
    def episodes(self) -> int:
        return len(self.seeds)

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else math.nan

    def to_dict(self) -> dict[str, Any]:
        steps = np.asarray(self.steps_to_success, dtype=np.float64)
        return {
            "task": self.task,
            "condition": self.condition,
            "action_noise_std": self.action_noise_std,
            "max_episode_steps": self.max_episode_steps,
            "episodes": self.episodes,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "perturbed_episodes": self.perturbed_episodes,
            "steps_to_success_mean": float(steps.mean()) if steps.size else None,
            "steps_to_success_median": float(np.median(steps)) if steps.size else None,
            "steps_to_success_p90": float(np.percentile(steps, 90)) if steps.size else None,
            "steps_to_success_max": int(steps.max()) if steps.size else None,
            "wall_time_s": self.wall_time_s,
        }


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
    )


def expert_statistics(
    task: str,
    num_episodes: int,
    seed: int,
    *,
    action_noise_std: float = 0.0,
    env_config: EnvConfig | None = None,
) -> ExpertStatistics:
    """Run the scripted expert on layouts ``seed, seed + 1, ...`` and count successes.

    ``env_config`` (default: ``EnvConfig(task)``) sets the condition and step limit; episodes end
    at the first success. ``action_noise_std`` adds DART-style noise to the executed actions.
    """
    task = resolve_task(task)
    require_int("num_episodes", num_episodes, low=1)
    require_int("seed", seed, low=0)
    require_float("action_noise_std", action_noise_std, low=0.0)
    config = _env_config_for(task, env_config)
    env = make_env(config, seed=int(seed))
    expert = expert_policy(task)
    seeds = tuple(int(seed) + i for i in range(int(num_episodes)))
    steps, successes, perturbed = [], 0, 0
    started = time.perf_counter()
    try:
        for layout_seed in seeds:
            episode = rollout_expert(
                env,
                expert,
                layout_seed,
                action_noise_std=action_noise_std,
                steps_after_success=None,
            )
            perturbed += int(episode.perturbed)
            if episode.success:
                successes += 1
                steps.append(int(episode.first_success_step) + 1)
    finally:
        env.close()
    return ExpertStatistics(
        task=task,
        condition=config.condition,
        action_noise_std=float(action_noise_std),
        max_episode_steps=config.max_episode_steps,
        seeds=seeds,
        successes=successes,
        steps_to_success=tuple(steps),
        perturbed_episodes=perturbed,
        wall_time_s=time.perf_counter() - started,
    )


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

    Returns:
        The dataset directory (load it with :func:`load_dataset`).

    Raises:
        ValueError: bad arguments; ``out_dir`` holds a different or broken dataset and
            ``overwrite`` is False; the seeds would reach the evaluation range.
        RuntimeError: fewer than ``num_episodes`` successes within ``max_attempts`` attempts.
    """
    task = resolve_task(task)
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
    if not isinstance(overwrite, bool):
        raise ValueError(f"overwrite must be a bool, got {overwrite!r}")
    config = replace(_env_config_for(task, env_config), terminate_on_success=False)
    out_dir = Path(out_dir)
    request = {
        "task": task,
        "num_episodes": int(num_episodes),
        "seed": int(seed),
        "action_noise_std": float(action_noise_std),
        "steps_after_success": int(steps_after_success),
        "env_config": config.to_dict(),
    }  # what determines the contents (max_attempts only decides whether collect gives up)
    if _holds_anything(out_dir) and not overwrite:
        return _reuse(out_dir, request)

    started = time.perf_counter()
    env = make_env(config, seed=int(seed))
    expert = expert_policy(task)
    kept: list[ExpertEpisode] = []
    dropped: list[int] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=int(num_episodes), desc=f"collect {task}", unit="demo")
    try:
        for attempt in range(int(max_attempts)):
            if len(kept) == num_episodes:
                break
            episode = rollout_expert(
                env,
                expert,
                int(seed) + attempt,
                action_noise_std=action_noise_std,
                steps_after_success=steps_after_success,
            )
            if episode.success:
                kept.append(episode)
                if bar is not None:
                    bar.update(1)
            else:
                dropped.append(episode.layout_seed)
        control_dt = float(env.metaworld_env.dt)
    finally:
        env.close()
        if bar is not None:
            bar.close()
    if len(kept) < num_episodes:
        raise RuntimeError(
            f"the {task} expert succeeded on only {len(kept)} of {len(kept) + len(dropped)} layouts "
            f"(needed {num_episodes}); raise max_attempts or lower action_noise_std "
            f"(={action_noise_std})"
        )
    table = _episodes_to_table(task, kept, control_dt)
    meta = {
        "format": DATASET_FORMAT,
        "storage": "Parquet via pyarrow (the storage format of LeRobot datasets), one row per frame",
        "tasks": [task],
        "request": request,
        "max_attempts": int(max_attempts),
        "seed_scheme": (
            f"attempt i uses layout seed seed + i; training seeds are < {EVAL_SEED_BASE}, "
            f"evaluation seeds start at {EVAL_SEED_BASE} (dvac.bench.envs.evaluation_seeds)"
        ),
        "seeds": {"kept": [e.layout_seed for e in kept], "dropped": dropped},
        "counts": {
            "episodes_kept": len(kept),
            "episodes_dropped": len(dropped),
            "attempts": len(kept) + len(dropped),
            "frames": table.num_rows,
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
        "control_dt_s": control_dt,
        "noise": {
            "kind": "DART: executed = clip(expert + N(0, std^2), -1, 1); recorded label = expert",
            "action_noise_std": float(action_noise_std),
            "rng": "numpy default_rng(SeedSequence([layout_seed, 0xDA27]))",
        },
        "versions": package_versions(("metaworld", "mujoco", "numpy", "pyarrow", "gymnasium", "dvac")),
        "collection_time_s": round(time.perf_counter() - started, 3),
    }
    _write_dataset_atomically(out_dir, table, meta, overwrite=overwrite)
    return out_dir


def load_dataset(path: str | os.PathLike | Sequence[str | os.PathLike]) -> Dataset:
    """Load a dataset written by :func:`collect`, or concatenate several (a sequence of paths).

    Raises:
        FileNotFoundError: the directory, its ``meta.json`` or its ``data.parquet`` is missing.
        ValueError: the dataset is corrupt, truncated or of another format (the message names
            the file).
    """
    if isinstance(path, (list, tuple)):
        if not path:
            raise ValueError("load_dataset needs at least one path")
        return concatenate_datasets([load_dataset(p) for p in path])
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"no dataset directory at {path}")
    meta_path, data_path = path / META_FILE, path / DATA_FILE
    if not meta_path.is_file():
        raise FileNotFoundError(
            f"{meta_path} is missing: {path} is not a finished dataset "
            "(collect writes meta.json last, so an interrupted run leaves none)"
        )
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{meta_path} is corrupt (not JSON): {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != DATASET_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{meta_path}: expected format {DATASET_FORMAT!r}, got {found!r}")
    if not data_path.is_file():
        raise FileNotFoundError(f"{data_path} is missing")
    try:
        expected_sha = meta["checksum"]["sha256"]
        expected_rows = int(meta["counts"]["frames"])
        tasks = tuple(meta["tasks"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{meta_path} lacks a required field: {exc!r}") from exc
    actual_sha = _sha256_file(data_path)
    if actual_sha != expected_sha:
        raise ValueError(
            f"{data_path}: SHA-256 {actual_sha[:16]}... does not match meta.json's "
            f"{str(expected_sha)[:16]}...: the file is truncated or was modified"
        )
    try:
        table = pq.read_table(data_path)
    except (pa.ArrowException, OSError) as exc:
        raise ValueError(f"{data_path} is not a readable Parquet file: {exc}") from exc
    if table.num_rows != expected_rows:
        raise ValueError(f"{data_path} has {table.num_rows} rows, meta.json says {expected_rows}")
    missing = [
        c
        for c in ("episode_index", "frame_index", "task", "observation", "action")
        if c not in table.column_names
    ]
    if missing:
        raise ValueError(f"{data_path} lacks the columns {missing}")
    observations = _fixed_size_column(table, "observation", OBSERVATION_DIM, data_path)
    actions = _fixed_size_column(table, "action", ACTION_DIM, data_path)
    task_names = table.column("task").to_pylist()
    if len(tasks) != 1 or any(name != tasks[0] for name in task_names):
        raise ValueError(f"{data_path}: the task column does not match meta.json's tasks {tasks}")
    try:
        return Dataset(
            observations=observations,
            actions=actions,
            episode_index=table.column("episode_index").to_numpy().astype(np.int64),
            frame_index=table.column("frame_index").to_numpy().astype(np.int64),
            task_index=np.zeros(table.num_rows, dtype=np.int64),
            tasks=tasks,
            metadata={**meta, "path": str(path)},
        )
    except ValueError as exc:
        raise ValueError(f"{data_path}: {exc}") from exc


def concatenate_datasets(datasets: Sequence[Dataset]) -> Dataset:
    """One multi-task :class:`Dataset` from several (tasks are merged by name).

    Episodes are renumbered ``0, 1, ...`` in order; ``task_index`` indexes the merged task
    tuple (first-appearance order), so datasets of the same task share an index.
    """
    if not datasets:
        raise ValueError("concatenate_datasets needs at least one dataset")
    dims = {(d.observations.shape[1], d.actions.shape[1]) for d in datasets}
    if len(dims) != 1:
        raise ValueError(f"datasets disagree on (observation, action) dims: {sorted(dims)}")
    tasks: list[str] = []
    for dataset in datasets:
        tasks.extend(t for t in dataset.tasks if t not in tasks)
    episode_parts, task_parts, offset = [], [], 0
    for dataset in datasets:
        _, renumbered = np.unique(dataset.episode_index, return_inverse=True)
        # np.unique sorts; keep the row order of the episodes instead.
        starts = dataset.episode_bounds()[:, 0]
        order = np.empty(len(starts), dtype=np.int64)
        order[renumbered[starts]] = np.arange(len(starts))
        episode_parts.append(order[renumbered].astype(np.int64) + offset)
        offset += len(starts)
        mapping = np.array([tasks.index(t) for t in dataset.tasks], dtype=np.int64)
        task_parts.append(mapping[dataset.task_index] if dataset.num_frames else dataset.task_index)
    return Dataset(
        observations=np.concatenate([d.observations for d in datasets]),
        actions=np.concatenate([d.actions for d in datasets]),
        episode_index=np.concatenate(episode_parts),
        frame_index=np.concatenate([d.frame_index for d in datasets]),
        task_index=np.concatenate(task_parts),
        tasks=tuple(tasks),
        metadata={"sources": [d.metadata for d in datasets]},
    )


# -- storage helpers ----------------------------------------------------------------------------


def _episodes_to_table(task: str, episodes: Sequence[ExpertEpisode], control_dt: float):
    import pyarrow as pa

    lengths = [e.actions.shape[0] for e in episodes]
    frames = np.concatenate([np.arange(n) for n in lengths]).astype(np.int64)

    def fixed(rows: np.ndarray, width: int):
        flat = pa.array(np.ascontiguousarray(rows, dtype=np.float32).reshape(-1), type=pa.float32())
        return pa.FixedSizeListArray.from_arrays(flat, width)

    return pa.table(
        {
            "episode_index": pa.array(
                np.repeat(np.arange(len(episodes)), lengths).astype(np.int64)
            ),
            "frame_index": pa.array(frames),
            "timestamp": pa.array((frames * control_dt).astype(np.float32)),
            "task": pa.array([task] * int(sum(lengths)), type=pa.string()),
            "layout_seed": pa.array(
                np.repeat([e.layout_seed for e in episodes], lengths).astype(np.int64)
            ),
            "observation": fixed(
                np.concatenate([e.observations for e in episodes]), OBSERVATION_DIM
            ),
            "action": fixed(np.concatenate([e.actions for e in episodes]), ACTION_DIM),
            "executed_action": fixed(
                np.concatenate([e.executed_actions for e in episodes]), ACTION_DIM
            ),
            "reward": pa.array(np.concatenate([e.rewards for e in episodes]).astype(np.float32)),
            "success": pa.array(np.concatenate([e.successes for e in episodes])),
            "operating_raw": pa.array(np.concatenate([e.operating_raw for e in episodes])),
            "operating": pa.array(
                np.concatenate([smooth_phase_labels(e.operating_raw) for e in episodes])
            ),
        }
    )


def _fixed_size_column(table, name: str, width: int, data_path: Path) -> np.ndarray:
    import pyarrow as pa

    column = table.column(name).combine_chunks()
    if not pa.types.is_fixed_size_list(column.type) or column.type.list_size != width:
        raise ValueError(
            f"{data_path}: column {name!r} must be fixed_size_list<float>[{width}], got {column.type}"
        )
    values = column.flatten().to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
    return values.reshape(len(column), width).copy()


def _write_dataset_atomically(out_dir: Path, table, meta: dict, *, overwrite: bool) -> None:
    """Write into a temporary sibling directory, then rename it to ``out_dir``."""
    import pyarrow.parquet as pq

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        pq.write_table(table, tmp / DATA_FILE)
        meta = {**meta, "checksum": {"sha256": _sha256_file(tmp / DATA_FILE), "file": DATA_FILE}}
        meta_tmp = tmp / f"{META_FILE}.tmp"
        meta_tmp.write_text(json.dumps(meta, indent=2) + "\n")
        os.replace(meta_tmp, tmp / META_FILE)
        if out_dir.exists() and any(out_dir.iterdir()):
            if not overwrite:  # pragma: no cover - collect() checked this before collecting
                raise ValueError(f"{out_dir} already holds files; pass overwrite=True")
            trash = out_dir.parent / f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(out_dir, trash)
            os.replace(tmp, out_dir)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            if out_dir.exists():
                out_dir.rmdir()  # an empty directory (e.g. made by the caller) is replaced
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _holds_anything(path: Path) -> bool:
    return path.exists() and (not path.is_dir() or any(path.iterdir()))


def _reuse(out_dir: Path, request: dict) -> Path:
    """Return ``out_dir`` if it holds the finished dataset that ``request`` asks for."""
    try:
        dataset = load_dataset(out_dir)
    except (FileNotFoundError, ValueError) as exc:
        raise ValueError(
            f"{out_dir} exists but does not hold a valid dataset ({exc}); pass overwrite=True to "
            "replace it"
        ) from exc
    stored = dataset.metadata.get("request")
    if stored != request:
        differing = sorted(
            k for k in set(request) | set(stored or {}) if (stored or {}).get(k) != request.get(k)
        )
        raise ValueError(
            f"{out_dir} holds a dataset collected with other settings (differing: {differing}); "
            "pass overwrite=True or choose another out_dir"
        )
    return out_dir


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _env_config_for(task: str, env_config: EnvConfig | None) -> EnvConfig:
    if env_config is None:
        return EnvConfig(task)
    if not isinstance(env_config, EnvConfig):
        raise ValueError(f"env_config must be an EnvConfig, got {type(env_config).__name__}")
    if env_config.task != task:
        raise ValueError(f"env_config.task={env_config.task!r} does not match task={task!r}")
    return env_config
