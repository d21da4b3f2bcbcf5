"""The run directory's schema: its layout, the unit key, the plan (``run.json``), the summary writer, the lock.

Every producer and reader of a run directory goes through this module: the benchmark's evaluation, ``dvac
eval``, :class:`dvac.recording.TraceRecorder`, the analysis and report, the progress bar and the CLI. So a
unit, its file and the format version mean one thing everywhere. NumPy-free (standard library only)::

    RUN_DIR/
      .lock                                         held (flock) by the one process writing the run
      run.json                                      the plan: kind, preset, config, versions, planned units
      episodes/<task>__<condition>__<method>.jsonl  one finished episode per line (training seed 0)
      episodes/<task>__<condition>__<method>__s<N>.jsonl                        (training seed N >= 1)
      gates/<sha256>.json                           the gate artifacts its gate-<sha8>-c<C> methods ran
      summary.json, analysis.json, report.md, report.html, figures/   (derived; rewritten by dvac report)

A *unit* is (task, condition, method, training seed): one policy, one case, one strategy; its episodes
share one JSON-lines file. A run's ``kind`` says what wrote it: ``"bench"`` (``dvac bench``), ``"eval"``
(``dvac eval``) or ``"trace"`` (a :class:`~dvac.recording.TraceRecorder`); a writer of one kind refuses a
directory that holds another kind, since it would change that run's plan and mix its results.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from .records import atomic_write_json

__all__ = [
    "FORMAT_VERSION",
    "RUN_FILE",
    "EPISODES_DIR",
    "GATES_DIR",
    "SUMMARY_FILE",
    "ANALYSIS_FILE",
    "LOCK_FILE",
    "RUN_KINDS",
    "check_name",
    "UnitKey",
    "PlannedUnit",
    "Plan",
    "episodes_path",
    "write_plan",
    "read_plan",
    "check_kind",
    "write_summary",
    "RunDirLocked",
    "lock_run_dir",
]

FORMAT_VERSION = 1
"""The run-directory format written and read (``run.json``'s ``format_version``)."""
RUN_FILE = "run.json"
EPISODES_DIR = "episodes"
GATES_DIR = "gates"
"""Copies of the gate artifacts a run's gate methods ran, each named by its SHA-256 (dvac.execution.gate_store)."""
SUMMARY_FILE = "summary.json"
ANALYSIS_FILE = "analysis.json"
LOCK_FILE = ".lock"
RUN_KINDS = ("bench", "eval", "trace")
"""What wrote a run directory: ``dvac bench``, ``dvac eval`` or a trace recorder."""

_SEED_SUFFIX = re.compile(r"^s(\d+)$")


def check_name(param: str, value: Any) -> str:
    """A task, condition or method name that can be part of a file name (no ``__``, no path separator)."""
    if not isinstance(value, str) or not value or "__" in value or "/" in value or os.sep in value:
        raise ValueError(f"{param} must be a non-empty string without '__' or '/' (it names a file), "
                         f"got {param}={value!r}")
    return value


class UnitKey(NamedTuple):
    """One unit of a run: (task, condition, method, train_seed); its episodes share one JSON-lines file."""

    task: str
    condition: str
    method: str
    train_seed: int = 0
    """The training seed of the policy (a run with several training seeds has one unit per seed)."""

    @property
    def stem(self) -> str:
        """``<task>__<condition>__<method>``, with ``__s<train_seed>`` for training seeds >= 1."""
        suffix = f"__s{self.train_seed}" if self.train_seed else ""
        return f"{self.task}__{self.condition}__{self.method}{suffix}"

    @property
    def filename(self) -> str:
        return f"{self.stem}.jsonl"

    @property
    def case(self) -> tuple[str, str, int]:
        """(task, condition, train_seed): the unit without its method (one policy on one case)."""
        return (self.task, self.condition, self.train_seed)

    @classmethod
    def from_filename(cls, name: str) -> UnitKey | None:
        """The key an episode file's name encodes, or None when it is not ``<task>__<condition>__<method>[__sN].jsonl``."""
        if not name.endswith(".jsonl"):
            return None
        parts = name[: -len(".jsonl")].split("__")
        if len(parts) == 4 and (match := _SEED_SUFFIX.match(parts[3])) and int(match.group(1)) >= 1 \
                and match.group(1) == str(int(match.group(1))):
            return cls(parts[0], parts[1], parts[2], int(match.group(1)))
        if len(parts) == 3 and all(parts):
            return cls(*parts)
        return None


def episodes_path(run_dir: str | os.PathLike, key: UnitKey) -> Path:
    """``RUN_DIR/episodes/<key.filename>``: where a unit's episodes are appended."""
    return Path(run_dir) / EPISODES_DIR / key.filename


@dataclass(frozen=True)
class PlannedUnit:
    """A unit a run plans to evaluate, with the episode seeds it plans, in order."""

    key: UnitKey
    seeds: tuple[int, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"task": self.key.task, "condition": self.key.condition, "method": self.key.method,
                "seeds": list(self.seeds), "train_seed": self.key.train_seed}


@dataclass(frozen=True)
class Plan:
    """``run.json``, parsed and validated."""

    path: Path
    kind: str
    """One of :data:`RUN_KINDS`."""
    preset: str
    config: Mapping[str, Any]
    versions: Mapping[str, Any]
    units: tuple[PlannedUnit, ...]
    """Planned units; empty for a trace recording (it plans nothing: every episode file found is loaded)."""
    document: Mapping[str, Any] = field(repr=False)
    """The whole JSON object (timings, status and other fields a writer adds)."""

    def get_float(self, name: str) -> float | None:
        """A numeric field, None when absent or null; ValueError naming the file and field otherwise."""
        value = self.document.get(name)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{self.path}: {name} must be a number or null, got {name}={value!r}")
        return float(value)


def write_plan(
    run_dir: str | os.PathLike,
    *,
    kind: str,
    preset: str,
    config: Mapping[str, Any],
    versions: Mapping[str, Any],
    units: Sequence[PlannedUnit],
    **fields: Any,
) -> Path:
    """Write ``run.json`` atomically: the format version, ``kind``, preset, config, versions, planned units
    and any other ``fields`` (timings, status). Callers write it only once every check of the run passed."""
    if kind not in RUN_KINDS:
        raise ValueError(f"kind must be one of {RUN_KINDS}, got kind={kind!r}")
    keys = [unit.key for unit in units]
    if len(set(keys)) != len(keys):
        raise ValueError("a plan must not list a unit twice")
    return atomic_write_json(Path(run_dir) / RUN_FILE, {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "preset": preset,
        "config": dict(config),
        "versions": dict(versions),
        "expected_units": [unit.to_dict() for unit in units],
        **fields,
    })


def _kind_of(document: Mapping[str, Any]) -> str:
    """The run's kind; files written before ``kind`` was recorded are told apart by their preset name."""
    kind = document.get("kind")
    if kind is not None:
        return kind
    preset = document.get("preset")
    return "trace" if preset == "trace" else "eval" if preset == "eval" else "bench"


def _int(path: Path, where: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{path}: {where} must be an integer, got {value!r}")
    return value


def read_plan(run_dir: str | os.PathLike) -> Plan:
    """Parse and validate ``RUN_DIR/run.json``.

    Raises:
        FileNotFoundError: no such directory, or no ``run.json`` in it.
        ValueError: invalid JSON, another ``format_version``, or a malformed field (one line naming the
            file and the field).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run directory not found: run_dir={str(run_dir)!r}")
    path = run_dir / RUN_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {str(run_dir)!r} is not a benchmark run directory")
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: invalid JSON: {getattr(exc, 'msg', exc)}") from exc
    if not isinstance(document, Mapping):
        raise ValueError(f"{path}: must hold a JSON object")
    version = document.get("format_version")
    if version != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version={version!r} is not supported "
                         f"(this dvac reads format_version={FORMAT_VERSION})")
    kind = _kind_of(document)
    if kind not in RUN_KINDS:
        raise ValueError(f"{path}: kind must be one of {RUN_KINDS}, got kind={kind!r}")
    for name in ("config", "versions"):
        if not isinstance(document.get(name, {}), Mapping):
            raise ValueError(f"{path}: {name} must be a JSON object, got {name}={document.get(name)!r}")
    raw_units = document.get("expected_units", [])
    if not isinstance(raw_units, list):
        raise ValueError(f"{path}: expected_units must be a list, got {raw_units!r}")
    units = []
    for i, unit in enumerate(raw_units):
        where = f"expected_units[{i}]"
        if not isinstance(unit, Mapping):
            raise ValueError(f"{path}: {where} must be an object, got {unit!r}")
        absent = [name for name in ("task", "condition", "method", "seeds") if name not in unit]
        if absent:
            raise ValueError(f"{path}: {where} lacks field(s) {absent}")
        names = [unit[name] for name in ("task", "condition", "method")]
        for name, value in zip(("task", "condition", "method"), names, strict=True):
            if not isinstance(value, str) or not value:
                raise ValueError(f"{path}: {where}.{name} must be a non-empty string, got {value!r}")
        seeds = unit["seeds"]
        if not isinstance(seeds, list):
            raise ValueError(f"{path}: {where}.seeds must be a list of integers, got {seeds!r}")
        seeds = tuple(_int(path, f"{where}.seeds[{j}]", s) for j, s in enumerate(seeds))
        train_seed = _int(path, f"{where}.train_seed", unit.get("train_seed", 0))
        if train_seed < 0:
            raise ValueError(f"{path}: {where}.train_seed must be >= 0, got {train_seed}")
        units.append(PlannedUnit(UnitKey(*names, train_seed), seeds))
    if len({u.key for u in units}) != len(units):
        raise ValueError(f"{path}: expected_units lists a unit twice")
    preset = document.get("preset", "")
    return Plan(path=path, kind=kind, preset=str(preset), config=dict(document.get("config", {})),
                versions=dict(document.get("versions", {})), units=tuple(units), document=dict(document))


def check_kind(run_dir: str | os.PathLike, kind: str, *, way_out: str) -> Plan | None:
    """Refuse (ValueError, one line) a directory whose ``run.json`` was written by another kind of run.

    Returns the existing plan (None when there is none). ``way_out`` ends the message (what to do instead).
    A directory with episode files but no ``run.json`` is refused too: what wrote them is unknown.
    """
    run_dir = Path(run_dir)
    if not (run_dir / RUN_FILE).is_file():
        episodes = run_dir / EPISODES_DIR
        if episodes.is_dir() and any(episodes.glob("*.jsonl")):
            raise ValueError(f"{str(run_dir)!r} holds episode files but no {RUN_FILE}, so what wrote them is "
                             f"unknown; {way_out}")
        return None
    plan = read_plan(run_dir)
    if plan.kind != kind:
        raise ValueError(f"{str(run_dir)!r} holds a {plan.kind} run ({plan.path}), not a {kind} run: writing "
                         f"into it would change its plan and mix its results; {way_out}")
    return plan


def write_summary(run_dir: str | os.PathLike, summary: Mapping[str, Any]) -> Path:
    """Write ``RUN_DIR/summary.json`` (strict JSON, atomically): the one writer of that file."""
    return atomic_write_json(Path(run_dir) / SUMMARY_FILE, summary)


class RunDirLocked(RuntimeError):
    """Another process holds the run directory's lock."""


@contextlib.contextmanager
def lock_run_dir(run_dir: str | os.PathLike) -> Iterator[Path]:
    """Hold ``RUN_DIR/.lock`` (exclusive, non-blocking ``flock``) for the ``with`` block.

    One writer at a time: ``dvac eval``, ``dvac bench`` and a trace recorder hold it while they write. A
    second process asking for the same directory is refused at once with one line; the kernel drops the
    lock when its holder exits however it exits (``kill -9`` included), so a dead run never blocks a rerun.
    Advisory: it stops other dvac writers, not other programs, and needs a file system with working
    ``flock`` (local disks do; some network file systems do not). Where ``fcntl`` is missing it is a no-op.

    Creates the directory. Raises ValueError when it cannot be created or written, and
    :class:`RunDirLocked` (one line, with the holder's pid) when another process holds it.
    """
    run_dir = Path(run_dir)
    path = run_dir / LOCK_FILE
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        handle = open(path, "a+")  # noqa: SIM115 - held for the whole block
    except OSError as err:
        raise ValueError(f"run directory {str(run_dir)!r} is not writable: {err.strerror or err}") from err
    try:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock
            yield run_dir
            return
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            raise RunDirLocked(
                f"run directory {str(run_dir)!r} is in use by another dvac process (pid {holder}, lock {path}); "
                "wait for it to finish, or use another directory"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        yield run_dir
    finally:
        handle.close()  # closing the file releases the lock
