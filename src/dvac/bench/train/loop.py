"""The training loop of the benchmark's flow-matching policy (torch, CPU-sized): :func:`train`.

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
finished one is reused (unless ``overwrite=True``). With ``TrainConfig.weak_checkpoint_at`` = f, the EMA
weights after ``round(f * steps)`` steps are also saved, as a checkpoint of their own, in ``weak/``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from dvac._oserror import naming_the_file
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
from dvac.bench.train.batching import chunk_indices, previous_frame_indices
from dvac.bench.train.config import (
    TrainConfig,
    ema_decay_at,
    learning_rate_at,
    weak_checkpoint_steps,
)
from dvac.records import atomic_write

if TYPE_CHECKING:  # only for the annotation; any object with the same fields works
    from dvac.bench.data import Dataset

__all__ = ["TRAIN_RESULT_FILE", "WEAK_CHECKPOINT_DIR", "TrainResult", "dataset_fingerprint", "train"]

TRAIN_RESULT_FILE = "train_result.json"
WEAK_CHECKPOINT_DIR = "weak"
"""Subdirectory of a checkpoint holding its early (weak) EMA weights, when ``weak_checkpoint_at`` is set."""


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
    if train_config.weak_checkpoint_at is not None:
        load_checkpoint(out_dir / WEAK_CHECKPOINT_DIR)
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
    weak_dir = out_dir / WEAK_CHECKPOINT_DIR
    if weak_dir.is_dir():  # a weak checkpoint of an earlier run must never pass as this run's
        shutil.rmtree(weak_dir)

    def save_weak(ema_model: FlowPolicy) -> None:
        save_checkpoint(ema_model, policy_config, weak_dir, tasks=dataset.tasks)

    previous_threads = torch.get_num_threads()
    if train_config.num_threads is not None:
        torch.set_num_threads(train_config.num_threads)
    try:
        model, loss_curve, wall_time = _optimise(
            dataset, policy_config, train_config, progress, tqdm, on_weak=save_weak
        )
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
    if train_config.weak_checkpoint_at is not None:
        document["weak_checkpoint"] = {
            "dir": WEAK_CHECKPOINT_DIR, "steps": weak_checkpoint_steps(train_config)
        }
    result_path = out_dir / TRAIN_RESULT_FILE
    with naming_the_file(result_path):  # a full disk names the file (save_checkpoint names its own)
        atomic_write(result_path, lambda temp: temp.write_text(json.dumps(document, indent=2) + "\n"))
    return result


def _optimise(
    dataset: Dataset,
    policy_config: PolicyConfig,
    train_config: TrainConfig,
    progress: bool,
    tqdm: Any,
    on_weak: Callable[[FlowPolicy], None] | None = None,
) -> tuple[FlowPolicy, list[tuple[int, float]], float]:
    """The optimisation loop; returns (EMA model, loss curve, wall seconds).

    ``on_weak(ema_model)`` is called once, right after the EMA update of step
    ``weak_checkpoint_steps(train_config)``, when that is set; it must only read the model.
    """
    weak_after = weak_checkpoint_steps(train_config) if on_weak is not None else None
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
        if weak_after is not None and step + 1 == weak_after:
            on_weak(ema_model)  # reads the weights only: no RNG, no in-place change

        interval_losses.append(loss.item())
        if len(interval_losses) == train_config.log_every or step == train_config.steps - 1:
            loss_curve.append((step, float(np.mean(interval_losses))))
            interval_losses = []
            bar.set_postfix(loss=f"{loss_curve[-1][1]:.4f}")
    wall_time = time.perf_counter() - start
    bar.close()
    return ema_model.eval(), loss_curve, wall_time
