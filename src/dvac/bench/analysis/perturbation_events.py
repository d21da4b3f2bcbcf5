"""Episode records' displacements and call adoption, parsed for :mod:`dvac.bench.analysis.reaction`.

:class:`~dvac.bench.analysis.run.Episode` keeps neither an episode record's ``perturbation`` field
(the displacements applied: ``step``, ``scheduled_step``, ``displacement``, ``body``, ...; see
:class:`dvac.bench.envs.perturbations.PerturbationRecord`) nor which trace entries were executed
(``adopted``) and from which index (``offset``, under latency); this module reads them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvac.bench.analysis.run import Run
from dvac.records import read_jsonl
from dvac.rundir import UnitKey, episodes_path

__all__ = ["EventKey", "PerturbationEvent", "EpisodeExtras", "parse_events", "parse_extras", "load_perturbations"]

EventKey = tuple[UnitKey, int]
"""``(unit, seed)``: one episode of a run."""


@dataclass(frozen=True, eq=False)
class EpisodeExtras:
    """What :class:`~dvac.bench.analysis.run.Episode` does not keep: displacements and call adoption."""

    events: tuple[PerturbationEvent, ...] = ()
    adopted: np.ndarray | None = None
    """``(C,)`` bool per trace entry: its chunk was executed (None: every one was)."""
    offset: np.ndarray | None = None
    """``(C,)`` int per trace entry: the chunk's first executed index under latency (None: all 0)."""


@dataclass(frozen=True)
class PerturbationEvent:
    """One displacement applied in an episode (a parsed ``perturbation`` entry)."""

    step: int
    """Step at whose start it was applied."""
    scheduled_step: int
    """Step the schedule drew (``step`` is later when the gripper was touching the object)."""
    displacement: tuple[float, float, float]
    """World-frame displacement (metres)."""
    body: str
    """The displaced body (``"goal"`` for goal-only displacements)."""
    direction_rank: int = 0
    """0 when the scheduled direction was used."""

    @property
    def as_scheduled(self) -> bool:
        return self.step == self.scheduled_step and self.direction_rank == 0

    def signature(self) -> tuple[int, tuple[float, float, float], str]:
        """What must agree across methods on one seed: step, displacement and body."""
        return (self.step, self.displacement, self.body)


def parse_events(value: Any, *, where: str = "record") -> tuple[PerturbationEvent, ...]:
    """The displacements of one episode record's ``perturbation`` field, in step order.

    Accepts the list the evaluation writes, ``None`` or ``[]`` (none), and a single dict (the
    field's format before the schedule had several events).
    """
    if value is None:
        return ()
    entries = [value] if isinstance(value, Mapping) else value
    if not isinstance(entries, list):
        raise ValueError(f"{where}: perturbation must be a list of events, got {type(value).__name__}")
    events = []
    for i, entry in enumerate(entries):
        try:
            displacement = tuple(float(x) for x in entry["displacement"])
            event = PerturbationEvent(
                step=int(entry["step"]),
                scheduled_step=int(entry.get("scheduled_step", entry["step"])),
                displacement=displacement,  # type: ignore[arg-type]
                body=str(entry.get("body", "")),
                direction_rank=int(entry.get("direction_rank", 0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{where}: perturbation[{i}] needs step and displacement, got {entry!r}") from exc
        if event.step < 0 or len(displacement) != 3:
            raise ValueError(f"{where}: perturbation[{i}] has a bad step or displacement: {entry!r}")
        events.append(event)
    steps = [e.step for e in events]
    if any(b <= a for a, b in zip(steps, steps[1:], strict=False)):
        raise ValueError(f"{where}: perturbation steps must increase strictly, got {steps}")
    return tuple(events)


def parse_extras(record: Mapping[str, Any], *, where: str = "record") -> EpisodeExtras:
    """The :class:`EpisodeExtras` of one episode record (its ``perturbation`` field and trace)."""
    trace = record.get("trace") or []
    adopted = np.array([bool(c.get("adopted", True)) for c in trace], dtype=bool)
    offset = np.array([int(c.get("offset", 0)) for c in trace], dtype=np.int64)
    return EpisodeExtras(parse_events(record.get("perturbation"), where=where),
                         None if adopted.all() else adopted, offset if offset.any() else None)


def load_perturbations(run: Run) -> dict[EventKey, EpisodeExtras]:
    """The :class:`EpisodeExtras` of every episode of a task that has a non-clean unit.

    :class:`~dvac.bench.analysis.run.Episode` keeps neither the ``perturbation`` field nor which
    calls were executed, so the files are read again; as in
    :func:`~dvac.bench.analysis.run.load_run`, a seed's last line wins.
    """
    tasks = {key.task for key in run.units if key.condition != "clean"}
    extras: dict[EventKey, EpisodeExtras] = {}
    for key in run.units:
        if key.task not in tasks:
            continue
        path = episodes_path(run.run_dir, key)
        for lineno, record in enumerate(read_jsonl(path), start=1):
            extras[(key, int(record["seed"]))] = parse_extras(record, where=f"{path}:{lineno}")
    return extras
