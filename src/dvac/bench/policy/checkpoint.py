"""FlowPolicy checkpoints: save/load as safetensors weights + a JSON config, never pickle.

A checkpoint is a directory holding ``model.safetensors`` (the weights and normalization buffers)
and ``config.json`` (the format tag, the :class:`PolicyConfig` and the training data's task names),
each written atomically; ``config.json`` goes last, so its presence means the weights are complete.
A failed write (a full disk) raises an OSError naming the file, never a half-written checkpoint.
"""

from __future__ import annotations

import errno
import json
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dvac._oserror import naming_the_file
from dvac.bench.policy.config import PolicyConfig
from dvac.bench.policy.network import FlowPolicy
from dvac.records import atomic_write

__all__ = [
    "CHECKPOINT_CONFIG_FILE",
    "CHECKPOINT_WEIGHTS_FILE",
    "CheckpointError",
    "checkpoint_tasks",
    "load_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_WEIGHTS_FILE = "model.safetensors"
CHECKPOINT_CONFIG_FILE = "config.json"
_CHECKPOINT_FORMAT = "dvac.bench.FlowPolicy/1"


class CheckpointError(ValueError):
    """A checkpoint exists but cannot be read (corrupt, truncated, or from another model)."""


def save_checkpoint(
    model: FlowPolicy,
    config: PolicyConfig,
    path: str | os.PathLike,
    *,
    tasks: Sequence[str] | None = None,
) -> Path:
    """Save ``model`` (weights + normalization buffers) and ``config`` into directory ``path``.

    Writes ``model.safetensors`` and then ``config.json``, each atomically (temp file +
    ``os.replace``); ``config.json`` goes last, so its presence means the weights are complete.
    ``tasks`` (the training data's task names: task id i is ``tasks[i]``) is stored in
    ``config.json`` under ``"tasks"``, so that an evaluator can map a task name to the id a
    multi-task model was trained with; read it back with :func:`checkpoint_tasks`.

    Returns:
        The checkpoint directory.

    Raises:
        OSError: a file could not be written (a full disk, no permission); it names the file.
    """
    if not isinstance(model, FlowPolicy):
        raise ValueError(f"model must be a FlowPolicy, got {type(model).__name__}")
    if config != model.config:
        raise ValueError(f"config must equal model.config ({model.config}), got {config}")
    if tasks is not None:
        tasks = list(tasks)
        if not all(isinstance(task, str) for task in tasks):
            raise ValueError(f"tasks must be a sequence of str, got {tasks!r}")
        if config.num_tasks > 1 and len(tasks) != config.num_tasks:
            raise ValueError(
                f"tasks must name num_tasks={config.num_tasks} tasks, got {len(tasks)}: {tasks}"
            )
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {
        name: tensor.detach().cpu().contiguous() for name, tensor in model.state_dict().items()
    }
    weights_path = directory / CHECKPOINT_WEIGHTS_FILE
    with naming_the_file(weights_path):
        atomic_write(weights_path, lambda temp: _save_weights(tensors, temp, weights_path))
    document = {"format": _CHECKPOINT_FORMAT, "policy_config": config.to_dict(), "tasks": tasks}
    config_path = directory / CHECKPOINT_CONFIG_FILE
    with naming_the_file(config_path):
        atomic_write(
            config_path,
            lambda temp: temp.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n"),
        )
    return directory


_OS_ERROR_CODE = re.compile(r"\(os error (\d+)\)|\bcode: (\d+)")
"""The system's error number in a safetensors message: "... (os error 28)" (as safetensors 0.8 words it)
or "Os { code: 28, ... }" (Rust's Debug form of the same error)."""


def _save_weights(tensors: dict[str, Any], temp: Path, weights_path: Path) -> None:
    """``safetensors.torch.save_file`` into ``temp``; a failure is an OSError naming ``weights_path``.

    safetensors raises ``SafetensorError``, which is not an OSError, even for a full disk: the command
    line would print a traceback. Its errno is parsed from the message (EIO where it holds none).
    """
    from safetensors import SafetensorError
    from safetensors.torch import save_file

    try:
        save_file(tensors, str(temp), metadata={"format": _CHECKPOINT_FORMAT})
    except SafetensorError as error:
        found = _OS_ERROR_CODE.search(str(error))
        code = int(found.group(1) or found.group(2)) if found else None
        reason = os.strerror(code) if code is not None else str(error)
        raise OSError(code if code is not None else errno.EIO, reason, str(weights_path)) from error


def _checkpoint_paths(path: str | os.PathLike) -> tuple[Path, Path, Path]:
    """(directory, weights file, config file) of a checkpoint given its directory or weights file."""
    directory = Path(path)
    if directory.name == CHECKPOINT_WEIGHTS_FILE:
        directory = directory.parent
    return directory, directory / CHECKPOINT_WEIGHTS_FILE, directory / CHECKPOINT_CONFIG_FILE


def _read_checkpoint_document(directory: Path, config_path: Path) -> dict[str, Any]:
    """The parsed ``config.json``; FileNotFoundError / CheckpointError naming the path."""
    if not config_path.is_file():
        raise FileNotFoundError(f"no FlowPolicy checkpoint at {directory}: missing {config_path}")
    try:
        document = json.loads(config_path.read_text())
        found = document.get("format") if isinstance(document, dict) else type(document).__name__
        if found != _CHECKPOINT_FORMAT:
            raise ValueError(f"format is {found!r}, expected {_CHECKPOINT_FORMAT!r}")
    except ValueError as error:  # json.JSONDecodeError is a ValueError
        raise CheckpointError(f"corrupt checkpoint config {config_path}: {error}") from error
    return document


def checkpoint_tasks(path: str | os.PathLike) -> tuple[str, ...] | None:
    """Task names stored with a checkpoint (task id i is the i-th name), or None if none were."""
    directory, _, config_path = _checkpoint_paths(path)
    tasks = _read_checkpoint_document(directory, config_path).get("tasks")
    return None if tasks is None else tuple(tasks)


def load_checkpoint(path: str | os.PathLike) -> FlowPolicy:
    """Load a :class:`FlowPolicy` saved by :func:`save_checkpoint` (in eval mode, on the CPU).

    Args:
        path: the checkpoint directory (or its ``model.safetensors`` file).

    Raises:
        FileNotFoundError: the directory or one of its two files is missing (names the path).
        CheckpointError: a file is corrupt or does not match the config (names the path).
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    directory, weights_path, config_path = _checkpoint_paths(path)
    for required in (weights_path, config_path):
        if not required.is_file():
            raise FileNotFoundError(f"no FlowPolicy checkpoint at {directory}: missing {required}")
    document = _read_checkpoint_document(directory, config_path)
    try:
        config = PolicyConfig.from_dict(document["policy_config"])
    except (ValueError, KeyError, TypeError) as error:
        raise CheckpointError(f"corrupt checkpoint config {config_path}: {error}") from error

    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"corrupt checkpoint weights {weights_path}: {error}") from error

    model = FlowPolicy(config)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as error:
        raise CheckpointError(
            f"checkpoint weights {weights_path} do not match its config {config_path}: {error}"
        ) from error
    return model.eval()
