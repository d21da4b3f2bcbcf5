"""The record of one scripted-expert rollout, shared by collection, recovery bookkeeping and storage."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ExpertEpisode"]


@dataclass(frozen=True)
class ExpertEpisode:
    """One scripted-expert rollout (arrays are per frame, ``T`` frames)."""

    layout_seed: int
    success: bool
    first_success_step: int | None
    perturbed: bool  # the ``perturbed`` condition displaced something in this episode
    observations: np.ndarray  # (T, 39) float32
    actions: np.ndarray  # (T, 4) float32, clean expert labels
    executed_actions: np.ndarray  # (T, 4) float32
    rewards: np.ndarray  # (T,) float32
    successes: np.ndarray  # (T,) bool
    operating_raw: np.ndarray  # (T,) bool
    perturbations: tuple = ()  # PerturbationRecord of every displacement applied, in step order
    mode: int | None = None  # the expert's mode (dvac.bench.envs.modes); None: MetaWorld's expert unchanged
    choice_window: tuple[int, int] | None = None  # [start, stop) steps where the modes part; None: none
