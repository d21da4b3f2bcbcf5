"""The gate store: ``gate-<sha8>-c<C>`` methods resolved to artifact files by content, and carried to workers.

A gate method names its artifact by the first 8 hex digits of its SHA-256 (:mod:`dvac.execution.gate`).
:func:`resolve_gates` finds each named artifact among the ``*.json`` files of the directories it is given
(``--gates DIR``, then the run directory's own ``RUN_DIR/gates``), loads it into the process and returns it:

- a file counts by its content, never its name: its SHA-256 (of the artifact's canonical JSON) must start with
  the method's 8 hex digits; a JSON file of another ``format`` is not an artifact and is passed over, while
  one that claims the gate format but does not hold a valid artifact is refused, naming the file;
- a method that no file matches is refused, naming the method and every directory searched;
- two different artifacts under the same 8 hex digits are refused, naming both files (the same artifact in
  several files, e.g. ``--gates DIR`` and its copy in ``RUN_DIR/gates``, is one artifact);
- a leave-one-task-out method (``gate-<sha8>-loto-c<C>``) also loads every artifact of those directories that
  records sha8's artifact as its all-task one: each case's unit then carries the one that left its task out
  (:func:`gate_document` with the task, :func:`dvac.execution.gate.held_out_artifact`).

:func:`store_gates` copies the resolved artifacts into ``RUN_DIR/gates/<sha256>.json`` (atomically), so a run
is self-contained and resumes without ``--gates``. Work units carry the artifact's *document*, not a path
(:func:`gate_document`, :func:`load_carried_gate`): a worker process, or a Ray task on another machine,
builds the gate from what it was sent. NumPy and the standard library only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..records import atomic_write_json
from ..rundir import GATES_DIR
from .gate import (
    ALL_TASKS_KEY,
    GATE_FORMAT,
    GATE_NAME,
    GateModel,
    gate_family,
    held_out_artifact,
    holds_out,
)

__all__ = ["gate_sha8s", "find_gates", "resolve_gates", "store_gates", "gate_document", "load_carried_gate",
           "stored_documents"]


def gate_sha8s(methods: Iterable[str]) -> dict[str, list[str]]:
    """sha8 -> the gate methods among ``methods`` that name it (in their order); other methods are left out."""
    wanted: dict[str, list[str]] = {}
    for method in methods:
        m = GATE_NAME.match(str(method).strip())
        if m:
            wanted.setdefault(m.group(1), []).append(str(method).strip())
    return wanted


def _artifacts_in(directory: Path) -> Iterable[tuple[Path, GateModel]]:
    """(file, artifact) for every gate artifact among the ``*.json`` files directly in ``directory``."""
    for path in sorted(directory.glob("*.json")):
        try:
            document = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            continue  # not a JSON document: not an artifact
        if not isinstance(document, Mapping) or document.get("format") != GATE_FORMAT:
            continue
        try:  # it claims the gate format: it must hold a valid artifact
            model = GateModel.from_document(document, where=str(path))
        except (ValueError, TypeError) as err:
            raise ValueError(f"gate artifact {str(path)!r} is not a valid {GATE_FORMAT} artifact: {err}") from err
        yield path, model


def find_gates(methods: Iterable[str], dirs: Sequence[str | os.PathLike[str]]) -> dict[str, tuple[GateModel, Path]]:
    """sha8 -> (the artifact, the first file holding it) for every gate method of ``methods``; loads nothing.

    ``dirs`` are searched in order; one that does not exist is searched as empty. Raises ValueError for a
    gate method no file matches (naming it and every directory), two different artifacts under one sha8
    (naming both files), or a file of the gate format that holds no valid artifact (naming the file).
    """
    wanted = gate_sha8s(methods)
    if not wanted:
        return {}
    dirs = [Path(d) for d in dirs]
    found: dict[str, dict[str, tuple[GateModel, Path]]] = {}  # sha8 -> sha256 -> (artifact, first file)
    for directory in dirs:
        if not directory.is_dir():
            continue
        for path, model in _artifacts_in(directory):
            sha256 = model.sha256
            if sha256[:8] in wanted:
                found.setdefault(sha256[:8], {}).setdefault(sha256, (model, path))
    missing = [m for sha8, names in wanted.items() if sha8 not in found for m in names]
    if missing:
        searched = ", ".join(repr(str(d)) + ("" if d.is_dir() else " (absent)") for d in dirs) or "none"
        raise ValueError(f"no gate artifact for method(s) {missing}: no {GATE_FORMAT} file whose SHA-256 starts "
                         f"with the method's 8 hex digits in the directories searched: {searched}; give the "
                         "directory dvac fit-gate wrote them to with --gates DIR")
    out = {}
    for sha8, by_sha in found.items():
        if len(by_sha) > 1:
            (a, (_, path_a)), (b, (_, path_b)) = list(by_sha.items())[:2]
            raise ValueError(f"method(s) {wanted[sha8]}: two different gate artifacts have a SHA-256 starting with "
                             f"{sha8}: {str(path_a)!r} (sha256 {a}) and {str(path_b)!r} (sha256 {b}); a method name "
                             "must mean one artifact: move one of them out of the directories searched")
        out[sha8] = next(iter(by_sha.values()))
    return out


def resolve_gates(methods: Iterable[str], gate_dirs: Sequence[str | os.PathLike[str]] = (),
                  run_dir: str | os.PathLike[str] | None = None) -> dict[str, GateModel]:
    """Find every gate method's artifact in ``gate_dirs``, then ``RUN_DIR/gates``, and load it into the
    process (:func:`dvac.execution.gate.gate_family`); returns sha8 -> artifact. Writes nothing.

    Raises ValueError for a ``gate_dirs`` entry that is not a directory, and as :func:`find_gates` does
    (and for an artifact that differs from one loaded earlier under the same 8 hex digits).
    """
    if isinstance(gate_dirs, str | os.PathLike):
        raise ValueError(f"gate_dirs must be a sequence of directories, got gate_dirs={str(gate_dirs)!r}")
    dirs = [Path(d) for d in gate_dirs]
    for directory in dirs:
        if not directory.is_dir():
            raise ValueError(f"gate_dirs names {str(directory)!r}, which is not a directory")
    if run_dir is not None:
        dirs.append(Path(run_dir) / GATES_DIR)
    family = gate_family()
    methods = [str(m).strip() for m in methods]
    loaded = {sha8: family.add(model) for sha8, (model, _) in find_gates(methods, dirs).items()}
    loto = {m.group(1) for m in map(GATE_NAME.match, methods) if m is not None and m.group(2) is not None}
    for sha8 in sorted(loto):
        _load_left_out(loaded[sha8], dirs)
    return loaded


def _load_left_out(all_tasks: GateModel, dirs: Sequence[Path]) -> None:
    """Load every artifact of ``dirs`` fitted without one task of ``all_tasks``'s fit; ValueError for two
    different ones that leave out the same task (a task's held-out gate must be one artifact)."""
    by_task: dict[str, tuple[GateModel, Path]] = {}
    for directory in dirs:
        if not directory.is_dir():
            continue
        for path, model in _artifacts_in(directory):
            if model.provenance.get(ALL_TASKS_KEY) != all_tasks.sha256:
                continue
            task = str(model.provenance.get("left_out_task"))
            seen = by_task.setdefault(task, (model, path))
            if seen[0].sha256 != model.sha256:
                raise ValueError(f"two different artifacts of gate {all_tasks.sha256[:8]}'s fit leave out task "
                                 f"{task!r}: {str(seen[1])!r} and {str(path)!r}; keep one of them")
    for model, _ in by_task.values():
        gate_family().add(model)


def store_gates(run_dir: str | os.PathLike[str], documents: Iterable[Mapping[str, Any]]) -> list[Path]:
    """Copy each artifact ``document`` to ``RUN_DIR/gates/<sha256>.json`` (atomically; a file already there
    with that content is left as it is); returns the paths, one per distinct artifact."""
    paths: dict[str, Path] = {}
    for document in documents:
        model = GateModel.from_document(document)
        sha256 = model.sha256
        if sha256 in paths:
            continue
        path = Path(run_dir) / GATES_DIR / f"{sha256}.json"
        try:
            same = GateModel.load(path).sha256 == sha256
        except ValueError:  # absent, or not this artifact: (re)written
            same = False
        paths[sha256] = path if same else atomic_write_json(path, model.to_document())
    return list(paths.values())


def gate_document(method: str, task: str | None = None) -> dict[str, Any] | None:
    """The loaded artifact document a unit of ``method`` on ``task`` carries to its worker (a -loto gate's: the
    one that left ``task`` out); None for a method that is no gate. Raises ValueError when the gate's artifact
    is not loaded (resolve it first), or a -loto gate has no task or no artifact without it."""
    m = GATE_NAME.match(str(method).strip())
    if m is None:
        return None
    family = gate_family()
    model = family.model(m.group(1))
    if m.group(2) is None:
        return model.to_document()
    if task is None:
        raise ValueError(f"method {method!r} runs a different artifact on each task: give the unit's task")
    return held_out_artifact(model, task, family.models.values()).to_document()


def stored_documents(carried: Iterable[tuple[str, Mapping[str, Any] | None]]) -> list[Mapping[str, Any]]:
    """What a run keeps in ``RUN_DIR/gates`` for its units, from (method, carried document) pairs: each carried
    artifact, and for a -loto method also its all-task artifact (the method's name resolves through it, so a
    resume without ``--gates`` finds it there)."""
    out: list[Mapping[str, Any]] = []
    for method, document in carried:
        if document is None:
            continue
        out.append(document)
        m = GATE_NAME.match(str(method).strip())
        if m is not None and m.group(2) is not None:
            out.append(gate_family().model(m.group(1)).to_document())
    return out


def load_carried_gate(method: str, document: Mapping[str, Any], task: str | None = None) -> GateModel:
    """Load the artifact ``document`` a unit of ``method`` on ``task`` carried (in a worker); returns it.

    Raises ValueError when ``method`` is no gate method or the document's SHA-256 does not start with its 8
    hex digits (a unit carrying another artifact), or it differs from one loaded under the same digits. For a
    -loto method the artifact must belong to sha8's fit and be the one it runs on ``task``
    (:func:`~dvac.execution.gate.holds_out`), so ``task`` is required.
    """
    m = GATE_NAME.match(str(method).strip())
    if m is None:
        raise ValueError(f"a unit carries a gate artifact only for a gate-<sha8>-c<C> method, got method={method!r}")
    model = GateModel.from_document(document, where=f"the gate artifact carried by a unit of {method!r}")
    loto = m.group(2) is not None
    named = model.sha256
    if loto and model.provenance.get("left_out_task") is not None:
        named = str(model.provenance.get(ALL_TASKS_KEY, ""))  # a held-out artifact names its all-task one
    if not named.startswith(m.group(1)):
        raise ValueError(f"a unit of method {method!r} carries gate artifact sha256 {model.sha256}, which "
                         + ("is no artifact of that fit" if loto else f"does not start with {m.group(1)}"))
    if loto:
        if task is None:
            raise ValueError(f"method {method!r} runs a different artifact on each task: give the unit's task")
        if not holds_out(model, task):
            raise ValueError(f"a unit of {method!r} on task {task!r} carries gate artifact {model.sha256[:8]}, "
                             f"fitted with that task (left out: {model.provenance.get('left_out_task')!r}; tasks "
                             f"{list(model.provenance.get('tasks') or [])})")
    return gate_family().add(model)
