"""The data that crosses the executor boundary: ChunkOutput, the ChunkPolicy protocol, Plan, DecisionRecord.

A policy returns a :class:`ChunkOutput` per query; a strategy turns it into a :class:`Plan` (how long to run
the chunk, whether to adopt it, what it saw); every query can leave a :class:`DecisionRecord`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .._array import array_namespace, device, is_array

__all__ = ["ChunkOutput", "ChunkPolicy", "DecisionRecord", "Plan", "take_rows", "batch_size"]


@dataclass(frozen=True)
class ChunkOutput:
    """What a chunk policy returns for a batch of b observations."""

    actions: Any
    """Action chunks, (b, H, A), in the environment's action space (sample 0 when several are drawn)."""
    variance: Any | None = None
    """Tail variance V(k), (b, H), computed in the policy's normalized action space; optional."""
    estimates: Any | None = None
    """Tail clean estimates, (b, L, H, D); used to compute the variance when ``variance`` is None."""
    nfe: int = 0
    """Network (velocity) evaluations this call spent per environment (M for an Euler sampler, S*M for S samples)."""
    samples: Any | None = None
    """S independent chunks per row, (b, S, H, A), environment space, ``samples[:, 0] == actions``; returned when
    the executor asks ``predict_chunk(obs, num_samples=S)`` with S > 1, else None."""
    sample_variances: Any | None = None
    """V(k) of every sample, (b, S, H), normalized space (``[:, 0]`` is ``variance``); optional."""

    def __post_init__(self) -> None:
        # A cost is counted, never negative: a wrong nfe would silently shift every NFE-axis comparison.
        if isinstance(self.nfe, bool) or not isinstance(self.nfe, int | np.integer) or self.nfe < 0:
            raise ValueError(f"nfe must be an integer >= 0 (network evaluations per environment), got nfe={self.nfe!r}")


@runtime_checkable
class ChunkPolicy(Protocol):
    """A policy that predicts action chunks for a batch of observations.

    Executors with ``num_samples == S > 1`` call ``predict_chunk(obs, num_samples=S)`` and need
    ``ChunkOutput.samples``; with S = 1 they call ``predict_chunk(obs)`` without the keyword, so a single-sample
    policy need not accept it.
    """

    chunk_size: int
    action_dim: int

    def predict_chunk(self, obs: Any) -> ChunkOutput:  # pragma: no cover - protocol
        ...


@dataclass(frozen=True)
class DecisionRecord:
    """One policy query (committed or shadow) for one environment."""

    env_id: int
    episode: int
    """Per-environment episode counter (incremented by reset)."""
    call_index: int
    """Chunks adopted so far in this episode before this query (0-based)."""
    step: int
    """Control step (within the episode) at which the chunk was planned."""
    n_exec: int
    """Actions executed from this chunk (0 when it was not adopted)."""
    tau: float | None
    """Threshold used, or None for strategies without one (fixed horizons)."""
    v_total: float | None
    """sum_k V(k), or None when the policy returned no variance."""
    variance: list[float] | None = field(default=None, repr=False)
    """V(0..H-1), or None when the policy returned no variance."""
    adopted: bool = True
    """False for a shadow query whose chunk was not executed (the old queue was kept)."""
    offset: int = 0
    """Chunk index of the first executed action (the latency d after the first call, else 0)."""
    signals: dict[str, Any] = field(default_factory=dict, repr=False)
    """Strategy-specific signals of this query (speeds, disagreement, spreads, ...), JSON-able."""

    def to_dict(self) -> dict[str, Any]:
        d = {"step": self.step, "n_exec": self.n_exec, "tau": self.tau, "v_total": self.v_total, "variance": self.variance}
        if not self.adopted:
            d["adopted"] = False
        if self.offset:
            d["offset"] = self.offset
        return {**d, **self.signals}


@dataclass(frozen=True)
class Plan:
    """What a strategy does with the chunks of one query; every array has one entry per queried row (b)."""

    n_exec: Any
    """(b,) ints in [1, H]: for a cutting strategy (``counts_actions = False``) the end index of the chunk's
    trusted prefix; for a counting one the number of actions to execute. The two agree when latency is 0."""
    tau: Any | None = None
    """(b,) threshold per row, recorded; None for strategies without one."""
    adopt: Any | None = None
    """(b,) bool: True switches to the new chunk (a committed call), False keeps the current queue (a shadow
    call, its NFE still counted). None adopts every row. A row whose queue is empty must adopt."""
    chunks: Any | None = None
    """(b, H, A) chunk to queue instead of ``output.actions`` (e.g. a selected sample); None: ``output.actions``."""
    signals: Mapping[str, Any] | None = None
    """Signals to record per row: each value a sequence or array with b rows (or None for all rows)."""


def batch_size(obs: Any) -> int:
    """Leading dimension of an observation batch (an array, or a possibly nested dict of arrays)."""
    if isinstance(obs, Mapping):
        sizes = {batch_size(v) for v in obs.values()}
        if len(sizes) != 1:
            raise ValueError(f"obs entries must share one batch size, got sizes {sorted(sizes)}")
        return sizes.pop()
    if is_array(obs) or isinstance(obs, np.ndarray):
        if obs.ndim == 0:
            raise ValueError("obs arrays must be batch first, got a 0-d array")
        return int(obs.shape[0])
    if isinstance(obs, list | tuple):
        return len(obs)
    raise ValueError(f"obs must be an array, a dict of arrays or a list, got {type(obs).__name__}")


def take_rows(obs: Any, rows: np.ndarray) -> Any:
    """Select rows of an observation batch (array, nested dict of arrays, or list) without leaving its device."""
    if isinstance(obs, Mapping):
        return {k: take_rows(v, rows) for k, v in obs.items()}
    if isinstance(obs, list | tuple):
        return type(obs)(obs[int(i)] for i in rows)
    xp = array_namespace(obs)
    return xp.take(obs, xp.asarray(rows, device=device(obs)), axis=0)
