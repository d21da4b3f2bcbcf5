"""The benchmark's simulator for strategies that look ahead (``oracle-hindsight``): a :class:`dvac.execution.Simulator`.

The oracle itself (:class:`dvac.execution.oracle.HindsightOracle`) is in the core and sees the simulator only
through that small interface; this module builds it from a rollout's in-process environments, so that
:func:`dvac.bench.evaluate.run_unit` hands it to every method whose ``Needs`` declare ``simulator``.
"""

from __future__ import annotations

from typing import Any

from dvac.execution import Simulator

__all__ = ["rollout_simulator"]


def rollout_simulator(policy: Any, envs: Any, env_config: Any, *, task_index: int | None = None) -> Simulator:
    """The simulator of one rollout: ``policy`` a FlowChunkPolicy, ``envs`` an in-process
    :class:`~dvac.bench.envs.SeededEnvBatch` (its ``get_state(slot)``), look-ahead envs made from ``env_config``;
    the look-ahead uses the same model and noise stream without the evaluation's batch padding. The
    expected-outcome oracle's replicates get fresh flow noise (:func:`~dvac.bench.noise.lookahead_noise`) and a
    fresh condition RNG (:meth:`~dvac.bench.envs.MetaWorldEnv.reseed_condition` of (decision step, replicate))."""
    from .envs import make_env
    from .noise import flow_noise, lookahead_noise
    from .policy import FlowChunkPolicy

    shape = (policy.chunk_size, policy.action_dim)
    lookahead = FlowChunkPolicy(policy.model, num_steps=policy.num_steps, tail=policy.tail)
    return Simulator(state_of=envs.get_state, make_env=lambda: make_env(env_config, seed=0),
                     noise_for=lambda seed, step: flow_noise(seed, step, shape), lookahead_policy=lookahead,
                     task_index=task_index,
                     replicate_noise_for=lambda seed, t, r, step: lookahead_noise(seed, t, r, step, shape),
                     reseed_lookahead=lambda env, t, r: env.reseed_condition(t, r))
