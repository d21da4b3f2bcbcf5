"""The executor extension points: shadow queries, S samples, chosen chunks, signals, counters, noise keys."""

from __future__ import annotations

import numpy as np
import pytest

import dvac
from dvac.execution import ChunkExecutor, Plan
from execution.scripted import ScriptedPlan, index_plan, step_obs


class EveryStepAdoptOnEven(ChunkExecutor):
    """A query every step; the chunk is adopted (4 actions) only at even steps or when the queue is empty."""

    counts_actions = True

    def _due(self):
        return np.ones(self.num_envs, dtype=bool)

    def _plan(self, output, variance, env_ids):
        b = len(env_ids)
        adopt = (self.steps[env_ids] % 2 == 0) | (self._remaining[env_ids] == 0)
        return Plan(n_exec=np.full(b, 4), adopt=adopt, signals={"step_seen": self.steps[env_ids], "const": None})


def test_shadow_queries_count_nfe_not_replans():
    ex = EveryStepAdoptOnEven(ScriptedPlan(index_plan(8), nfe=10), num_envs=2, record=True)
    out = [ex.act(step_obs(2, t))[0] for t in range(6)]
    assert [a.tolist() for a in out] == [[0, 0], [0, 1], [2, 0], [2, 1], [4, 0], [4, 1]]
    assert ex.policy_calls.tolist() == [3, 3] and ex.queries.tolist() == [6, 6] and ex.nfe.tolist() == [60, 60]
    assert ex.exec_lengths[0] == [2, 2, 4]  # the first two chunks were cut after 2 actions by the next adoption
    recs = ex.pop_records(0)
    assert [r.adopted for r in recs] == [True, False] * 3 and [r.n_exec for r in recs] == [2, 0, 2, 0, 4, 0]
    assert [r.signals["step_seen"] for r in recs] == list(range(6)) and recs[0].signals["const"] is None
    assert recs[1].to_dict()["adopted"] is False and recs[1].to_dict()["step_seen"] == 1
    assert [r.call_index for r in recs] == [0, 1, 1, 2, 2, 3]


def test_declining_an_empty_queue_is_refused():
    class Decline(EveryStepAdoptOnEven):
        def _plan(self, output, variance, env_ids):
            return Plan(n_exec=np.full(len(env_ids), 4), adopt=np.zeros(len(env_ids), dtype=bool))

    with pytest.raises(ValueError, match=r"declined the chunk of environments \[0\] whose queue is empty"):
        Decline(ScriptedPlan(index_plan(8))).act(step_obs(1, 0))


class PickLastSample(ChunkExecutor):
    """S = 3 samples per query; executes the last one for 2 actions."""

    counts_actions = True

    def __init__(self, policy, **kw):
        super().__init__(policy, **kw)
        self.num_samples = 3

    def _plan(self, output, variance, env_ids):
        return Plan(n_exec=np.full(len(env_ids), 2), chunks=output.samples[:, -1])


def test_samples_protocol_and_costs():
    ex = PickLastSample(ScriptedPlan(index_plan(8), nfe=10, sample_offset=100.0), num_envs=2)
    out = np.stack([ex.act(step_obs(2, t)) for t in range(4)])
    assert out[:, 0, 0].tolist() == [200, 200, 202, 202]  # sample 2 = plan + 2 * 100
    assert ex.samples.tolist() == [6, 6] and ex.nfe.tolist() == [60, 60] and ex.policy_calls.tolist() == [2, 2]

    class NoSamples(ScriptedPlan):
        def predict_chunk(self, obs, num_samples=None):
            return super().predict_chunk(obs)

    with pytest.raises(ValueError, match=r"num_samples=3\) must return samples of shape \(1, 3, 8, 2\), got None"):
        PickLastSample(NoSamples(index_plan(8))).act(step_obs(1, 0))


def test_calls_policy_noise_step_and_reset_seeds():
    ex = dvac.FixedHorizon(ScriptedPlan(index_plan(8)), 3, num_envs=2)
    assert ex.calls_policy.tolist() == [True, True]
    ex.act(step_obs(2, 0))
    assert ex.calls_policy.tolist() == [False, False] and ex.noise_step.tolist() == [1, 1]
    ex.reset([1], seeds=[42])
    assert ex.seeds.tolist() == [-1, 42] and ex._episode_key(1) == (0, 42) and ex._episode_key(0) == (1, 0, 0)
    assert ex.calls_policy.tolist() == [False, True] and ex.queries.tolist() == [1, 0] and ex.chunk_step.tolist() == [0, -1]
    with pytest.raises(ValueError, match="seeds must be one integer >= 0 per reset environment"):
        ex.reset([0, 1], seeds=[3])


def test_bad_lengths_from_a_strategy():
    class TooLong(ChunkExecutor):
        def _execution_lengths(self, output, variance, env_ids):
            return np.full(len(env_ids), 9), None

    with pytest.raises(ValueError, match=r"TooLong chose N_exec=\[9\] outside \[1, H=8\]"):
        TooLong(ScriptedPlan(index_plan(8))).act(step_obs(1, 0))
