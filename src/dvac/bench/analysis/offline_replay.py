"""Offline replay of DVAC settings on recorded traces, the phase-correlation sweep, and the online check."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvac import DVAC
from dvac.bench.analysis.phase_stats import correlation_entry
from dvac.bench.analysis.run import Episode, Run, select_episodes, unique
from dvac.rule import DVACConfig

__all__ = [
    "REPLAY_NOTE",
    "ReplaySettings",
    "ReplayResult",
    "replay",
    "phase_correlation",
    "ALPHA_GRID",
    "TAU_GRID_SIZE",
    "default_sweep_settings",
    "sweep",
    "online_consistency",
]

REPLAY_NOTE = (  # written into analysis.json and quoted by the report
    "Offline replay: per episode a fresh rule decides on each recorded call's variance in order. "
    "Online, the executed lengths decide which states get a call, so on a trace recorded with other "
    "settings these are the decisions at the recorded states, not a new trajectory."
)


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
    :mod:`dvac.bench.analysis` docstring for what replay on a trace recorded with other settings means.
    """
    config = ReplaySettings.from_mapping(settings)
    episodes = tuple(select_episodes(run, methods) if isinstance(run, Run) else run)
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
        rule = DVAC(**config.rule_kwargs(), num_envs=len(indices))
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


def phase_correlation(result: ReplayResult) -> dict[str, Any]:
    """Point-biserial correlation between replayed ``N_exec`` per call and the phase at the call.

    Returns:
        ``{"pooled": entry, "per_task": {task: entry}}`` where an entry is ``{"r", "p", "neg_log10_p", "n",
        "reason", "n_exec_mean", "n_exec_mean_moving", "n_exec_mean_operating"}``; ``reason`` is None unless
        the correlation is undefined (then ``r`` and ``p`` are nan). Negative ``r`` = shorter chunks
        while OPERATING, the behaviour the paper reports for DVAC.
    """

    def entry(n_exec: np.ndarray, phase: np.ndarray) -> dict[str, Any]:
        out = correlation_entry(n_exec.astype(np.float64), phase)
        out["n_exec_mean"] = float(n_exec.mean()) if n_exec.size else math.nan
        out["n_exec_mean_moving"] = float(n_exec[phase == 0].mean()) if np.any(phase == 0) else math.nan
        out["n_exec_mean_operating"] = float(n_exec[phase == 1].mean()) if np.any(phase == 1) else math.nan
        return out

    per_task = {}
    for task in unique(ep.task for ep in result.episodes):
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
        settings += [ReplaySettings(alpha=None, tau=t) for t in unique(taus)]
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
    for method in unique(key.method for key in run.units):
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
