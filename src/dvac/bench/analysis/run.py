"""The run directory's data model and loading: episodes parsed from JSONL, a run's plan, what is missing."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from dvac.execution import FIXED, kind_role
from dvac.records import EPISODE_FIELDS, read_jsonl

__all__ = [
    "FORMAT_VERSION",
    "EPISODES_DIR",
    "ANALYSIS_FILE",
    "SUMMARY_FILE",
    "UnitKey",
    "ExpectedUnit",
    "Episode",
    "Run",
    "unique",
    "load_run",
    "select_episodes",
]

FORMAT_VERSION = 1
"""The only run-directory format this package reads."""

EPISODES_DIR = "episodes"
"""Sub-directory of a run holding one ``<task>__<condition>__<method>.jsonl`` file per unit."""
ANALYSIS_FILE = "analysis.json"
SUMMARY_FILE = "summary.json"


class UnitKey(NamedTuple):
    """One evaluation unit: a (task, condition, method) triple; its episodes share one JSONL file."""

    task: str
    condition: str
    method: str

    @property
    def filename(self) -> str:
        return f"{self.task}__{self.condition}__{self.method}.jsonl"


@dataclass(frozen=True)
class ExpectedUnit:
    """A unit the run planned to evaluate, with the seeds it planned (from ``run.json``)."""

    key: UnitKey
    """Which task, condition and method."""
    seeds: tuple[int, ...]
    """The planned episode seeds, in planned order."""


@dataclass(frozen=True, eq=False)
class Episode:
    """One finished episode, parsed and validated from a JSONL line.

    ``C`` is the number of policy calls, ``H`` the chunk size, ``T`` the number of env steps.
    """

    task: str
    condition: str
    method: str
    strategy: Mapping[str, Any]
    """The execution strategy, e.g. ``{"kind": "fixed", "n": 8}`` or ``{"kind": "dvac", "alpha": 2.0, ...}``;
    any non-empty string kind loads (``"fixed"`` and ``"dvac"`` are the ones the analyses single out)."""
    seed: int
    success: bool
    steps: int
    """T, env steps taken."""
    steps_to_success: int | None
    policy_calls: int
    nfe: int
    """Network function evaluations (velocity-field calls) over the episode."""
    exec_lengths: np.ndarray
    """int64 (policy_calls,): actions actually executed after each call (the last may be cut by the episode end)."""
    inference_time_s: float
    sim_time_s: float
    chunk_size: int
    """H."""
    operating: np.ndarray
    """int8 (T,): smoothed phase label per env step, 1 = OPERATING, 0 = MOVING."""
    call_steps: np.ndarray
    """int64 (C,): env step at which each recorded call was made (strictly increasing)."""
    n_exec: np.ndarray
    """int64 (C,): the executed length the strategy decided at each call."""
    tau: np.ndarray
    """float64 (C,): the DVAC threshold at each call; nan for fixed-horizon strategies."""
    v_total: np.ndarray
    """float64 (C,): V_total = sum_k V(k) per call."""
    variance: np.ndarray
    """float64 (C, H): the denoising variance V(k) of each call's chunk."""

    @property
    def key(self) -> UnitKey:
        return UnitKey(self.task, self.condition, self.method)

    @property
    def kind(self) -> str:
        """The strategy's kind, e.g. ``"fixed"`` or ``"dvac"``."""
        return str(self.strategy.get("kind"))

    @property
    def role(self) -> str:
        """The strategy's role in the registry (:func:`dvac.execution.kind_role`), e.g. ``"fixed"``, ``"oracle"``."""
        return kind_role(self.kind)

    @property
    def call_phase(self) -> np.ndarray:
        """int8 (C,): the phase label at each call's step."""
        return self.operating[self.call_steps]

    @classmethod
    def from_record(cls, record: Mapping[str, Any], *, where: str = "record") -> Episode:
        """Parse one JSONL record; ``where`` (e.g. ``"file.jsonl:3"``) prefixes error messages."""
        if not isinstance(record, Mapping):
            raise ValueError(f"{where}: an episode record must be a JSON object, got {type(record).__name__}")
        absent = [name for name in EPISODE_FIELDS if name not in record]
        if absent:
            raise ValueError(f"{where}: episode record lacks field(s) {absent}")
        strategy = record["strategy"]
        kind = strategy.get("kind") if isinstance(strategy, Mapping) else None
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"{where}: strategy must be an object with a non-empty string kind "
                             f"(e.g. 'fixed' or 'dvac'), got {strategy!r}")
        steps = int(record["steps"])
        horizon = int(record["chunk_size"])
        if steps < 0:
            raise ValueError(f"{where}: steps must be >= 0, got steps={steps}")
        if horizon < 1:
            raise ValueError(f"{where}: chunk_size must be >= 1, got chunk_size={horizon}")
        operating = np.asarray(record["operating"], dtype=np.int8).reshape(-1)
        if operating.shape[0] != steps:
            raise ValueError(f"{where}: operating must have one label per step ({steps}), got {operating.shape[0]}")
        if operating.size and not np.all((operating == 0) | (operating == 1)):
            raise ValueError(f"{where}: operating labels must be 0 or 1")
        trace = record["trace"]
        if not isinstance(trace, list):
            raise ValueError(f"{where}: trace must be a list, got {type(trace).__name__}")
        calls = len(trace)
        call_steps = np.fromiter((int(c["step"]) for c in trace), dtype=np.int64, count=calls)
        n_exec = np.fromiter((int(c["n_exec"]) for c in trace), dtype=np.int64, count=calls)
        tau = np.fromiter(
            (math.nan if c.get("tau") is None else float(c["tau"]) for c in trace), dtype=np.float64, count=calls
        )
        v_total = np.fromiter((float(c["v_total"]) for c in trace), dtype=np.float64, count=calls)
        variance = np.zeros((0, horizon))
        if calls:
            lengths = {len(c["variance"]) for c in trace}
            if lengths != {horizon}:
                raise ValueError(f"{where}: trace variance must have chunk_size={horizon} entries, got {sorted(lengths)}")
            variance = np.asarray([c["variance"] for c in trace], dtype=np.float64)
        if calls and (call_steps[0] < 0 or call_steps[-1] >= max(steps, 1) or np.any(np.diff(call_steps) <= 0)):
            raise ValueError(f"{where}: trace steps must increase strictly within [0, steps={steps}), got {call_steps.tolist()}")
        if calls and steps == 0:
            raise ValueError(f"{where}: an episode with steps=0 cannot have policy calls")
        return cls(
            task=str(record["task"]),
            condition=str(record["condition"]),
            method=str(record["method"]),
            strategy=dict(strategy),
            seed=int(record["seed"]),
            success=bool(record["success"]),
            steps=steps,
            steps_to_success=None if record["steps_to_success"] is None else int(record["steps_to_success"]),
            policy_calls=int(record["policy_calls"]),
            nfe=int(record["nfe"]),
            exec_lengths=np.asarray(record["exec_lengths"], dtype=np.int64).reshape(-1),
            inference_time_s=float(record["inference_time_s"]),
            sim_time_s=float(record["sim_time_s"]),
            chunk_size=horizon,
            operating=operating,
            call_steps=call_steps,
            n_exec=n_exec,
            tau=tau,
            v_total=v_total,
            variance=variance,
        )


@dataclass(frozen=True, eq=False)
class Run:
    """A loaded run directory: metadata from ``run.json`` and the finished episodes per unit."""

    run_dir: Path
    preset: str
    config: Mapping[str, Any]
    versions: Mapping[str, Any]
    expected_units: tuple[ExpectedUnit, ...]
    policy_latency_s: float
    """Measured mean inference time per policy call (seconds)."""
    control_period_s: float
    """Simulated time per env step (seconds)."""
    episodes: Mapping[UnitKey, tuple[Episode, ...]]
    """Finished episodes per unit (planned units first, in planned order; each sorted by seed)."""
    missing: tuple[Mapping[str, Any], ...]
    """Planned units or seeds without a finished episode: ``{task, condition, method, reason, missing_seeds}``."""
    notes: tuple[str, ...] = field(default=())
    """Tolerated oddities while loading (a truncated last line, a duplicated seed)."""

    @property
    def units(self) -> list[UnitKey]:
        """Units that have at least one episode, in report order."""
        return [key for key, eps in self.episodes.items() if eps]

    @property
    def tasks(self) -> list[str]:
        return unique(key.task for key in self.units)

    @property
    def all_episodes(self) -> list[Episode]:
        return [ep for key in self.units for ep in self.episodes[key]]

    @property
    def complete(self) -> bool:
        return not self.missing

    def method_kind(self, method: str) -> str:
        """The strategy kind (e.g. ``"fixed"`` or ``"dvac"``) of a method name present in the run."""
        for key in self.units:
            if key.method == method:
                return self.episodes[key][0].kind
        raise ValueError(f"method={method!r} has no episodes in this run")

    def strategy(self, method: str) -> Mapping[str, Any]:
        """The strategy dict a method ran with (from its first episode)."""
        for key in self.units:
            if key.method == method:
                return self.episodes[key][0].strategy
        raise ValueError(f"method={method!r} has no episodes in this run")


def unique(items: Iterable[Any]) -> list[Any]:
    """Items in first-seen order without repeats."""
    return list(dict.fromkeys(items))


def load_run(run_dir: str | os.PathLike[str]) -> Run:
    """Load a run directory written by the evaluation loop.

    An incomplete (interrupted) run loads whatever finished; ``Run.missing`` lists planned units
    whose file is absent and planned seeds without a line. A duplicated seed keeps its last line
    (a resumed run re-ran it) and is noted in ``Run.notes``. When ``run.json`` plans units, the run is
    exactly its plan: episodes of seeds it does not plan (an earlier run with more ``--episodes``) and
    files of units it does not plan are left out, and each omission is noted in ``Run.notes``.

    Raises:
        FileNotFoundError: the directory or its ``run.json`` does not exist.
        ValueError: ``run.json`` is not valid JSON, has another ``format_version``, or an episode line
            is malformed (other than a truncated last line).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run directory not found: run_dir={str(run_dir)!r}")
    meta_path = run_dir / "run.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path} not found: {str(run_dir)!r} is not a benchmark run directory")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{meta_path}: invalid JSON: {exc.msg}") from exc
    if not isinstance(meta, Mapping):
        raise ValueError(f"{meta_path}: must hold a JSON object")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{meta_path}: format_version={version!r} is not supported (this dvac reads format_version={FORMAT_VERSION})"
        )
    expected = []
    for i, unit in enumerate(meta.get("expected_units", [])):
        try:
            key = UnitKey(str(unit["task"]), str(unit["condition"]), str(unit["method"]))
            seeds = tuple(int(s) for s in unit["seeds"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{meta_path}: expected_units[{i}] needs task, condition, method, seeds: {unit!r}") from exc
        expected.append(ExpectedUnit(key, seeds))

    notes: list[str] = []
    episodes_dir = run_dir / EPISODES_DIR
    files: dict[UnitKey, Path | None] = {unit.key: None for unit in expected}
    if episodes_dir.is_dir():
        by_name = {unit.key.filename: unit.key for unit in expected}
        for path in sorted(episodes_dir.glob("*.jsonl")):
            key = by_name.get(path.name)
            if key is None and expected:  # a unit this run does not plan (an earlier run's): left out
                notes.append(f"{path.name}: left out (not a unit of this run's plan in run.json)")
                continue
            if key is None:  # no plan (a trace recording): every file is loaded, named by its file
                parts = path.stem.split("__")
                if len(parts) != 3:
                    notes.append(f"{path.name}: ignored (not <task>__<condition>__<method>.jsonl)")
                    continue
                key = UnitKey(*parts)
            files[key] = path

    planned_seeds = {unit.key: set(unit.seeds) for unit in expected}
    episodes: dict[UnitKey, tuple[Episode, ...]] = {}
    for key, path in files.items():
        if path is None:
            episodes[key] = ()
            continue
        by_seed: dict[int, Episode] = {}
        def note_torn(lineno: int, name: str = path.name) -> None:
            notes.append(f"{name}:{lineno}: skipped a truncated last line (interrupted write)")

        for lineno, record in enumerate(read_jsonl(path, on_torn=note_torn), start=1):
            episode = Episode.from_record(record, where=f"{path}:{lineno}")
            if episode.key != key:
                raise ValueError(f"{path}:{lineno}: record is for {tuple(episode.key)}, but the file is for {tuple(key)}")
            if episode.seed in by_seed:
                notes.append(f"{path.name}: seed {episode.seed} appears more than once; kept the last")
            by_seed[episode.seed] = episode
        outside = sorted(set(by_seed) - planned_seeds[key]) if key in planned_seeds else []
        if outside:
            notes.append(f"{path.name}: {len(outside)} recorded episode(s) of seeds this run does not plan were "
                         f"left out (seeds {outside[0]}..{outside[-1]}); the summary uses the "
                         f"{len(planned_seeds[key])} planned seeds only")
            for seed in outside:
                del by_seed[seed]
        episodes[key] = tuple(by_seed[s] for s in sorted(by_seed))

    missing = []
    for unit in expected:
        found = {ep.seed for ep in episodes.get(unit.key, ())}
        absent = [s for s in unit.seeds if s not in found]
        if not absent:
            continue
        reason = "no episode file" if files.get(unit.key) is None else "incomplete"
        missing.append({**unit.key._asdict(), "reason": reason, "expected": len(unit.seeds),
                        "found": len(unit.seeds) - len(absent), "missing_seeds": absent})
    return Run(
        run_dir=run_dir,
        preset=str(meta.get("preset", "")),
        config=dict(meta.get("config", {})),
        versions=dict(meta.get("versions", {})),
        expected_units=tuple(expected),
        # null (not measured yet, e.g. a run interrupted before any episode) reads as unknown.
        policy_latency_s=float(meta.get("policy_latency_s") if meta.get("policy_latency_s") is not None else math.nan),
        control_period_s=float(meta.get("control_period_s") if meta.get("control_period_s") is not None else math.nan),
        episodes=episodes,
        missing=tuple(missing),
        notes=tuple(notes),
    )


def select_episodes(run: Run, methods: Sequence[str] | None = None) -> list[Episode]:
    """Episodes of the given methods (all tasks and conditions), or of every fixed-horizon baseline.

    With ``methods=None`` and no fixed-horizon method in the run, every episode is used.
    """
    if methods is None:
        chosen = [ep for ep in run.all_episodes if ep.role == FIXED]
        return chosen or run.all_episodes
    present = {key.method for key in run.units}
    unknown = [m for m in methods if m not in present]
    if unknown:
        raise ValueError(f"methods {unknown} have no episodes in this run; present: {sorted(present)}")
    wanted = set(methods)
    return [ep for ep in run.all_episodes if ep.method in wanted]
