"""The run directory's data model and loading: episodes parsed from JSONL, a run's plan, what is missing."""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dvac.execution import FIXED, kind_role
from dvac.records import EPISODE_FIELDS, read_jsonl
from dvac.rundir import EPISODES_DIR, FORMAT_VERSION, PlannedUnit, UnitKey, read_plan

__all__ = [
    "FORMAT_VERSION",
    "EPISODES_DIR",
    "UnitKey",
    "PlannedUnit",
    "Episode",
    "Run",
    "unique",
    "load_run",
    "select_episodes",
]


def _number(record: Any, name: str, kind: type, where: str) -> Any:
    """``record[name]`` as an int or float; ValueError naming the place and the field when it is not one."""
    if not isinstance(record, Mapping) or name not in record:
        raise ValueError(f"{where}: lacks field {name!r}")
    value = record[name]
    ok = isinstance(value, int) if kind is int else isinstance(value, int | float)
    if isinstance(value, bool) or not ok:
        raise ValueError(f"{where}: field {name!r} must be {'an integer' if kind is int else 'a number'}, "
                         f"got {name}={value!r}")
    return kind(value)


def _hand_path(record: Mapping[str, Any], steps: int, where: str) -> np.ndarray | None:
    """The record's optional ``hand_path`` (millimetre integers, one xyz per step) in metres; None if absent."""
    raw = record.get("hand_path")
    if raw is None:
        return None
    try:
        path = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: hand_path must be a list of [x, y, z] millimetres: {exc}") from exc
    if path.shape != (steps, 3):
        raise ValueError(f"{where}: hand_path must have one [x, y, z] per step ({steps}), got shape {path.shape}")
    return path / 1000.0


def _integers(record: Mapping[str, Any], name: str, where: str) -> np.ndarray:
    """``record[name]`` as an int64 (n,) array; ValueError naming the place and the field otherwise."""
    values = record[name]
    if not isinstance(values, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        raise ValueError(f"{where}: field {name!r} must be a list of integers, got {str(values)[:40]}")
    return np.asarray(values, dtype=np.int64).reshape(-1)


@dataclass(frozen=True, eq=False)
class Episode:
    """One finished episode, parsed and validated from a JSONL line.

    ``C`` is the number of policy calls, ``H`` the chunk size, ``T`` the number of env steps.
    """

    task: str
    condition: str
    method: str
    train_seed: int
    """The training seed of the policy that produced it (from its unit's file name)."""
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
    hand_path: np.ndarray | None = None
    """float64 (T, 3): the end-effector position (metres) before each step; None in records that lack it."""

    @property
    def key(self) -> UnitKey:
        return UnitKey(self.task, self.condition, self.method, self.train_seed)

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
    def from_record(cls, record: Mapping[str, Any], *, where: str = "record", train_seed: int = 0) -> Episode:
        """Parse one JSONL record; ``where`` (e.g. ``"file.jsonl:3"``) prefixes error messages.

        ``train_seed`` is the unit's (records do not repeat it; a fingerprinted record's own
        ``fingerprint.train_seed`` must agree with it).
        """
        if not isinstance(record, Mapping):
            raise ValueError(f"{where}: an episode record must be a JSON object, got {type(record).__name__}")
        absent = [name for name in EPISODE_FIELDS if name not in record]
        if absent:
            raise ValueError(f"{where}: episode record lacks field(s) {absent}")
        fingerprint = record.get("fingerprint")
        if isinstance(fingerprint, Mapping) and "train_seed" in fingerprint \
                and fingerprint["train_seed"] != train_seed:
            raise ValueError(f"{where}: record was made by training seed {fingerprint['train_seed']!r}, but its "
                             f"file is for train_seed={train_seed}")
        strategy = record["strategy"]
        kind = strategy.get("kind") if isinstance(strategy, Mapping) else None
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"{where}: strategy must be an object with a non-empty string kind "
                             f"(e.g. 'fixed' or 'dvac'), got {strategy!r}")
        steps = _number(record, "steps", int, where)
        horizon = _number(record, "chunk_size", int, where)
        if steps < 0:
            raise ValueError(f"{where}: steps must be >= 0, got steps={steps}")
        if horizon < 1:
            raise ValueError(f"{where}: chunk_size must be >= 1, got chunk_size={horizon}")
        operating = _integers(record, "operating", where).astype(np.int8)
        if operating.shape[0] != steps:
            raise ValueError(f"{where}: operating must have one label per step ({steps}), got {operating.shape[0]}")
        if operating.size and not np.all((operating == 0) | (operating == 1)):
            raise ValueError(f"{where}: operating labels must be 0 or 1")
        trace = record["trace"]
        if not isinstance(trace, list):
            raise ValueError(f"{where}: trace must be a list, got {type(trace).__name__}")
        calls = len(trace)
        call_steps = np.fromiter((_number(c, "step", int, f"{where} trace[{i}]") for i, c in enumerate(trace)),
                                 dtype=np.int64, count=calls)
        n_exec = np.fromiter((_number(c, "n_exec", int, f"{where} trace[{i}]") for i, c in enumerate(trace)),
                             dtype=np.int64, count=calls)
        tau = np.fromiter(
            (math.nan if c.get("tau") is None else _number(c, "tau", float, f"{where} trace[{i}]")
             for i, c in enumerate(trace)), dtype=np.float64, count=calls
        )
        v_total = np.fromiter((_number(c, "v_total", float, f"{where} trace[{i}]") for i, c in enumerate(trace)),
                              dtype=np.float64, count=calls)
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
            train_seed=int(train_seed),
            strategy=dict(strategy),
            seed=_number(record, "seed", int, where),
            success=bool(record["success"]),
            steps=steps,
            steps_to_success=None if record["steps_to_success"] is None else _number(record, "steps_to_success", int,
                                                                                     where),
            policy_calls=_number(record, "policy_calls", int, where),
            nfe=_number(record, "nfe", int, where),
            exec_lengths=_integers(record, "exec_lengths", where),
            inference_time_s=_number(record, "inference_time_s", float, where),
            sim_time_s=_number(record, "sim_time_s", float, where),
            chunk_size=horizon,
            operating=operating,
            call_steps=call_steps,
            n_exec=n_exec,
            tau=tau,
            v_total=v_total,
            variance=variance,
            hand_path=_hand_path(record, steps, where),
        )


@dataclass(frozen=True, eq=False)
class Run:
    """A loaded run directory: metadata from ``run.json`` and the finished episodes per unit."""

    run_dir: Path
    preset: str
    config: Mapping[str, Any]
    versions: Mapping[str, Any]
    kind: str
    """What wrote the run: ``"bench"``, ``"eval"`` or ``"trace"`` (see :mod:`dvac.rundir`)."""
    expected_units: tuple[PlannedUnit, ...]
    policy_latency_s: float
    """Measured mean inference time per policy call (seconds)."""
    control_period_s: float
    """Simulated time per env step (seconds)."""
    episodes: Mapping[UnitKey, tuple[Episode, ...]]
    """Finished episodes per unit (planned units first, in planned order; each sorted by seed)."""
    missing: tuple[Mapping[str, Any], ...]
    """Planned units or seeds without a finished episode: ``{task, condition, method, train_seed, reason,
    missing_seeds}``."""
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

    @property
    def train_seeds(self) -> list[int]:
        """The training seeds with episodes, in first-seen order."""
        return unique(key.train_seed for key in self.units)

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
    plan = read_plan(run_dir)
    expected = list(plan.units)
    notes: list[str] = []
    files = _unit_files(run_dir, expected, notes)
    planned_seeds = {unit.key: set(unit.seeds) for unit in expected}
    episodes: dict[UnitKey, tuple[Episode, ...]] = {}
    weights: dict[tuple[str, str, int], dict[str, str]] = {}  # case -> weights hash -> first file holding it
    for key, path in files.items():
        episodes[key] = () if path is None else _load_unit(path, key, planned_seeds.get(key), notes, weights)
    _check_one_policy_per_case(weights)
    missing = _missing(expected, episodes, files)
    latency, period = plan.get_float("policy_latency_s"), plan.get_float("control_period_s")
    return Run(
        run_dir=run_dir,
        preset=plan.preset,
        config=plan.config,
        versions=plan.versions,
        kind=plan.kind,
        expected_units=tuple(expected),
        # null (not measured yet, e.g. a run interrupted before any episode) reads as unknown.
        policy_latency_s=math.nan if latency is None else latency,
        control_period_s=math.nan if period is None else period,
        episodes=episodes,
        missing=tuple(missing),
        notes=tuple(notes),
    )


def _load_unit(path: Path, key: UnitKey, planned: set[int] | None, notes: list[str],
               weights: dict[tuple[str, str, int], dict[str, str]]) -> tuple[Episode, ...]:
    """One unit's episodes, by seed (a repeated seed keeps its last line; seeds outside ``planned`` are left
    out), with every oddity noted; each record's weights hash is kept in ``weights`` by case."""
    by_seed: dict[int, Episode] = {}

    def note_torn(lineno: int) -> None:
        notes.append(f"{path.name}:{lineno}: skipped a truncated last line (interrupted write)")

    for lineno, record in enumerate(read_jsonl(path, on_torn=note_torn), start=1):
        episode = Episode.from_record(record, where=f"{path}:{lineno}", train_seed=key.train_seed)
        fingerprint = record.get("fingerprint")
        if isinstance(fingerprint, Mapping) and fingerprint.get("weights_sha256"):
            weights.setdefault(key.case, {}).setdefault(str(fingerprint["weights_sha256"]), path.name)
        if episode.key != key:
            raise ValueError(f"{path}:{lineno}: record is for {tuple(episode.key)}, but the file is for {tuple(key)}")
        if episode.seed in by_seed:
            notes.append(f"{path.name}: seed {episode.seed} appears more than once; kept the last")
        by_seed[episode.seed] = episode
    outside = sorted(set(by_seed) - planned) if planned is not None else []
    if outside:
        notes.append(f"{path.name}: {len(outside)} recorded episode(s) of seeds this run does not plan were "
                     f"left out (seeds {outside[0]}..{outside[-1]}); the summary uses the "
                     f"{len(planned)} planned seeds only")
        for seed in outside:
            del by_seed[seed]
    return tuple(by_seed[s] for s in sorted(by_seed))


def _missing(expected: Sequence[PlannedUnit], episodes: Mapping[UnitKey, tuple[Episode, ...]],
             files: Mapping[UnitKey, Path | None]) -> list[dict[str, Any]]:
    """Planned units or seeds without a finished episode, with the reason."""
    missing = []
    for unit in expected:
        found = {ep.seed for ep in episodes.get(unit.key, ())}
        absent = [s for s in unit.seeds if s not in found]
        if absent:
            reason = "no episode file" if files.get(unit.key) is None else "incomplete"
            missing.append({**unit.key._asdict(), "reason": reason, "expected": len(unit.seeds),
                            "found": len(unit.seeds) - len(absent), "missing_seeds": absent})
    return missing


def _check_one_policy_per_case(weights: Mapping[tuple[str, str, int], Mapping[str, str]]) -> None:
    """Refuse a case whose units were made by different checkpoints: its methods would be compared across
    policies (a frontier of one policy's fixed horizons against another policy's rule) without a word."""
    for (task, condition, train_seed), hashes in weights.items():
        if len(hashes) > 1:
            (first, a), (second, b) = list(hashes.items())[:2]
            raise ValueError(
                f"case task={task!r}, condition={condition!r}, train_seed={train_seed} mixes checkpoints: {a} was "
                f"made with weights {first[:12]}..., {b} with {second[:12]}...; its methods cannot be compared. "
                "Re-run the odd unit (dvac eval --redo) or give each checkpoint its own run directory")


def _unit_files(run_dir: Path, expected: Sequence[PlannedUnit], notes: list[str]) -> dict[UnitKey, Path | None]:
    """Each unit's episode file (None where absent): the planned units', or every well-named file when the
    run plans nothing (a trace recording). Files of units outside a plan are left out, with a note."""
    files: dict[UnitKey, Path | None] = {unit.key: None for unit in expected}
    episodes_dir = run_dir / EPISODES_DIR
    if not episodes_dir.is_dir():
        return files
    for path in sorted(episodes_dir.glob("*.jsonl")):
        key = UnitKey.from_filename(path.name)
        if key is None:
            notes.append(f"{path.name}: ignored (not <task>__<condition>__<method>[__s<train seed>].jsonl)")
        elif expected and key not in files:  # a unit this run does not plan (an earlier run's): left out
            notes.append(f"{path.name}: left out (not a unit of this run's plan in run.json)")
        else:
            files[key] = path
    return files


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
