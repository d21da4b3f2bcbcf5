"""Training loop of the benchmark's flow-matching policy (torch, CPU-sized).

``train(dataset, policy_config, train_config, out_dir)`` fits a :class:`~dvac.bench.policy.FlowPolicy`
with the conditional flow-matching loss (pi0 convention, **t = 1 is noise, t = 0 is data**)::

    t ~ time_min + (1 - time_min) * Beta(alpha, beta)       # pi0: Beta(1.5, 1), time_min 0.001
    x_t = t * noise + (1 - t) * chunk;   u = noise - chunk;   loss = mean((v(x_t, t, obs) - u)**2)

on (observation, action chunk) pairs: the chunk of frame f is ``actions[f : f + H]`` of the same
episode; near the episode's end it is padded by repeating the episode's last action, and the padded
entries are kept in the loss (they teach "hold the last command" rather than "anything goes").

AdamW with linear warmup then cosine decay, gradient-norm clipping, and an exponential moving
average (EMA) of the weights; the EMA model is what is saved and evaluated. Everything random is
seeded from ``TrainConfig.seed``: the same seed and thread count give bit-identical weights.

The checkpoint directory ends up holding ``model.safetensors`` + ``config.json`` (see
:func:`~dvac.bench.policy.save_checkpoint`) and ``train_result.json``, each written atomically;
``train_result.json`` goes last and marks the run as finished, so an interrupted run is redone and a
finished one is reused (unless ``overwrite=True``).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from dvac.bench.checks import require_float, require_int
from dvac.bench.policy import (
    FlowPolicy,
    PolicyConfig,
    compute_normalization_stats,
    flow_interpolant,
    flow_matching_loss,
    flow_target_velocity,
    load_checkpoint,
    normalize_actions,
    sample_flow_time,
    save_checkpoint,
)
from dvac.bench.records import atomic_write

if TYPE_CHECKING:  # only for the annotation; any object with the same fields works
    from dvac.bench.data import Dataset

__all__ = [
    "TRAIN_PRESETS",
    "TRAIN_RESULT_FILE",
    "TrainConfig",
    "TrainResult",
    "chunk_indices",
    "dataset_fingerprint",
    "ema_decay_at",
    "learning_rate_at",
    "previous_frame_indices",
    "train",
]

TRAIN_RESULT_FILE = "train_result.json"


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of :func:`train` (frozen, validated). Presets: :data:`TRAIN_PRESETS`."""

    steps: int = 4000
    """Optimizer steps."""

    batch_size: int = 96
    """(observation, chunk) pairs per step, drawn uniformly with replacement from all frames.
    96 x 4000 steps fits the "one task in <= 5 minutes on 2 CPU cores" budget (measured
    1400-1550 pairs/s for the default 1.0M-parameter policy: 62-68 s per 1000 steps)."""

    learning_rate: float = 3e-4
    """Peak AdamW learning rate (reached at the end of the warmup)."""

    weight_decay: float = 1e-4
    """AdamW decoupled weight decay, applied to matrices only (not to biases or norms)."""

    adam_beta1: float = 0.9
    """AdamW first-moment decay."""

    adam_beta2: float = 0.95
    """AdamW second-moment decay (0.95 rather than 0.999: steadier with small noisy batches)."""

    warmup_steps: int = 200
    """Linear learning-rate warmup from ~0 to `learning_rate`; must be <= `steps`."""

    final_lr_fraction: float = 0.1
    """The cosine schedule decays to `learning_rate * final_lr_fraction` at the last step."""

    ema_decay: float = 0.999
    """Decay of the weight EMA (the saved model). Warmed up as min(decay, (1+k)/(10+k)) so that
    short runs are not dominated by the random initial weights."""

    grad_clip_norm: float | None = 1.0
    """Clip the global gradient norm to this value; None disables clipping."""

    seed: int = 0
    """Seeds the initial weights, the batch indices, the flow times and the noise."""

    num_threads: int | None = 2
    """``torch.set_num_threads`` during training (restored afterwards); None leaves it as is."""

    log_every: int = 50
    """Steps per entry of the loss curve (and per progress-bar update)."""

    def __post_init__(self) -> None:
        require_int("steps", self.steps, low=1)
        require_int("batch_size", self.batch_size, low=1)
        require_float("learning_rate", self.learning_rate, positive=True)
        require_float("weight_decay", self.weight_decay, low=0.0)
        for name in ("adam_beta1", "adam_beta2", "ema_decay"):
            value = getattr(self, name)
            require_float(name, value, low=0.0)
            if not value < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {value!r}")
        require_int("warmup_steps", self.warmup_steps, low=0)
        if self.warmup_steps > self.steps:
            raise ValueError(
                f"warmup_steps must be <= steps={self.steps}, got {self.warmup_steps!r}"
            )
        require_float("final_lr_fraction", self.final_lr_fraction, low=0.0)
        if self.final_lr_fraction > 1.0:
            raise ValueError(f"final_lr_fraction must be in [0, 1], got {self.final_lr_fraction!r}")
        if self.grad_clip_norm is not None:
            require_float("grad_clip_norm", self.grad_clip_norm, positive=True)
        require_int("seed", self.seed, low=0)
        if self.num_threads is not None:
            require_int("num_threads", self.num_threads, low=1)
        require_int("log_every", self.log_every, low=1)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s): {unknown}")
        return cls(**data)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TrainConfig:
        """A named preset from :data:`TRAIN_PRESETS`, with fields optionally overridden."""
        if name not in TRAIN_PRESETS:
            raise ValueError(f"name must be one of {sorted(TRAIN_PRESETS)}, got {name!r}")
        return replace(TRAIN_PRESETS[name], **overrides)


TRAIN_PRESETS: dict[str, TrainConfig] = {
    # Seconds: checks that the pipeline runs end to end; the policy is not usable.
    "smoke": TrainConfig(steps=50, batch_size=32, warmup_steps=5, log_every=10),
    # One MetaWorld task on 2 CPU cores in about five minutes.
    "default": TrainConfig(),
    # More steps for multi-task datasets or when the time is there.
    "long": TrainConfig(steps=20000, batch_size=256, warmup_steps=500, log_every=100),
}
"""Named :class:`TrainConfig` presets: ``smoke`` (seconds), ``default`` (~5 min), ``long``."""


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` reports (also stored as ``train_result.json`` in the checkpoint)."""

    checkpoint_dir: Path
    """Directory holding the EMA model (load it with :func:`~dvac.bench.policy.load_checkpoint`)."""
    initial_loss: float
    """Mean training loss over the first `log_every` steps."""
    final_loss: float
    """Mean training loss over the last `log_every` steps (online weights, training batches)."""
    loss_curve: tuple[tuple[int, float], ...]
    """(last step of the interval, mean loss over the interval), one entry per `log_every` steps."""
    steps: int
    """Optimizer steps run."""
    wall_time_s: float
    """Wall-clock seconds of the optimisation loop (data preparation and saving excluded)."""
    samples_per_s: float
    """Training pairs processed per second: steps * batch_size / wall_time_s."""
    num_parameters: int
    """Learned parameters of the policy (normalization buffers excluded)."""
    reused: bool = field(default=False)
    """True when a finished checkpoint was found and returned without training."""

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (``reused`` is not stored: it describes the call, not the run)."""
        data = asdict(self)
        data["checkpoint_dir"] = str(self.checkpoint_dir)
        data["loss_curve"] = [list(entry) for entry in self.loss_curve]
        del data["reused"]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, checkpoint_dir: Path, reused: bool) -> TrainResult:
        """Inverse of :meth:`to_dict` (the directory is where it was found, not where it was made)."""
        values = {k: v for k, v in data.items() if k != "checkpoint_dir"}
        values["loss_curve"] = tuple((int(s), float(v)) for s, v in values["loss_curve"])
        return cls(checkpoint_dir=checkpoint_dir, reused=reused, **values)


# ----------------------------------------------------------------------------------------------
# Schedules (stateless)
# ----------------------------------------------------------------------------------------------


def learning_rate_at(step: int, config: TrainConfig) -> float:
    """Learning rate of optimizer step ``step`` (0-based): linear warmup, then cosine decay.

    Warmup: ``lr * (step + 1) / warmup_steps`` for step < warmup_steps. Then, with
    p = (step - warmup) / (steps - warmup) in [0, 1):
    ``lr * (f + (1 - f) * 0.5 * (1 + cos(pi * p)))``, f = final_lr_fraction.
    """
    require_int("step", step, low=0)
    if step < config.warmup_steps:
        return config.learning_rate * (step + 1) / config.warmup_steps
    decay_steps = max(1, config.steps - config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps) / decay_steps)
    cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
    fraction = config.final_lr_fraction
    return config.learning_rate * (fraction + (1.0 - fraction) * cosine)


def ema_decay_at(step: int, ema_decay: float) -> float:
    """EMA decay used after optimizer step ``step`` (0-based): ``min(ema_decay, (1+step)/(10+step))``.

    The warmup keeps the average from being anchored to the random initial weights: the first
    update copies 90% of the new weights, and the nominal decay is reached after ~10/(1-decay) steps.
    """
    require_int("step", step, low=0)
    return min(ema_decay, (1.0 + step) / (10.0 + step))


# ----------------------------------------------------------------------------------------------
# Chunk construction (stateless)
# ----------------------------------------------------------------------------------------------


def _episode_order(
    episode_index: np.ndarray, frame_index: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows sorted by (episode, frame), plus the sorted positions of each row's episode bounds.

    Shapes: episode_index, frame_index (N,) -> order (N,), first (N,), last (N,), where
    ``order[p]`` is the row at sorted position p and ``first[p]``/``last[p]`` are the sorted
    positions of the first/last frame of that row's episode.
    """
    episode_index = np.asarray(episode_index)
    frame_index = np.asarray(frame_index)
    if episode_index.ndim != 1 or episode_index.shape != frame_index.shape:
        raise ValueError(
            "episode_index and frame_index must be 1-D arrays of one length, got shapes "
            f"{episode_index.shape} and {frame_index.shape}"
        )
    order = np.lexsort((frame_index, episode_index))
    sorted_episode = episode_index[order]
    sorted_frame = frame_index[order]
    same_episode = sorted_episode[1:] == sorted_episode[:-1]
    if np.any(same_episode & (sorted_frame[1:] == sorted_frame[:-1])):
        raise ValueError("frame_index must not repeat within an episode (duplicate frames found)")
    is_start = np.r_[True, ~same_episode]
    starts = np.flatnonzero(is_start)
    ends = np.r_[starts[1:], len(order)] - 1
    episode_of_position = np.cumsum(is_start) - 1
    return order, starts[episode_of_position], ends[episode_of_position]


def chunk_indices(episode_index: np.ndarray, frame_index: np.ndarray, chunk_size: int) -> np.ndarray:
    """Row indices of each frame's action chunk: the next H frames of the same episode.

    Row i's chunk is the rows of frames f_i, f_i+1, ..., f_i+H-1 of its episode (in frame order);
    past the episode's last frame the last row is repeated (padding by repeating the last action).
    The rows need not be sorted.

    Shapes: episode_index, frame_index (N,) -> (N, H) int64.
    """
    require_int("chunk_size", chunk_size, low=1)
    order, _, last = _episode_order(episode_index, frame_index)
    positions = np.arange(len(order))[:, None] + np.arange(chunk_size)[None, :]
    positions = np.minimum(positions, last[:, None])
    indices = np.empty((len(order), chunk_size), dtype=np.int64)
    indices[order] = order[positions]
    return indices


def previous_frame_indices(episode_index: np.ndarray, frame_index: np.ndarray) -> np.ndarray:
    """Row index of each row's previous frame in its episode; an episode's first frame maps to itself.

    Shapes: episode_index, frame_index (N,) -> (N,) int64.
    """
    order, first, _ = _episode_order(episode_index, frame_index)
    positions = np.maximum(np.arange(len(order)) - 1, first)
    indices = np.empty(len(order), dtype=np.int64)
    indices[order] = order[positions]
    return indices


# ----------------------------------------------------------------------------------------------
# Dataset checks
# ----------------------------------------------------------------------------------------------


def _validate_dataset(dataset: Dataset, config: PolicyConfig) -> None:
    observations = np.asarray(dataset.observations)
    actions = np.asarray(dataset.actions)
    n = observations.shape[0] if observations.ndim == 2 else -1
    if observations.ndim != 2 or observations.shape[1] != config.obs_dim or n == 0:
        raise ValueError(
            f"dataset.observations must have shape (N>0, obs_dim={config.obs_dim}), "
            f"got {observations.shape}"
        )
    if actions.shape != (n, config.action_dim):
        raise ValueError(
            f"dataset.actions must have shape ({n}, action_dim={config.action_dim}), "
            f"got {actions.shape}"
        )
    for name in ("episode_index", "frame_index", "task_index"):
        column = np.asarray(getattr(dataset, name))
        if column.shape != (n,) or not np.issubdtype(column.dtype, np.integer):
            raise ValueError(
                f"dataset.{name} must be an integer array of shape ({n},), "
                f"got {column.dtype} {column.shape}"
            )
    if not (np.all(np.isfinite(observations)) and np.all(np.isfinite(actions))):
        raise ValueError("dataset.observations and dataset.actions must be finite (found NaN/inf)")
    if config.num_tasks > 1:
        task_index = np.asarray(dataset.task_index)
        if task_index.min() < 0 or task_index.max() >= config.num_tasks:
            raise ValueError(
                f"dataset.task_index must lie in [0, num_tasks={config.num_tasks}), got values in "
                f"[{task_index.min()}, {task_index.max()}]"
            )


def dataset_fingerprint(dataset: Dataset) -> str:
    """SHA-256 of the arrays and task names a training run depends on (metadata excluded)."""
    digest = hashlib.sha256()
    for name in ("observations", "actions", "episode_index", "frame_index", "task_index"):
        array = np.ascontiguousarray(getattr(dataset, name))
        digest.update(f"{name}:{array.dtype.str}:{array.shape};".encode())
        digest.update(array.tobytes())
    digest.update(json.dumps(list(dataset.tasks)).encode())
    return digest.hexdigest()


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def _read_finished_run(
    out_dir: Path, policy_config: PolicyConfig, train_config: TrainConfig, fingerprint: str
) -> TrainResult | None:
    """The stored result of a finished run in ``out_dir``, or None when there is none.

    Raises ``ValueError`` when a finished run exists but was made with other settings or data, so
    that a stale checkpoint is never silently passed off as the requested one.
    """
    result_path = out_dir / TRAIN_RESULT_FILE
    if not result_path.is_file():
        return None
    try:
        document = json.loads(result_path.read_text())
    except ValueError as error:  # written atomically, so this is damage, not an interrupted run
        raise ValueError(
            f"corrupt {result_path}: {error}; pass overwrite=True to retrain there"
        ) from error
    mismatches = []
    if document.get("policy_config") != policy_config.to_dict():
        mismatches.append("policy_config")
    if document.get("train_config") != json.loads(json.dumps(train_config.to_dict())):
        mismatches.append("train_config")
    if document.get("dataset_fingerprint") != fingerprint:
        mismatches.append("dataset")
    if mismatches:
        raise ValueError(
            f"out_dir {out_dir} holds a finished run with a different {', '.join(mismatches)}; "
            "pass overwrite=True to retrain there, or choose another out_dir"
        )
    load_checkpoint(out_dir)  # a finished run whose weights no longer load is an error, loudly
    return TrainResult.from_dict(document["result"], checkpoint_dir=out_dir, reused=True)


def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    # Decay matrices (linear weights, embeddings) only: decaying biases and the scalar-like
    # parameters just pulls them toward zero without regularising anything.
    decay = [p for p in model.parameters() if p.ndim >= 2]
    no_decay = [p for p in model.parameters() if p.ndim < 2]
    return [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]


def train(
    dataset: Dataset,
    policy_config: PolicyConfig,
    train_config: TrainConfig,
    out_dir: str | Path,
    *,
    progress: bool = True,
    overwrite: bool = False,
) -> TrainResult:
    """Train a :class:`FlowPolicy` on ``dataset`` and save its EMA weights to ``out_dir``.

    Args:
        dataset: a ``dvac.bench.data.Dataset`` (or any object with the same fields):
            observations (N, O) float32, actions (N, A) float32, episode_index / frame_index /
            task_index (N,) int64, tasks tuple[str, ...].
        policy_config: the network; obs_dim / action_dim must match the dataset.
        train_config: the optimisation.
        out_dir: checkpoint directory (created).
        progress: show a tqdm progress bar with the running loss.
        overwrite: retrain even if ``out_dir`` holds a finished run.

    Returns:
        :class:`TrainResult` (``reused=True`` when a finished run was found and returned as is).
    """
    from tqdm.auto import tqdm

    if not isinstance(policy_config, PolicyConfig):
        raise ValueError(f"policy_config must be a PolicyConfig, got {type(policy_config).__name__}")
    if not isinstance(train_config, TrainConfig):
        raise ValueError(f"train_config must be a TrainConfig, got {type(train_config).__name__}")
    _validate_dataset(dataset, policy_config)
    out_dir = Path(out_dir)
    fingerprint = dataset_fingerprint(dataset)
    if not overwrite:
        finished = _read_finished_run(out_dir, policy_config, train_config, fingerprint)
        if finished is not None:
            return finished
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / TRAIN_RESULT_FILE).unlink(missing_ok=True)  # the run is unfinished from here on

    previous_threads = torch.get_num_threads()
    if train_config.num_threads is not None:
        torch.set_num_threads(train_config.num_threads)
    try:
        model, loss_curve, wall_time = _optimise(dataset, policy_config, train_config, progress, tqdm)
    finally:
        torch.set_num_threads(previous_threads)

    first, last = loss_curve[0][1], loss_curve[-1][1]
    result = TrainResult(
        checkpoint_dir=out_dir,
        initial_loss=first,
        final_loss=last,
        loss_curve=tuple(loss_curve),
        steps=train_config.steps,
        wall_time_s=wall_time,
        samples_per_s=train_config.steps * train_config.batch_size / max(wall_time, 1e-9),
        num_parameters=model.num_parameters(),
    )
    save_checkpoint(model, policy_config, out_dir, tasks=dataset.tasks)
    document = {
        "policy_config": policy_config.to_dict(),
        "train_config": train_config.to_dict(),
        "dataset_fingerprint": fingerprint,
        "tasks": list(dataset.tasks),
        "result": result.to_dict(),
    }
    atomic_write(
        out_dir / TRAIN_RESULT_FILE,
        lambda temp: temp.write_text(json.dumps(document, indent=2) + "\n"),
    )
    return result


def _optimise(
    dataset: Dataset,
    policy_config: PolicyConfig,
    train_config: TrainConfig,
    progress: bool,
    tqdm: Any,
) -> tuple[FlowPolicy, list[tuple[int, float]], float]:
    """The optimisation loop; returns (EMA model, loss curve, wall seconds)."""
    # Independent streams for the weights, the data/time draws and the noise, all from one seed.
    init_seed, data_seed, noise_seed = np.random.SeedSequence(train_config.seed).generate_state(3)
    data_rng = np.random.default_rng(int(data_seed))
    noise_generator = torch.Generator().manual_seed(int(noise_seed))

    observations = np.ascontiguousarray(dataset.observations, dtype=np.float32)
    actions = np.ascontiguousarray(dataset.actions, dtype=np.float32)
    stats = compute_normalization_stats(observations, actions)
    with torch.random.fork_rng(devices=[]):  # seed the initialisation without leaking global state
        torch.manual_seed(int(init_seed))
        model = FlowPolicy(policy_config, stats)
    ema_model = copy.deepcopy(model).requires_grad_(False)

    # Everything per-frame is precomputed once: a batch is then a gather.
    chunks = chunk_indices(dataset.episode_index, dataset.frame_index, policy_config.chunk_size)
    obs_all = torch.from_numpy(observations)
    chunks_normalized = normalize_actions(
        torch.from_numpy(actions[chunks]), model.action_low, model.action_high
    )  # (N, H, A)
    prev_all = None
    if policy_config.use_prev_obs:
        prev_all = obs_all[previous_frame_indices(dataset.episode_index, dataset.frame_index)]
    task_all = None
    if policy_config.num_tasks > 1:
        task_all = torch.from_numpy(np.asarray(dataset.task_index, dtype=np.int64))

    optimizer = torch.optim.AdamW(
        _param_groups(model, train_config.weight_decay),
        lr=learning_rate_at(0, train_config),
        betas=(train_config.adam_beta1, train_config.adam_beta2),
        foreach=True,  # one multi-tensor update instead of a Python loop over ~70 tensors
    )
    params = list(model.parameters())
    ema_params = list(ema_model.parameters())
    batch_size = train_config.batch_size
    num_frames = observations.shape[0]
    shape = (batch_size, policy_config.chunk_size, policy_config.action_dim)

    loss_curve: list[tuple[int, float]] = []
    interval_losses: list[float] = []
    bar = tqdm(range(train_config.steps), desc="train", disable=not progress, dynamic_ncols=True)
    model.train()
    start = time.perf_counter()
    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = learning_rate_at(step, train_config)
        rows = torch.from_numpy(data_rng.integers(0, num_frames, size=batch_size))
        t = torch.from_numpy(
            sample_flow_time(
                batch_size,
                data_rng,
                alpha=policy_config.time_beta_alpha,
                beta=policy_config.time_beta_beta,
                time_min=policy_config.time_min,
            )
        )
        target_chunk = chunks_normalized[rows]
        noise = torch.randn(shape, generator=noise_generator)
        x_t = flow_interpolant(target_chunk, noise, t)
        velocity = model(
            x_t,
            t,
            obs_all[rows],
            None if prev_all is None else prev_all[rows],
            None if task_all is None else task_all[rows],
        )
        loss = flow_matching_loss(velocity, flow_target_velocity(target_chunk, noise))

        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if train_config.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(params, train_config.grad_clip_norm)
        optimizer.step()
        with torch.no_grad():
            weight = 1.0 - ema_decay_at(step, train_config.ema_decay)
            for ema_p, p in zip(ema_params, params, strict=True):
                ema_p.lerp_(p, weight)

        interval_losses.append(loss.item())
        if len(interval_losses) == train_config.log_every or step == train_config.steps - 1:
            loss_curve.append((step, float(np.mean(interval_losses))))
            interval_losses = []
            bar.set_postfix(loss=f"{loss_curve[-1][1]:.4f}")
    wall_time = time.perf_counter() - start
    bar.close()
    return ema_model.eval(), loss_curve, wall_time
