"""Fingerprinted episodes: a resume never passes stale records off as new ones.

(The run directory's lock and layout are :mod:`dvac.rundir`'s.) Every episode record carries
``fingerprint``: everything that decides its numbers (the
checkpoint's weights hash and config, the chunk policy's settings, task, condition, method and strategy,
the :class:`~dvac.bench.evaluate.EvalConfig` without ``num_envs``, the environment config, the training
seed, and the dvac / MetaWorld / MuJoCo / torch / NumPy versions). A resume reuses recorded episodes only
when their fingerprint equals the new one; otherwise it refuses with one line naming the first differing
field, so a stale episode is never reported as a new one. The fingerprint is stored per record rather
than in a separate header: the JSON-lines file stays the single, append-only, crash-safe source, and a
record is self-describing wherever it is copied.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dvac._validate import is_int, is_real
from dvac.records import (
    EPISODE_FIELDS,
    canonical_json,
    file_sha256,
    first_difference,
    package_versions,
    short_json,
)

__all__ = [
    "FINGERPRINT_VERSION",
    "StaleEpisodesError",
    "checkpoint_document",
    "check_checkpoint",
    "weights_sha256",
    "episode_fingerprint",
    "check_recorded",
]

FINGERPRINT_VERSION = 1
"""Bumped when the fingerprint's content changes (records of another version are not reused)."""
FINGERPRINT_PACKAGES = ("dvac", "metaworld", "mujoco", "torch", "numpy")
"""Packages whose versions are part of the fingerprint (each can change an episode's numbers)."""


class StaleEpisodesError(ValueError):
    """Recorded episodes were made by something else than what is being run now."""


def checkpoint_document(checkpoint: str | os.PathLike) -> dict[str, Any]:
    """A checkpoint's ``config.json`` (its ``policy_config`` and ``tasks``), read without importing torch."""
    path = Path(checkpoint) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(checkpoint)!r} not found (expected {path})")
    try:
        document = json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"corrupt checkpoint config {path}: {err}") from err
    if not isinstance(document, dict) or not isinstance(document.get("policy_config"), dict):
        raise ValueError(f"corrupt checkpoint config {path}: no policy_config")
    return document


_HASHES: dict[tuple[str, int, int], str] = {}


def _weights(checkpoint: str | os.PathLike) -> tuple[Path, os.stat_result]:
    """The checkpoint's ``model.safetensors`` and its stat; FileNotFoundError naming it when it is missing."""
    path = Path(checkpoint) / "model.safetensors"
    try:
        return path, path.stat()
    except FileNotFoundError:
        raise FileNotFoundError(f"checkpoint {str(checkpoint)!r} has no weights (expected {path})") from None


def check_checkpoint(checkpoint: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's config document, once its weights file has been opened and its tensors listed (no
    torch): a corrupt checkpoint is refused before a run writes anything, not in a worker after the plan."""
    from safetensors import safe_open

    document = checkpoint_document(checkpoint)
    path, _ = _weights(checkpoint)
    try:
        with safe_open(str(path), framework="np") as handle:
            if not list(handle.keys()):
                raise ValueError("no tensors")
    except Exception as err:  # safetensors raises its own error type for a corrupt header
        raise ValueError(f"corrupt checkpoint weights {path}: {err}") from err
    return document


def weights_sha256(checkpoint: str | os.PathLike) -> str:
    """SHA-256 of ``model.safetensors``, computed once per file state (path, size, mtime) and process."""
    path, stat = _weights(checkpoint)
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key not in _HASHES:
        _HASHES[key] = file_sha256(path)
    return _HASHES[key]


def episode_fingerprint(
    *,
    checkpoint: str | os.PathLike,
    chunk_policy: Mapping[str, Any],
    task: str,
    condition: str,
    method: str,
    strategy: Mapping[str, Any],
    eval_config: Mapping[str, Any],
    env_config: Mapping[str, Any],
    train_seed: int,
) -> dict[str, Any]:
    """The fingerprint stored with every episode of a unit (plain JSON, see the module docstring).

    ``eval_config`` must not hold ``num_envs`` (batching does not change an episode's numbers).
    """
    if "num_envs" in eval_config:
        raise ValueError("eval_config must not hold num_envs: outcomes do not depend on batching")
    document = checkpoint_document(checkpoint)
    return canonical_json({
        "version": FINGERPRINT_VERSION,
        "weights_sha256": weights_sha256(checkpoint),
        "policy_config": document["policy_config"],
        "checkpoint_tasks": document.get("tasks"),
        "task": task,
        "condition": condition,
        "method": method,
        "strategy": dict(strategy),
        "eval": dict(eval_config),
        "env": dict(env_config),
        "chunk_policy": dict(chunk_policy),
        "train_seed": int(train_seed),
        "versions": {k: v for k, v in package_versions(FINGERPRINT_PACKAGES).items() if k != "python"},
    })




_RESUME_FIELDS = {
    "seed": (is_int, "an integer"),
    "success": (lambda value: isinstance(value, bool), "true or false"),
    "policy_calls": (is_int, "an integer"),
    "inference_time_s": (is_real, "a number"),
}
"""What a resume reads from a recorded episode (its seed and outcome, the run manifest's latency): the check
of each field's type and its wording."""


def _record_lines(path: str | os.PathLike, count: int) -> list[int] | None:
    """The line number of each of the ``count`` records ``read_jsonl(path)`` returned (it skips blank lines).

    None when the file no longer holds that many records (then records are counted instead).
    """
    try:
        lines = Path(path).read_text(encoding="utf-8").split("\n")
    except (OSError, UnicodeDecodeError):
        return None
    numbers = [number for number, line in enumerate(lines[:-1], start=1) if line.strip()]
    return numbers if len(numbers) == count else None


def _check_shape(path: str | os.PathLike, records: Sequence[Any]) -> None:
    """ValueError naming the file, the line and the field of the first record a resume could not read."""
    for index, record in enumerate(records):
        if not isinstance(record, Mapping):
            problem = f"an episode record must be a JSON object, got {type(record).__name__} {short_json(record)}"
        else:
            absent = [name for name in EPISODE_FIELDS if name not in record]
            wrong = [name for name, (ok, _) in _RESUME_FIELDS.items() if name in record and not ok(record[name])]
            if absent:
                problem = f"episode record lacks field {absent[0]!r}" + (
                    f" (and {len(absent) - 1} more: {absent[1:]})" if len(absent) > 1 else "")
            elif wrong:
                name = wrong[0]
                problem = f"field {name!r} must be {_RESUME_FIELDS[name][1]}, got {name}={short_json(record[name])}"
            else:
                continue
        lines = _record_lines(path, len(records))
        where = f"{path}:{lines[index]}" if lines is not None else f"{path}: record {index + 1}"
        raise ValueError(f"{where}: {problem}; the file is corrupt: fix or delete that line, or pass --redo to "
                         "discard the recorded episodes and run them again")


def check_recorded(path: str | os.PathLike, records: Sequence[Mapping[str, Any]], fingerprint: Mapping[str, Any]) -> None:
    """Refuse (one line) recorded episodes a resume must not reuse.

    ValueError naming the file, the line and the field when a record is not a JSON object, lacks an
    episode field or holds a seed, outcome or cost of the wrong type (the resume reads them);
    :class:`StaleEpisodesError` when any record's fingerprint differs from ``fingerprint``.
    """
    _check_shape(path, records)
    stale = [r for r in records if first_difference(r.get("fingerprint"), fingerprint) is not None]
    if not stale:
        return
    ways_out = "use a new --run-dir, or --redo to discard them and run again"
    recorded = stale[0].get("fingerprint")
    if not isinstance(recorded, Mapping):
        raise StaleEpisodesError(
            f"{path} holds {len(stale)} episode(s) without a fingerprint (recorded by an older dvac), which "
            f"cannot be checked against this run; {ways_out}"
        )
    field, old, new = first_difference(recorded, fingerprint)
    raise StaleEpisodesError(
        f"{path} holds {len(stale)} episode(s) recorded with a different {field} "
        f"(recorded {short_json(old)}, now {short_json(new)}); {ways_out}"
    )
