"""The rollouts' flow noise: common random numbers keyed by (layout seed, control step, sample).

Every policy call of an evaluation draws its noise from its own episode's layout seed and the step it plans
at, so an episode's numbers do not depend on which other episodes share its batch, and every
single-sample method sees the same noise at the same state (paired comparisons). The hindsight oracle's
look-ahead replays the same stream; the expected-outcome oracle's replicates (``oracle-hindsight-e<R>``) draw
their own (:func:`lookahead_noise`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["flow_noise", "lookahead_noise", "rollout_noise"]


def flow_noise(seed: int, step: int, shape: tuple[int, int], sample: int = 0) -> np.ndarray:
    """Flow noise of the chunk planned at ``step`` of the episode with layout ``seed``: reproducible per env.

    Sample 0 is the noise every single-sample method gets at that step (common random numbers across
    methods); extra samples j > 0 of a multi-sample method have their own streams.
    """
    key = [seed, step, 0xF10] if sample == 0 else [seed, step, 0xF10, sample]
    return np.random.default_rng(key).standard_normal(shape).astype(np.float32)


_LOOKAHEAD_STREAM = 0xE7A5
"""Last word of a look-ahead replicate's key: NumPy's SeedSequence pads keys with zeros, so a key ending in
a replicate or step index 0 could equal a shorter key; a nonzero last word keeps the streams apart."""


def lookahead_noise(seed: int, decision_step: int, replicate: int, step: int, shape: tuple[int, int]) -> np.ndarray:
    """Flow noise of a look-ahead query at ``step`` in replicate ``replicate`` of the expected-outcome
    oracle's decision at ``decision_step`` (episode of layout ``seed``): fresh, never the rollout's noise of
    (seed, step), the same for every candidate of that replicate, and a function of the key alone."""
    key = [seed, decision_step, replicate, step, _LOOKAHEAD_STREAM]
    return np.random.default_rng(key).standard_normal(shape).astype(np.float32)


def rollout_noise(executor: Any, active: np.ndarray, seeds: Any, shape: tuple[int, int]) -> np.ndarray:
    """Noise for the rows of ``active`` that query the policy at this step (``executor.calls_policy``), keyed
    by (layout seed, ``executor.noise_step``); zeros for the others. (b, H, A), or (b, S, H, A) for S samples."""
    samples = executor.num_samples
    noise = np.zeros((len(active), samples, *shape), dtype=np.float32)
    keys = executor.noise_step[active]
    for j in np.flatnonzero(executor.calls_policy[active]):
        for k in range(samples):
            noise[j, k] = flow_noise(int(seeds[active[j]]), int(keys[j]), shape, k)
    return noise[:, 0] if samples == 1 else noise
