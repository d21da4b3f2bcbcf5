"""Dataset storage: the Dataset arrays, the Parquet + meta.json directory format, SHA-256 checks,
atomic writing, reuse of a finished dataset, loading and multi-task concatenation.

One directory per dataset holds ``data.parquet`` (one row per frame; Parquet via pyarrow, the
storage format of LeRobot datasets) and ``meta.json``. Columns:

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
that is renamed into place at the end, so an interrupted collection leaves nothing that
:func:`load_dataset` accepts. pyarrow is imported only when a file is read or written.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dvac._oserror import naming_the_file
from dvac.bench.data.episode import ExpertEpisode
from dvac.bench.envs import ACTION_DIM, OBSERVATION_DIM
from dvac.bench.phases import smooth_phase_labels
from dvac.records import file_sha256

__all__ = [
    "DATASET_FORMAT",
    "DATA_FILE",
    "META_FILE",
    "Dataset",
    "concatenate_datasets",
    "episodes_to_table",
    "holds_anything",
    "load_dataset",
    "reuse_dataset",
    "write_dataset_atomically",
]

DATASET_FORMAT = "dvac-demonstrations/1"
DATA_FILE = "data.parquet"
META_FILE = "meta.json"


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


def load_dataset(path: str | os.PathLike | Sequence[str | os.PathLike]) -> Dataset:
    """Load a dataset written by :func:`~dvac.bench.data.collect`, or concatenate several.

    Args:
        path: a dataset directory, or a sequence of them (concatenated in order).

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
    actual_sha = file_sha256(data_path)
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


def episodes_to_table(task: str, episodes: Sequence[ExpertEpisode], control_dt: float):
    """The Parquet table (columns in the module docstring) of one task's kept episodes."""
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


def write_dataset_atomically(out_dir: Path, table, meta: dict, *, overwrite: bool) -> None:
    """Write into a temporary sibling directory, then rename it to ``out_dir``.

    A failed write (a full disk) raises an OSError naming the dataset file it was writing (the one in
    ``out_dir``, not the temporary directory, which is removed) and leaves nothing behind.
    """
    import pyarrow.parquet as pq

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        with naming_the_file(out_dir / DATA_FILE):
            pq.write_table(table, tmp / DATA_FILE)
        meta = {**meta, "checksum": {"sha256": file_sha256(tmp / DATA_FILE), "file": DATA_FILE}}
        meta_tmp = tmp / f"{META_FILE}.tmp"
        with naming_the_file(out_dir / META_FILE):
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


def holds_anything(path: Path) -> bool:
    """Whether ``path`` exists as a file or a non-empty directory (so writing there would replace something)."""
    return path.exists() and (not path.is_dir() or any(path.iterdir()))


def reuse_dataset(out_dir: Path, request: dict) -> Path:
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
