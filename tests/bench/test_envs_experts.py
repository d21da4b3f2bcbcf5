"""The scripted experts (dvac.bench.envs.experts): observation copies, warnings, clipping."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from dvac.bench.envs import (
    EnvConfig,
    expert_policy,
    make_env,
)
from dvac.bench.envs.metaworld_env import _make_metaworld_env

# -- experts -----------------------------------------------------------------------------


def test_expert_policy_copies_the_observation_silences_warnings_and_clips():
    expert = expert_policy("door-open")
    env = make_env(EnvConfig("door-open"), seed=0)
    obs, _ = env.reset()
    for _ in range(30):
        before = obs.copy()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            action = expert(obs)
        assert caught == []
        np.testing.assert_array_equal(obs, before)  # door's expert writes into its input
        assert action.shape == (4,) and action.dtype == np.float32
        assert np.all(np.abs(action) <= 1.0)
        obs, *_ = env.step(action)
    batch = expert(np.stack([obs, obs]))
    assert batch.shape == (2, 4)
    np.testing.assert_array_equal(batch[0], expert(obs))
    with pytest.raises(ValueError, match="obs"):
        expert(np.zeros(5))


def test_clipping_the_expert_changes_nothing_metaworld_would_execute():
    from metaworld.policies import ENV_POLICY_MAP

    raw_expert = ENV_POLICY_MAP["pick-place-v3"]()
    expert = expert_policy("pick-place")
    envs = [_make_metaworld_env("pick-place-v3") for _ in range(2)]
    observations = []
    for env in envs:
        env.seed(0)
        observations.append(env.reset()[0])
    saw_out_of_range = False
    for _ in range(60):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            raw_action = raw_expert.get_action(observations[0].copy())
        saw_out_of_range |= bool(np.any(np.abs(raw_action) > 1))
        observations[0] = envs[0].step(raw_action)[0]
        observations[1] = envs[1].step(expert(observations[1]))[0]
        np.testing.assert_array_equal(observations[0], observations[1])
    assert saw_out_of_range  # the comparison did exercise the clipping
