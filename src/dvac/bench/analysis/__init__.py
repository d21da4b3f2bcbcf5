"""Load a benchmark run directory, summarise it, and replay DVAC offline on its recorded traces.

This is the engine behind ``dvac analyze`` (writes ``analysis.json``, see :func:`analyze`) and the tables
of ``dvac report`` (writes ``summary.json``; see :mod:`dvac.bench.report`). Modules:

- :mod:`~dvac.bench.analysis.run`: the data model (:class:`Episode`, :class:`Run`) and :func:`load_run`;
- :mod:`~dvac.bench.analysis.summary`: ``summary.json``, paired McNemar tests, latency-aware task time;
- :mod:`~dvac.bench.analysis.frontier`: the fixed-horizon cost frontier, frontier and null-model gaps;
- :mod:`~dvac.bench.analysis.offline_replay`: :func:`replay`, :func:`sweep`, :func:`online_consistency`;
- :mod:`~dvac.bench.analysis.phase_stats`: N_exec and V_total against the phase labels.

The run directory's layout, unit key and plan are :mod:`dvac.rundir`'s; this package reads them.

Every method, fixed-horizon ones included, records the denoising variance ``V(0..H-1)`` of every
policy call, so any DVAC setting can be *replayed* offline on any trace. A strategy of any kind loads;
the paired tests and the default replay traces single out kinds ``"dvac"`` and ``"fixed"``.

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

import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from dvac.bench.analysis.choice_window import choice_window_summary
from dvac.bench.analysis.frontier import (
    DEFAULT_BASELINE,
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_RESAMPLES,
    case_frontier,
    envelope_indices,
    frontier_at,
    null_curve_at,
)
from dvac.bench.analysis.offline_replay import (
    ALPHA_GRID,
    REPLAY_NOTE,
    TAU_GRID_SIZE,
    ReplayResult,
    ReplaySettings,
    default_sweep_settings,
    online_consistency,
    phase_correlation,
    replay,
    sweep,
)
from dvac.bench.analysis.phase_stats import (
    episode_vtotal_correlation,
    future_aligned_correlation,
    log10_vtotal_by_phase,
    phase_change_near,
    phase_label_stats,
    vtotal_phase_distribution,
)
from dvac.bench.analysis.run import (
    Episode,
    Run,
    load_run,
    select_episodes,
    unique,
)
from dvac.bench.analysis.signal_map import signal_map
from dvac.bench.analysis.summary import (
    DEFAULT_LATENCY_S,
    frontier_cases,
    latency_table,
    summarize,
    task_time_s,
)
from dvac.bench.decisions import LABEL_KIND, load_decisions
from dvac.records import atomic_write_json, to_jsonable
from dvac.rundir import ANALYSIS_FILE, FORMAT_VERSION

__all__ = [
    "DEFAULT_LATENCY_S",
    "REPLAY_NOTE",
    "ALPHA_GRID",
    "TAU_GRID_SIZE",
    "Episode",
    "Run",
    "ReplaySettings",
    "ReplayResult",
    "load_run",
    "summarize",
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
    "DEFAULT_BASELINE",
    "DEFAULT_BOOTSTRAP_SEED",
    "DEFAULT_RESAMPLES",
    "envelope_indices",
    "frontier_at",
    "null_curve_at",
    "case_frontier",
    "frontier_cases",
]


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
        plus which episodes were used and what is missing; ``signal_map``
        (:func:`~dvac.bench.analysis.signal_map.signal_map`) when the run has ``oracle-label`` episodes.
    """
    run = run_dir if isinstance(run_dir, Run) else load_run(run_dir)
    episodes = select_episodes(run, methods)
    if not episodes:
        raise ValueError(f"nothing to analyse: the run at {str(run.run_dir)!r} has no finished episodes")
    data = {
        "format_version": FORMAT_VERSION,
        "replay_note": REPLAY_NOTE,
        "episodes_used": {"methods": unique(ep.method for ep in episodes), "count": len(episodes),
                          "calls": int(sum(ep.n_exec.size for ep in episodes))},
        "sweep": sweep(episodes, settings),
        "episode_vtotal_correlation": episode_vtotal_correlation(episodes),
        "vtotal_by_phase": vtotal_phase_distribution(episodes),
        "future_aligned": future_aligned_correlation(episodes),
        "latency": latency_table(run, latency_s),
        "phase_labels": phase_label_stats(run),
        "online_consistency": online_consistency(run),
        "choice_window": choice_window_summary(run),
        "missing": [dict(m) for m in run.missing],
        "notes": list(run.notes),
    }
    if any(ep.kind == LABEL_KIND for ep in run.all_episodes):  # oracle-labelled decisions: the signal map
        data["signal_map"] = signal_map(load_decisions(run.run_dir))
    if write:
        atomic_write_json(run.run_dir / ANALYSIS_FILE, data)
    return to_jsonable(data)
