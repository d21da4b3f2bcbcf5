"""Load a benchmark run directory, summarise it, and replay DVAC offline on its recorded traces.

This is the engine behind ``dvac analyze`` (writes ``analysis.json``) and the tables of
``dvac report`` (writes ``summary.json``; see :mod:`dvac.bench.report`).

Run directory layout (written by the evaluation loop; ``format_version`` 1)::

    RUN_DIR/
      run.json                                   preset, config, versions, expected_units,
                                                 policy_latency_s, control_period_s
      episodes/<task>__<condition>__<method>.jsonl   one finished episode per line
      summary.json, analysis.json, report.md, report.html, figures/*.png   (written here)

Every method, fixed-horizon ones included, records the denoising variance ``V(0..H-1)`` of every
policy call, so any DVAC setting can be *replayed* offline on any trace.

Offline replay semantics (important when reading the numbers)
-------------------------------------------------------------
Per episode the rule starts fresh (an empty rolling window) and decides on each recorded call's
variance in the recorded order, using :class:`dvac.DVAC` itself, so the replay is exactly the online
rule. Online, however, the executed lengths decide *which* states get a policy call. Replaying a
setting on a fixed-horizon trace therefore gives the decisions the rule *would take at the recorded
states*, not the trajectory it would have produced; only when the setting equals the one that
recorded the trace do the two coincide (that identity is checked in ``analysis.json`` under
``online_consistency``). This is the paper's offline phase-correlation scan (one set of baseline
rollouts, many hyper-parameters).

Phase labels are per environment step: ``operating[t] == 1`` means ``OPERATING`` (contact-rich or
precision-sensitive), ``0`` means ``MOVING``. A call's phase is the label at the step it was made.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from dvac.rule import DVACConfig

from .records import atomic_write_json, read_jsonl, to_jsonable
from .stats import (
    correlation_degeneracy,
    neg_log10,
    paired_breakdown,
    point_biserial,
    wilson_interval,
)

__all__ = [
    "FORMAT_VERSION",
    "DEFAULT_LATENCY_S",
    "UnitKey",
    "ExpectedUnit",
    "Episode",
    "Run",
    "ReplaySettings",
    "ReplayResult",
    "load_run",
    "summarize",
    "write_summary",
    "select_episodes",
    "replay",
    "phase_correlation",
    "default_sweep_settings",
    "sweep",
    "episode_vtotal_correlation",
    "log10_vtotal_by_phase",
    "vtotal_phase_distribution",
    "future_aligned_correlation",
    "phase_change_near",
    "task_time_s",
    "latency_table",
    "phase_label_stats",
    "online_consistency",
    "analyze",
    "write_synthetic_run",
]

FORMAT_VERSION = 1
"""The only run-directory format this module reads."""

DEFAULT_LATENCY_S = 0.1
"""Hypothetical policy latency for the latency-aware task time: roughly a pi0-sized model per call."""

EPISODES_DIR = "episodes"
ANALYSIS_FILE = "analysis.json"
SUMMARY_FILE = "summary.json"

REPLAY_NOTE = (
    "Offline replay: per episode a fresh rule decides on each recorded call's variance in order. "
    "Online, the executed lengths decide which states get a call, so on a trace recorded with other "
    "settings these are the decisions at the recorded states, not a new trajectory."
)


# --------------------------------------------------------------------------------------------------
# Data model
# --------------------------------------------------------------------------------------------------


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
    """The execution strategy, e.g. ``{"kind": "fixed", "n": 8}`` or ``{"kind": "dvac", "alpha": 2.0, ...}``."""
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
        """``"fixed"`` or ``"dvac"`` (the strategy's kind)."""
        return str(self.strategy.get("kind"))

    @property
    def call_phase(self) -> np.ndarray:
        """int8 (C,): the phase label at each call's step."""
        return self.operating[self.call_steps]

    @classmethod
    def from_record(cls, record: Mapping[str, Any], *, where: str = "record") -> Episode:
        """Parse one JSONL record; ``where`` (e.g. ``"file.jsonl:3"``) prefixes error messages."""
        if not isinstance(record, Mapping):
            raise ValueError(f"{where}: an episode record must be a JSON object, got {type(record).__name__}")
        required = (
            "task", "condition", "method", "strategy", "seed", "success", "steps", "steps_to_success",
            "policy_calls", "nfe", "exec_lengths", "inference_time_s", "sim_time_s", "chunk_size",
            "operating", "trace",
        )
        absent = [name for name in required if name not in record]
        if absent:
            raise ValueError(f"{where}: episode record lacks field(s) {absent}")
        strategy = record["strategy"]
        if not isinstance(strategy, Mapping) or strategy.get("kind") not in ("fixed", "dvac"):
            raise ValueError(f"{where}: strategy must be an object with kind 'fixed' or 'dvac', got {strategy!r}")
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
        return _unique(key.task for key in self.units)

    @property
    def all_episodes(self) -> list[Episode]:
        return [ep for key in self.units for ep in self.episodes[key]]

    @property
    def complete(self) -> bool:
        return not self.missing

    def method_kind(self, method: str) -> str:
        """``"fixed"`` or ``"dvac"`` for a method name present in the run."""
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


# --------------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------------


def _unique(items: Iterable[Any]) -> list[Any]:
    """Items in first-seen order without repeats."""
    return list(dict.fromkeys(items))


def load_run(run_dir: str | os.PathLike[str]) -> Run:
    """Load a run directory written by the evaluation loop.

    An incomplete (interrupted) run loads whatever finished; ``Run.missing`` lists planned units
    whose file is absent and planned seeds without a line. A duplicated seed keeps its last line
    (a resumed run re-ran it) and is noted in ``Run.notes``.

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
            if key is None:  # a unit the plan does not list: still load it, named by its file
                parts = path.stem.split("__")
                if len(parts) != 3:
                    notes.append(f"{path.name}: ignored (not <task>__<condition>__<method>.jsonl)")
                    continue
                key = UnitKey(*parts)
            files[key] = path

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


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------------
# Summary
# --------------------------------------------------------------------------------------------------


def task_time_s(
    steps: np.ndarray | float, policy_calls: np.ndarray | float, *, control_period_s: float, latency_s: float
) -> np.ndarray:
    """Latency-aware task time: ``steps * control_period_s + policy_calls * latency_s``.

    Args:
        steps: shape ``(E,)`` (or scalar) env steps per episode.
        policy_calls: shape ``(E,)`` (or scalar) policy calls per episode.
        control_period_s: seconds of robot time per env step (> 0).
        latency_s: seconds per policy call, during which the robot waits (>= 0).

    Returns:
        float64 array of shape ``(E,)``: wall-clock seconds if every replan blocks execution.
    """
    if not (math.isfinite(control_period_s) and control_period_s > 0):
        raise ValueError(f"control_period_s must be a finite number > 0, got control_period_s={control_period_s!r}")
    if not (math.isfinite(latency_s) and latency_s >= 0):
        raise ValueError(f"latency_s must be a finite number >= 0, got latency_s={latency_s!r}")
    return np.asarray(steps, dtype=np.float64) * control_period_s + np.asarray(policy_calls, dtype=np.float64) * latency_s


def _unit_row(run: Run, key: UnitKey) -> dict[str, Any]:
    eps = run.episodes[key]
    n = len(eps)
    successes = sum(ep.success for ep in eps)
    lo, hi = wilson_interval(successes, n)
    exec_all = np.concatenate([ep.exec_lengths for ep in eps]) if eps else np.zeros(0)
    steps = np.array([ep.steps for ep in eps], dtype=np.float64)
    calls = np.array([ep.policy_calls for ep in eps], dtype=np.float64)
    if math.isfinite(run.control_period_s) and math.isfinite(run.policy_latency_s):
        times = task_time_s(steps, calls, control_period_s=run.control_period_s, latency_s=run.policy_latency_s)
        time_mean = float(times.mean())
    else:
        time_mean = math.nan
    return {
        "task": key.task,
        "condition": key.condition,
        "method": key.method,
        "episodes": n,
        "success_rate": successes / n,
        "success_ci95": [lo, hi],
        "replans_mean": float(calls.mean()),
        "steps_mean": float(steps.mean()),
        "nfe_mean": float(np.mean([ep.nfe for ep in eps])),
        # Pooled over every call of the unit: the average chunk prefix a call actually ran.
        "exec_len_mean": float(exec_all.mean()) if exec_all.size else math.nan,
        "task_time_s_mean": time_mean,
    }


def _paired_rows(run: Run) -> list[dict[str, Any]]:
    rows = []
    cells = _unique((key.task, key.condition) for key in run.units)
    for task, condition in cells:
        keys = [k for k in run.units if (k.task, k.condition) == (task, condition)]
        dvac_keys = [k for k in keys if run.episodes[k][0].kind == "dvac"]
        fixed_keys = [k for k in keys if run.episodes[k][0].kind == "fixed"]
        for dk in dvac_keys:
            dvac_by_seed = {ep.seed: ep.success for ep in run.episodes[dk]}
            for fk in fixed_keys:
                base_by_seed = {ep.seed: ep.success for ep in run.episodes[fk]}
                seeds = sorted(dvac_by_seed.keys() & base_by_seed.keys())  # identical seeds only
                if not seeds:
                    continue
                out = paired_breakdown([dvac_by_seed[s] for s in seeds], [base_by_seed[s] for s in seeds])
                rows.append({
                    "task": task,
                    "condition": condition,
                    "dvac_method": dk.method,
                    "baseline_method": fk.method,
                    "n_pairs": len(seeds),
                    "both": out["both"],
                    "baseline_only": out["b_only"],
                    "dvac_only": out["a_only"],
                    "neither": out["neither"],
                    "p_value": out["p_value"],
                })
    return rows


def summarize(run: Run) -> dict[str, Any]:
    """The content of ``summary.json``.

    Returns:
        ``{"rows", "paired", "missing", "config", "versions"}``. ``rows``: one per unit with episodes
        (success rate with its Wilson 95 % interval, mean replans = policy calls, steps, NFE, executed
        length pooled over calls, and latency-aware task time at the run's measured latency).
        ``paired``: per task and condition, every DVAC method against every fixed baseline on the seeds
        both finished (matched on seed), with the exact McNemar p-value.
    """
    return {
        "rows": [_unit_row(run, key) for key in run.units],
        "paired": _paired_rows(run),
        "missing": [dict(m) for m in run.missing],
        "config": dict(run.config),
        "versions": dict(run.versions),
    }


def write_summary(run: Run, path: str | os.PathLike[str] | None = None, *,
                  summary: dict[str, Any] | None = None) -> Path:
    """Write ``summary`` (default: :func:`summarize` of ``run``) atomically to ``path`` (default
    ``RUN_DIR/summary.json``)."""
    return atomic_write_json(path or run.run_dir / SUMMARY_FILE, summarize(run) if summary is None else summary)


# --------------------------------------------------------------------------------------------------
# Offline replay
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplaySettings(DVACConfig):
    """One DVAC setting to replay: the core's :class:`dvac.DVACConfig` (same fields, same validation), with
    exactly one of ``alpha`` (adaptive) and ``tau`` (fixed) set, so that tables name only what is used.

    ``tail`` only matters where clean estimates were stored; the traces store V(k), so it is inert here.
    ``n_max=None`` means each episode's chunk size H.
    """

    def __post_init__(self) -> None:
        if self.alpha is not None and self.tau is not None:
            raise ValueError(f"give alpha or tau, not both: alpha={self.alpha!r}, tau={self.tau!r}")
        if self.alpha is None and self.tau is None:
            raise ValueError("one of alpha (adaptive) or tau (fixed) must be set, got alpha=None, tau=None")
        super().__post_init__()  # the core's own validation: replay and online rule accept the same

    @classmethod
    def from_mapping(cls, settings: Mapping[str, Any] | ReplaySettings) -> ReplaySettings:
        """From ``{"tau": 0.01}`` or ``{"alpha": 2, "tail": 5, "window": 5}``-style mappings (or a strategy dict)."""
        if isinstance(settings, ReplaySettings):
            return settings
        if not isinstance(settings, Mapping):
            raise ValueError(f"settings must be a mapping like {{'alpha': 2}}, got settings={settings!r}")
        known = {"alpha", "tau", "tail", "window", "n_min", "n_max"}
        extra = set(settings) - known - {"kind"}
        if extra:
            raise ValueError(f"unknown replay setting(s) {sorted(extra)}; known: {sorted(known)}")
        values = {k: settings[k] for k in known if k in settings}
        tau = values.pop("tau", None)
        if "alpha" in values:
            alpha = values.pop("alpha")
        else:  # an absent alpha means "the default" in adaptive mode and "unused" in fixed mode
            alpha = None if tau is not None else cls.alpha
        return cls(alpha=alpha, tau=tau, **values)

    @property
    def label(self) -> str:
        """Short name for tables and plots, e.g. ``"alpha=2"`` or ``"tau=0.01"``."""
        return f"alpha={self.alpha:g}" if self.adaptive else f"tau={self.tau:g}"

    def rule_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :class:`dvac.DVAC`."""
        return self.to_dict()


@dataclass(frozen=True, eq=False)
class ReplayResult:
    """Decisions of one setting replayed on a list of episodes (one entry per episode, call order)."""

    settings: ReplaySettings
    episodes: tuple[Episode, ...]
    n_exec: tuple[np.ndarray, ...]
    """Per episode, int64 (C_e,): the replayed executed length per recorded call."""
    tau: tuple[np.ndarray, ...]
    """Per episode, float64 (C_e,): the threshold used per call."""
    v_total: tuple[np.ndarray, ...]
    """Per episode, float64 (C_e,): V_total per call (independent of the setting)."""

    def pooled(self) -> tuple[np.ndarray, np.ndarray]:
        """``(n_exec (N,), phase (N,))`` over every call of every episode, phase = OPERATING at the call."""
        if not self.episodes:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8)
        return (np.concatenate(self.n_exec), np.concatenate([ep.call_phase for ep in self.episodes]))


def _dvac_class() -> Any:
    """The online rule class, ``dvac.DVAC`` (imported here so the replay is exactly the online rule)."""
    import dvac

    return dvac.DVAC


def replay(
    run: Run | Sequence[Episode],
    settings: Mapping[str, Any] | ReplaySettings,
    *,
    methods: Sequence[str] | None = None,
    dtype: Any = np.float64,
) -> ReplayResult:
    """Replay one DVAC setting on recorded traces, batched across episodes.

    Args:
        run: a loaded run (episodes picked by :func:`select_episodes` with ``methods``) or an explicit
            list of episodes.
        settings: e.g. ``{"tau": 0.01}`` or ``{"alpha": 2, "window": 5}``; see :class:`ReplaySettings`.
        methods: which methods' traces to replay (only with a ``Run``); default: every fixed-horizon
            baseline, as in the paper's offline scan.
        dtype: floating type the rule computes in. Use the online run's dtype for bit-exact
            reproduction (the traces store the variance values, not the dtype they were computed in).

    Returns:
        A :class:`ReplayResult`: for episode ``e`` with ``C_e`` calls, ``n_exec[e]`` has shape ``(C_e,)``.

    Semantics: per episode a fresh rule (empty window) decides on the recorded calls in order. The
    episodes are stacked as the rule's batch ``B`` (grouped by chunk size ``H``) and call ``j`` of every
    episode that has one is decided in one batched ``decide`` (``env_ids`` = those episodes). See the
    module docstring for what replay on a trace recorded with other settings means.
    """
    config = ReplaySettings.from_mapping(settings)
    episodes = tuple(select_episodes(run, methods) if isinstance(run, Run) else run)
    rule_class = _dvac_class()
    n_out: list[np.ndarray] = [np.zeros(0, dtype=np.int64)] * len(episodes)
    tau_out: list[np.ndarray] = [np.zeros(0)] * len(episodes)
    vt_out: list[np.ndarray] = [np.zeros(0)] * len(episodes)
    by_horizon: dict[int, list[int]] = {}
    for index, ep in enumerate(episodes):
        by_horizon.setdefault(ep.chunk_size, []).append(index)
    for horizon, indices in by_horizon.items():
        calls = np.array([episodes[i].variance.shape[0] for i in indices], dtype=np.int64)
        max_calls = int(calls.max()) if calls.size else 0
        if max_calls == 0:
            continue
        stacked = np.zeros((len(indices), max_calls, horizon), dtype=dtype)  # (E, C_max, H), zero padded
        for row, i in enumerate(indices):
            stacked[row, : calls[row]] = episodes[i].variance
        n_exec = np.zeros((len(indices), max_calls), dtype=np.int64)
        tau = np.full((len(indices), max_calls), np.nan)
        v_total = np.full((len(indices), max_calls), np.nan)
        rule = rule_class(**config.rule_kwargs(), num_envs=len(indices))
        rule.reset()  # every episode starts with an empty window
        for j in range(max_calls):
            active = np.flatnonzero(calls > j)
            decision = rule.decide_detailed(stacked[active, j], env_ids=active)
            n_exec[active, j] = decision.n_exec
            tau[active, j] = decision.tau
            v_total[active, j] = decision.v_total
        for row, i in enumerate(indices):
            n_out[i] = n_exec[row, : calls[row]]
            tau_out[i] = tau[row, : calls[row]]
            vt_out[i] = v_total[row, : calls[row]]
    return ReplayResult(config, episodes, tuple(n_out), tuple(tau_out), tuple(vt_out))


def select_episodes(run: Run, methods: Sequence[str] | None = None) -> list[Episode]:
    """Episodes of the given methods (all tasks and conditions), or of every fixed-horizon baseline.

    With ``methods=None`` and no fixed-horizon method in the run, every episode is used.
    """
    if methods is None:
        chosen = [ep for ep in run.all_episodes if ep.kind == "fixed"]
        return chosen or run.all_episodes
    present = {key.method for key in run.units}
    unknown = [m for m in methods if m not in present]
    if unknown:
        raise ValueError(f"methods {unknown} have no episodes in this run; present: {sorted(present)}")
    wanted = set(methods)
    return [ep for ep in run.all_episodes if ep.method in wanted]


def _correlation_entry(x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """``{"r", "p", "neg_log10_p", "n", "reason"}`` for a point-biserial correlation of x against phase y."""
    r, p = point_biserial(x, y)
    return {"r": r, "p": p, "neg_log10_p": neg_log10(p), "n": int(x.size), "reason": correlation_degeneracy(x, y)}


def phase_correlation(result: ReplayResult) -> dict[str, Any]:
    """Point-biserial correlation between replayed ``N_exec`` per call and the phase at the call.

    Returns:
        ``{"pooled": entry, "per_task": {task: entry}}`` where an entry is ``{"r", "p", "neg_log10_p", "n",
        "reason", "n_exec_mean", "n_exec_mean_moving", "n_exec_mean_operating"}``; ``reason`` is None unless
        the correlation is undefined (then ``r`` and ``p`` are nan). Negative ``r`` = shorter chunks
        while OPERATING, the behaviour the paper reports for DVAC.
    """

    def entry(n_exec: np.ndarray, phase: np.ndarray) -> dict[str, Any]:
        out = _correlation_entry(n_exec.astype(np.float64), phase)
        out["n_exec_mean"] = float(n_exec.mean()) if n_exec.size else math.nan
        out["n_exec_mean_moving"] = float(n_exec[phase == 0].mean()) if np.any(phase == 0) else math.nan
        out["n_exec_mean_operating"] = float(n_exec[phase == 1].mean()) if np.any(phase == 1) else math.nan
        return out

    per_task = {}
    for task in _unique(ep.task for ep in result.episodes):
        idx = [i for i, ep in enumerate(result.episodes) if ep.task == task]
        n_exec = np.concatenate([result.n_exec[i] for i in idx])
        phase = np.concatenate([result.episodes[i].call_phase for i in idx])
        per_task[task] = entry(n_exec, phase)
    return {"pooled": entry(*result.pooled()), "per_task": per_task}


ALPHA_GRID = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
"""Default adaptive settings of the sweep (the paper scans alpha in 1..3)."""
TAU_GRID_SIZE = 13
"""Default number of fixed-tau settings, so the default sweep has 20 settings."""


def default_sweep_settings(episodes: Sequence[Episode]) -> list[ReplaySettings]:
    """The default sweep: :data:`ALPHA_GRID` plus fixed taus spanning the recorded variance scale.

    The fixed taus are :data:`TAU_GRID_SIZE` log-spaced values between the 5th and 95th percentiles of
    every recorded positive ``V(k)`` (rounded to two significant digits): the absolute scale depends on
    the policy and task, so a grid tied to the data is meaningful where a hard-coded one may not be.
    """
    settings = [ReplaySettings(alpha=a) for a in ALPHA_GRID]
    values = np.concatenate([ep.variance.reshape(-1) for ep in episodes]) if episodes else np.zeros(0)
    values = values[values > 0]
    if values.size:
        lo, hi = np.percentile(values, [5.0, 95.0])
        hi = max(hi, lo * 1.0001)
        taus = [float(f"{t:.2g}") for t in np.geomspace(lo, hi, TAU_GRID_SIZE)]
        settings += [ReplaySettings(alpha=None, tau=t) for t in _unique(taus)]
    return settings


def sweep(
    run: Run | Sequence[Episode],
    settings: Iterable[Mapping[str, Any] | ReplaySettings] | None = None,
    *,
    methods: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Replay every setting and correlate its ``N_exec`` with phase (the paper's phase-correlation scan).

    Returns:
        One dict per setting: ``{"label", "mode" ("alpha"|"tau"), "value", "settings", **phase_correlation}``.
    """
    episodes = tuple(select_episodes(run, methods) if isinstance(run, Run) else run)
    if not episodes:
        raise ValueError("no episodes to replay")
    chosen = default_sweep_settings(episodes) if settings is None else [ReplaySettings.from_mapping(s) for s in settings]
    out = []
    for config in chosen:
        result = replay(episodes, config)
        out.append({
            "label": config.label,
            "mode": "alpha" if config.adaptive else "tau",
            "value": config.alpha if config.adaptive else config.tau,
            "settings": config.to_dict(),
            **phase_correlation(result),
        })
    return out


def online_consistency(run: Run) -> list[dict[str, Any]]:
    """Replay each DVAC method with its own recorded strategy on its own traces and count agreement.

    Identical settings on the identical variance sequence must reproduce the recorded ``N_exec`` call
    for call; a mismatch means the trace or the rule changed (or a dtype differed, see :func:`replay`).

    Returns:
        Per DVAC method: ``{"method", "calls", "matching_calls", "episodes", "matching_episodes"}``.
    """
    out = []
    for method in _unique(key.method for key in run.units):
        if run.method_kind(method) != "dvac":
            continue
        episodes = select_episodes(run, [method])
        result = replay(episodes, ReplaySettings.from_mapping(run.strategy(method)))
        same = [np.array_equal(a, ep.n_exec) for a, ep in zip(result.n_exec, episodes, strict=True)]
        out.append({
            "method": method,
            "calls": int(sum(ep.n_exec.size for ep in episodes)),
            "matching_calls": int(sum(int(np.sum(a == ep.n_exec)) for a, ep in zip(result.n_exec, episodes, strict=True))),
            "episodes": len(episodes),
            "matching_episodes": int(sum(same)),
        })
    return out


# --------------------------------------------------------------------------------------------------
# Variance-versus-phase analyses (independent of the replayed setting)
# --------------------------------------------------------------------------------------------------


def episode_vtotal_correlation(episodes: Sequence[Episode]) -> list[dict[str, Any]]:
    """Per episode, the point-biserial correlation of ``V_total`` per call with the phase at the call.

    Returns:
        One dict per episode: ``{"task", "condition", "method", "seed", "r", "p", "neg_log10_p", "n",
        "reason", "mean_v_total"}``. Episodes that never (or always) operate give nan with a reason.
    """
    out = []
    for ep in episodes:
        entry = _correlation_entry(ep.v_total, ep.call_phase)
        out.append({"task": ep.task, "condition": ep.condition, "method": ep.method, "seed": ep.seed, **entry,
                    "mean_v_total": float(ep.v_total.mean()) if ep.v_total.size else math.nan})
    return out


def log10_vtotal_by_phase(episodes: Sequence[Episode]) -> dict[str, dict[str, np.ndarray]]:
    """``log10 V_total`` per call split by phase, per task.

    Returns:
        ``{task: {"moving": (N0,), "operating": (N1,), "nonpositive": int count excluded}}``; calls with
        ``V_total <= 0`` have no logarithm and are counted, not plotted.
    """
    out: dict[str, dict[str, Any]] = {}
    for task in _unique(ep.task for ep in episodes):
        eps = [ep for ep in episodes if ep.task == task]
        v = np.concatenate([ep.v_total for ep in eps])
        phase = np.concatenate([ep.call_phase for ep in eps])
        positive = v > 0
        logs = np.log10(np.where(positive, v, 1.0))
        out[task] = {
            "moving": logs[positive & (phase == 0)],
            "operating": logs[positive & (phase == 1)],
            "nonpositive": int(np.sum(~positive)),
        }
    return out


def _describe(values: np.ndarray) -> dict[str, Any]:
    if not values.size:
        return {"n": 0, "mean": math.nan, "min": math.nan, "q1": math.nan, "median": math.nan, "q3": math.nan, "max": math.nan}
    q = np.percentile(values, [0, 25, 50, 75, 100])
    return {"n": int(values.size), "mean": float(values.mean()), "min": float(q[0]), "q1": float(q[1]),
            "median": float(q[2]), "q3": float(q[3]), "max": float(q[4])}


def vtotal_phase_distribution(episodes: Sequence[Episode]) -> dict[str, dict[str, Any]]:
    """Quantiles of ``log10 V_total`` by phase per task: ``{task: {"moving": stats, "operating": stats, "nonpositive"}}``."""
    return {
        task: {"moving": _describe(d["moving"]), "operating": _describe(d["operating"]), "nonpositive": d["nonpositive"]}
        for task, d in log10_vtotal_by_phase(episodes).items()
    }


def phase_change_near(operating: np.ndarray, radius: int = 2) -> np.ndarray:
    """Whether a phase change lies within ``radius`` steps of each step.

    A change happens *at* step ``j >= 1`` when ``operating[j] != operating[j - 1]``; step ``s`` is flagged
    when some change ``j`` has ``|j - s| <= radius``.

    Args:
        operating: int (T,) phase labels.
        radius: half-width of the neighbourhood, >= 0.

    Returns:
        int8 (T,) flags.
    """
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got radius={radius!r}")
    labels = np.asarray(operating).reshape(-1)
    changes = np.zeros(labels.shape[0], dtype=np.int64)
    if labels.size > 1:
        changes[1:] = labels[1:] != labels[:-1]
    # Sliding-window sum of change indicators over [s - radius, s + radius] via a cumulative sum.
    padded = np.concatenate([np.zeros(radius, dtype=np.int64), changes, np.zeros(radius, dtype=np.int64)])
    cumulative = np.concatenate([[0], np.cumsum(padded)])
    near = cumulative[2 * radius + 1 :] - cumulative[: -(2 * radius + 1)] > 0
    return near.astype(np.int8)


def future_aligned_correlation(episodes: Sequence[Episode], *, change_radius: int = 2) -> dict[str, Any]:
    """Correlate each chunk's ``V(k)`` with the phase ``k`` steps later (not in the paper).

    For a call at step ``t`` with variance ``V(0..H-1)``, the action at index ``k`` would run at step
    ``t + k``; pairs with ``t + k < steps`` are pooled over calls and episodes, per ``k``. Two targets:
    the phase at ``t + k`` (``r_phase``) and "a phase change within ``change_radius`` steps of ``t + k``"
    (``r_change``, see :func:`phase_change_near`).

    Returns:
        ``{"pooled": curves, "per_task": {task: curves}}`` with ``curves = {"k": [0..H-1], "r_phase",
        "p_phase", "r_change", "p_change", "n"}``, lists of length H (the largest chunk size among the
        episodes; shorter chunks contribute where defined). Undefined correlations are nan.
    """
    per_task = {task: _future_curves([ep for ep in episodes if ep.task == task], change_radius)
                for task in _unique(ep.task for ep in episodes)}
    return {"pooled": _future_curves(episodes, change_radius), "per_task": per_task}


def _future_curves(episodes: Sequence[Episode], change_radius: int) -> dict[str, list[Any]]:
    horizon = max((ep.chunk_size for ep in episodes), default=0)
    # Flatten every valid (call, k) pair of every episode, then split by k.
    index_k, values = [np.zeros(0, dtype=np.int64)], [np.zeros(0)]
    phase_at, change_at = [np.zeros(0, dtype=np.int8)], [np.zeros(0, dtype=np.int8)]
    for ep in episodes:
        if not ep.call_steps.size:
            continue
        ks = np.arange(ep.chunk_size)
        target = ep.call_steps[:, None] + ks[None, :]  # (C, H): the step at which index k would run
        valid = target < ep.steps
        index_k.append(np.broadcast_to(ks, target.shape)[valid])
        values.append(ep.variance[valid])
        phase_at.append(ep.operating[target[valid]])
        change_at.append(phase_change_near(ep.operating, change_radius)[target[valid]])
    all_k, all_v = np.concatenate(index_k), np.concatenate(values)
    all_phase, all_change = np.concatenate(phase_at), np.concatenate(change_at)
    curves: dict[str, list[Any]] = {"k": list(range(horizon)), "r_phase": [], "p_phase": [], "r_change": [],
                                    "p_change": [], "n": []}
    for k in range(horizon):
        at_k = all_k == k
        r, p = point_biserial(all_v[at_k], all_phase[at_k])
        rc, pc = point_biserial(all_v[at_k], all_change[at_k])
        curves["r_phase"].append(r)
        curves["p_phase"].append(p)
        curves["r_change"].append(rc)
        curves["p_change"].append(pc)
        curves["n"].append(int(np.sum(at_k)))
    return curves


def latency_table(run: Run, latency_s: float = DEFAULT_LATENCY_S) -> list[dict[str, Any]]:
    """Latency-aware mean task time per unit, at the run's measured latency and at ``latency_s``.

    Returns:
        Per unit: ``{"task", "condition", "method", "steps_mean", "replans_mean", "measured_latency_s",
        "time_measured_s", "latency_s", "time_at_latency_s"}``.
    """
    rows = []
    for key in run.units:
        eps = run.episodes[key]
        steps = np.array([ep.steps for ep in eps], dtype=np.float64)
        calls = np.array([ep.policy_calls for ep in eps], dtype=np.float64)
        measured = math.nan
        if math.isfinite(run.policy_latency_s) and math.isfinite(run.control_period_s):
            measured = float(task_time_s(steps, calls, control_period_s=run.control_period_s,
                                         latency_s=run.policy_latency_s).mean())
        at_latency = math.nan
        if math.isfinite(run.control_period_s):
            at_latency = float(task_time_s(steps, calls, control_period_s=run.control_period_s,
                                           latency_s=latency_s).mean())
        rows.append({**key._asdict(), "steps_mean": float(steps.mean()), "replans_mean": float(calls.mean()),
                     "measured_latency_s": run.policy_latency_s, "time_measured_s": measured,
                     "latency_s": latency_s, "time_at_latency_s": at_latency})
    return rows


def _segments(labels: np.ndarray) -> int:
    """Number of maximal runs of 1 in a 0/1 array."""
    if not labels.size:
        return 0
    padded = np.concatenate([[0], labels.astype(np.int8), [0]])
    return int(np.sum(np.diff(padded) == 1))


def phase_label_stats(run: Run) -> list[dict[str, Any]]:
    """Sanity table of the phase labels per task, over every episode of the run.

    Returns:
        Per task: ``{"task", "episodes", "steps", "fraction_operating", "segments_per_episode_mean",
        "episodes_without_operating"}``. A labeller that never (or always) fires shows up here first.
    """
    rows = []
    for task in run.tasks:
        eps = [ep for ep in run.all_episodes if ep.task == task]
        steps = sum(ep.steps for ep in eps)
        operating = sum(int(ep.operating.sum()) for ep in eps)
        segments = [_segments(ep.operating) for ep in eps]
        rows.append({
            "task": task,
            "episodes": len(eps),
            "steps": steps,
            "fraction_operating": operating / steps if steps else math.nan,
            "segments_per_episode_mean": float(np.mean(segments)) if segments else math.nan,
            "episodes_without_operating": int(sum(s == 0 for s in segments)),
        })
    return rows


def analyze(
    run_dir: str | os.PathLike[str] | Run,
    settings: Iterable[Mapping[str, Any] | ReplaySettings] | None = None,
    *,
    methods: Sequence[str] | None = None,
    latency_s: float = DEFAULT_LATENCY_S,
    write: bool = True,
) -> dict[str, Any]:
    """The ``dvac analyze`` command: sweep settings offline and write ``RUN_DIR/analysis.json``.

    Args:
        run_dir: a run directory (or an already loaded :class:`Run`).
        settings: the settings to replay; default :func:`default_sweep_settings` (20 settings).
        methods: whose traces to analyse; default every fixed-horizon baseline (the paper's scan).
        latency_s: hypothetical per-call latency for the latency-aware time table.
        write: write ``analysis.json`` atomically (set False to only compute).

    Returns:
        The analysis dict (also the file's content): ``sweep``, ``episode_vtotal_correlation``,
        ``vtotal_by_phase``, ``future_aligned``, ``latency``, ``phase_labels``, ``online_consistency``,
        plus which episodes were used and what is missing.
    """
    run = run_dir if isinstance(run_dir, Run) else load_run(run_dir)
    episodes = select_episodes(run, methods)
    if not episodes:
        raise ValueError(f"nothing to analyse: the run at {str(run.run_dir)!r} has no finished episodes")
    data = {
        "format_version": FORMAT_VERSION,
        "replay_note": REPLAY_NOTE,
        "episodes_used": {"methods": _unique(ep.method for ep in episodes), "count": len(episodes),
                          "calls": int(sum(ep.n_exec.size for ep in episodes))},
        "sweep": sweep(episodes, settings),
        "episode_vtotal_correlation": episode_vtotal_correlation(episodes),
        "vtotal_by_phase": vtotal_phase_distribution(episodes),
        "future_aligned": future_aligned_correlation(episodes),
        "latency": latency_table(run, latency_s),
        "phase_labels": phase_label_stats(run),
        "online_consistency": online_consistency(run),
        "missing": [dict(m) for m in run.missing],
        "notes": list(run.notes),
    }
    if write:
        atomic_write_json(run.run_dir / ANALYSIS_FILE, data)
    return to_jsonable(data)


# --------------------------------------------------------------------------------------------------
# Synthetic runs (tests, benchmarks, demos)
# --------------------------------------------------------------------------------------------------

DEFAULT_SYNTHETIC_METHODS: dict[str, dict[str, Any]] = {
    "fixed-1": {"kind": "fixed", "n": 1},
    "fixed-2": {"kind": "fixed", "n": 2},
    "fixed-4": {"kind": "fixed", "n": 4},
    "fixed-8": {"kind": "fixed", "n": 8},
    "fixed-16": {"kind": "fixed", "n": 16},
    "dvac-alpha1": {"kind": "dvac", "alpha": 1.0, "tau": None, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    "dvac-alpha2": {"kind": "dvac", "alpha": 2.0, "tau": None, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    "dvac-alpha3": {"kind": "dvac", "alpha": 3.0, "tau": None, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    "dvac-tau0.003": {"kind": "dvac", "alpha": None, "tau": 0.003, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    "dvac-tau0.01": {"kind": "dvac", "alpha": None, "tau": 0.01, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
}
"""A quick-preset-like method list: 5 fixed horizons and 5 DVAC settings."""


def _synthetic_phases(rng: np.random.Generator, max_steps: int) -> np.ndarray:
    """int8 (max_steps,): MOVING with 1-3 OPERATING segments of 8-30 steps (approach, grasp, place...)."""
    labels = np.zeros(max_steps, dtype=np.int8)
    for _ in range(int(rng.integers(1, 4))):
        length = int(rng.integers(8, 31))
        start = int(rng.integers(5, max(6, max_steps - length)))
        labels[start : start + length] = 1
    return labels


def write_synthetic_run(
    run_dir: str | os.PathLike[str],
    *,
    tasks: Sequence[str] = ("reach-v3", "peg-insert-side-v3", "drawer-open-v3"),
    conditions: Sequence[str] = ("clean",),
    methods: Mapping[str, Mapping[str, Any]] | None = None,
    episodes_per_unit: int = 10,
    chunk_size: int = 16,
    max_steps: int = 150,
    num_steps: int = 10,
    policy_latency_s: float = 0.02,
    control_period_s: float = 0.0125,
    seed: int = 0,
) -> Path:
    """Write a fake but internally consistent run directory (format_version 1).

    The process, all seeded from ``seed``: per (task, condition, episode seed) a phase layout and a
    variance field ``V_t(k) = s * (1 + 9 * operating[t + k]) * (1 + 0.05 k) * exp(0.3 * noise[t, k])``
    with an episode scale ``s = 10**U(-3.5, -2)`` (scale varies across episodes, as the paper observes),
    identical for every method so that seeds pair. Each method is then executed online: fixed-``n``
    executes ``n`` actions per call; DVAC methods decide with :class:`dvac.DVAC` on the variance of the
    state they reach. Success is Bernoulli with a probability that falls with the mean executed length
    during OPERATING calls. ``steps_to_success`` is the end of the last OPERATING segment plus a few
    steps; successful episodes stop 3 steps after it, failures run ``max_steps``.

    Returns:
        The run directory path.
    """
    if episodes_per_unit < 1:
        raise ValueError(f"episodes_per_unit must be >= 1, got episodes_per_unit={episodes_per_unit}")
    if chunk_size < 1 or max_steps < 40:
        raise ValueError(f"need chunk_size >= 1 and max_steps >= 40, got chunk_size={chunk_size}, max_steps={max_steps}")
    methods = dict(DEFAULT_SYNTHETIC_METHODS if methods is None else methods)
    rule_class = _dvac_class()
    run_dir = Path(run_dir)
    (run_dir / EPISODES_DIR).mkdir(parents=True, exist_ok=True)
    seeds = [1_000_000 + 7 * i for i in range(episodes_per_unit)]
    units = []
    for t_index, task in enumerate(tasks):
        for c_index, condition in enumerate(conditions):
            for m_index, (method, strategy) in enumerate(methods.items()):
                units.append({"task": task, "condition": condition, "method": method, "seeds": seeds})
                lines = []
                for episode_seed in seeds:
                    world = np.random.default_rng([seed, t_index, c_index, episode_seed])
                    phases = _synthetic_phases(world, max_steps)
                    scale = 10.0 ** world.uniform(-3.5, -2.0)
                    noise = world.normal(size=(max_steps, chunk_size))
                    future = np.minimum(np.arange(max_steps)[:, None] + np.arange(chunk_size)[None, :], max_steps - 1)
                    field_v = scale * (1 + 9.0 * phases[future]) * (1 + 0.05 * np.arange(chunk_size)) * np.exp(0.3 * noise)
                    if strategy["kind"] == "dvac":
                        kwargs = ReplaySettings.from_mapping(strategy).rule_kwargs()
                        rule = rule_class(**kwargs, num_envs=1)
                    trace = []
                    step = 0
                    while step < max_steps:  # execute over the full horizon, truncate once the outcome is known
                        variance = field_v[step]
                        if strategy["kind"] == "dvac":
                            decision = rule.decide_detailed(variance[None, :])
                            n, tau = int(decision.n_exec[0]), float(decision.tau[0])
                        else:
                            n, tau = int(strategy["n"]), None
                        trace.append({"step": step, "n_exec": n, "tau": tau, "v_total": float(variance.sum()),
                                      "variance": [float(v) for v in variance]})
                        step += n
                    operating_calls = [c["n_exec"] for c in trace if phases[c["step"]] == 1]
                    mean_operating_len = float(np.mean(operating_calls)) if operating_calls else 1.0
                    p_success = 0.95 - 0.5 * (mean_operating_len - 1) / max(chunk_size - 1, 1)
                    outcome = np.random.default_rng([seed, t_index, c_index, episode_seed, m_index, 1])
                    success = bool(outcome.random() < p_success)
                    last_op = int(np.flatnonzero(phases)[-1]) if phases.any() else max_steps // 2
                    steps_to_success = min(max_steps - 1, last_op + 1 + int(outcome.integers(0, 5))) if success else None
                    steps = min(max_steps, steps_to_success + 3) if success else max_steps
                    trace = [c for c in trace if c["step"] < steps]
                    exec_lengths = [min(c["n_exec"], steps - c["step"]) for c in trace]
                    lines.append(json.dumps({
                        "task": task, "condition": condition, "method": method, "strategy": dict(strategy),
                        "seed": episode_seed, "success": success, "steps": steps, "steps_to_success": steps_to_success,
                        "policy_calls": len(trace), "nfe": len(trace) * num_steps, "exec_lengths": exec_lengths,
                        "inference_time_s": round(len(trace) * policy_latency_s * float(outcome.uniform(0.9, 1.1)), 6),
                        "sim_time_s": round(steps * 0.003, 6), "chunk_size": chunk_size,
                        "operating": phases[:steps].tolist(), "trace": trace,
                    }))
                path = run_dir / EPISODES_DIR / UnitKey(task, condition, method).filename
                path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    atomic_write_json(run_dir / "run.json", {
        "format_version": FORMAT_VERSION,
        "preset": "synthetic",
        "config": {"synthetic": True, "seed": seed, "chunk_size": chunk_size, "max_steps": max_steps,
                   "num_steps": num_steps, "episodes_per_unit": episodes_per_unit},
        "versions": {"dvac": "synthetic", "numpy": np.__version__},
        "expected_units": units,
        "policy_latency_s": policy_latency_s,
        "control_period_s": control_period_s,
    })
    return run_dir
