"""Crash-safe result files and the one episode-record schema: atomic JSON writes, append-only JSON lines.

An evaluation appends one line per finished episode and fsyncs it, so a Ctrl-C or ``kill -9`` loses at
most the episode in flight. A write cut off mid-line leaves a torn last line: readers ignore it and the
next writer truncates it before appending, so no episode is lost or counted twice.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "atomic_write",
    "atomic_write_json",
    "atomic_write_text",
    "to_jsonable",
    "package_versions",
    "append_jsonl",
    "read_jsonl",
    "repair_jsonl",
    "EPISODE_FIELDS",
    "episode_record",
    "trace_entry",
    "write_episodes",
]


def package_versions(names: Iterable[str]) -> dict[str, str]:
    """Python's and each named distribution's version ("not installed" when absent), for provenance."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    versions = {"python": platform.python_version()}
    for name in names:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(temp_path)`` on a temporary file beside ``path``, then rename it onto ``path``.

    Readers see the old file or the complete new one, never a partial write. The result gets ordinary
    (umask) permissions: ``mkstemp`` creates owner-only files, and results are meant to be shared. A failed
    write that does not say which file (a full disk) is re-raised naming ``path``.
    """
    from ._oserror import naming_the_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        with naming_the_file(path):
            write(tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def to_jsonable(value: Any) -> Any:
    """Recursively convert NumPy scalars/arrays, tuples and paths to JSON types; nan and inf become null."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Atomically write ``obj`` as strict, indented JSON (NaN and infinities are written as null)."""
    return atomic_write_text(path, json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")


def repair_jsonl(path: str | os.PathLike) -> int:
    """Truncate a torn (unterminated) last line; returns the number of bytes removed."""
    path = Path(path)
    if not path.exists():
        return 0
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return 0
    keep = data.rfind(b"\n") + 1
    with open(path, "r+b") as f:
        f.truncate(keep)
        f.flush()
        os.fsync(f.fileno())
    return len(data) - keep


def append_jsonl(path: str | os.PathLike, records: Iterable[dict[str, Any]]) -> None:
    """Append records as JSON lines and fsync; a torn last line from an earlier crash is cut first."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    repair_jsonl(path)
    with open(path, "a") as f:
        for rec in records:
            f.write(json.dumps(rec, separators=(",", ":")) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | os.PathLike, *, on_torn: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """All complete records of a JSON-lines file ([] if it does not exist); a torn last line is skipped.

    Args:
        path: the file.
        on_torn: called with the line number of an unterminated (torn) last line, e.g. to note it.

    Raises:
        ValueError: a complete line (one that ends in a newline) is not valid JSON: the file is corrupt.
    """
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text(encoding="utf-8").split("\n")
    if lines[-1] and on_torn is not None:  # an unterminated last line is an interrupted write, not data
        on_torn(len(lines))
    out = []
    for number, line in enumerate(lines[:-1], start=1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{number}: invalid JSON in a complete line ({err.msg}); the file is corrupt") from err
    return out


# --------------------------------------------------------------------------------------------------
# The episode record: one JSON line per finished episode, written by the benchmark's evaluation and by
# every other producer of episodes (test fixtures, trace recorders), always through these functions.
# --------------------------------------------------------------------------------------------------

EPISODE_FIELDS = (
    "task", "condition", "method", "strategy", "seed", "success", "steps", "steps_to_success",
    "policy_calls", "nfe", "exec_lengths", "inference_time_s", "sim_time_s", "chunk_size",
    "operating", "trace",
)
"""Fields every episode record carries (readers refuse a record without one of them)."""


def trace_entry(*, step: int, n_exec: int, tau: float | None, v_total: float | None,
                variance: Iterable[float] | None, **extra: Any) -> dict[str, Any]:
    """One policy call of an episode: the step it was planned at, N_exec, tau, V_total and V(0..H-1).

    A non-finite tau (a rule with no window yet) is written as null; ``variance`` as float64 reprs,
    which round-trip exactly. ``extra`` holds strategy-specific signals (spreads, speeds, ...).
    """
    tau_value = None if tau is None or not math.isfinite(float(tau)) else float(tau)
    return {
        "step": int(step),
        "n_exec": int(n_exec),
        "tau": tau_value,
        "v_total": None if v_total is None else float(v_total),
        "variance": [float(v) for v in (variance if variance is not None else [])],
        **to_jsonable(extra),
    }


def episode_record(
    *,
    task: str,
    condition: str,
    method: str,
    strategy: Mapping[str, Any],
    seed: int,
    success: bool,
    steps: int,
    steps_to_success: int | None,
    policy_calls: int,
    nfe: int,
    exec_lengths: Iterable[int],
    inference_time_s: float,
    sim_time_s: float,
    chunk_size: int,
    operating: Iterable[int],
    trace: Iterable[Mapping[str, Any]],
    **extra: Any,
) -> dict[str, Any]:
    """The JSON object of one finished episode (see :data:`EPISODE_FIELDS`); ``extra`` fields follow them.

    ``trace`` entries are the dicts of :func:`trace_entry`; ``operating`` is one 0/1 phase label per step.
    ``exec_lengths``: one entry per adopted chunk (``policy_calls`` of them), the actions actually executed
    from it: the episode's end cuts the last one (so they sum to ``steps``), and under latency a chunk still
    in flight at the end has 0; a query whose chunk was not adopted (a shadow query) has no entry. A trace
    entry's ``n_exec`` is what the strategy *decided* at that call: the actions queued from its chunk (0 when
    not adopted), not cut by the episode's end.
    """
    record = {
        "task": str(task),
        "condition": str(condition),
        "method": str(method),
        "strategy": to_jsonable(dict(strategy)),
        "seed": int(seed),
        "success": bool(success),
        "steps": int(steps),
        "steps_to_success": None if steps_to_success is None else int(steps_to_success),
        "policy_calls": int(policy_calls),
        "nfe": int(nfe),
        "exec_lengths": [int(n) for n in exec_lengths],
        "inference_time_s": float(inference_time_s),
        "sim_time_s": float(sim_time_s),
        "chunk_size": int(chunk_size),
        "operating": [int(x) for x in operating],
        "trace": [dict(entry) for entry in trace],
    }
    clash = sorted(set(extra) & set(record))
    if clash:
        raise ValueError(f"extra episode fields must not repeat the schema's own fields, got {clash}")
    record.update(to_jsonable(extra))
    return record


def write_episodes(path: str | os.PathLike, records: Iterable[Mapping[str, Any]]) -> None:
    """Append finished episode records (from :func:`episode_record`) to a JSON-lines file, fsynced."""
    checked = []
    for rec in records:
        absent = [name for name in EPISODE_FIELDS if name not in rec]
        if absent:
            raise ValueError(f"an episode record lacks field(s) {absent}; build it with episode_record()")
        checked.append(dict(rec))
    append_jsonl(path, checked)


# --------------------------------------------------------------------------------------------------
# Fingerprints: what produced a result, so that a resume never passes stale records off as new ones.
# --------------------------------------------------------------------------------------------------


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB blocks)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def canonical_json(value: Any) -> Any:
    """``value`` as it reads back from a JSON file (tuples become lists, NumPy scalars numbers, nan null)."""
    return json.loads(json.dumps(to_jsonable(value), allow_nan=False))


def first_difference(recorded: Any, current: Any, prefix: str = "") -> tuple[str, Any, Any] | None:
    """The first field (dotted path, in ``current``'s key order) where two JSON values differ, or None.

    Returns ``(field, recorded value, current value)``; a field absent on one side reads as None there.
    Both sides are compared in their JSON form (see :func:`canonical_json`).
    """
    if prefix == "":
        recorded, current = canonical_json(recorded), canonical_json(current)
    if isinstance(recorded, dict) and isinstance(current, dict):
        for key in [*current, *(k for k in recorded if k not in current)]:
            found = first_difference(recorded.get(key), current.get(key), f"{prefix}{key}.")
            if found is not None:
                return found
        return None
    if recorded == current:
        return None
    return (prefix.rstrip(".") or "value"), recorded, current


def short_json(value: Any, width: int = 40) -> str:
    """A JSON value as compact text, cut to ``width`` characters for a one-line message."""
    text = json.dumps(value, separators=(",", ":"))
    return text if len(text) <= width else text[: width - 3] + "..."


__all__ += ["file_sha256", "canonical_json", "first_difference", "short_json"]
