"""BID: coherence and contrast computed exactly, the known most coherent sample picked, n actions run, exact costs."""

from __future__ import annotations

import numpy as np
import pytest

import dvac
from dvac.execution import Needs, parse_method
from dvac.execution.bid import BIDConfig, BIDExecutor, backward_coherence, forward_contrast


class OffsetSamples:
    """Chunk planned at step s: value s + k at index k (a consistent plan); sample j adds offsets[j] (dim 0)."""

    chunk_size, action_dim = 8, 1

    def __init__(self, offsets, nfe=10):
        self.offsets = np.asarray(offsets, dtype=np.float64)
        self.nfe = nfe
        self.queries: list[dict] = []

    def predict_chunk(self, obs, num_samples=None):
        self.queries.append(obs)
        steps = np.asarray(obs["observation"] if isinstance(obs, dict) else obs)[:, 0]
        base = steps[:, None] + np.arange(8.0)[None]  # (b, H)
        samples = base[:, None, :, None] + self.offsets[None, :num_samples, None, None]
        return dvac.ChunkOutput(actions=samples[:, 0], nfe=self.nfe * num_samples, samples=samples)


def test_backward_coherence_is_the_decayed_mean_distance_over_the_overlap():
    samples = np.zeros((2, 4, 2))
    samples[1, :, 0] = [3.0, 0.0, 0.0, 4.0]
    rest = np.zeros((3, 2))
    # overlap 3: sample 1 distances [3, 0, 0]; weights 0.5^k / sum = [4, 2, 1] / 7
    np.testing.assert_allclose(backward_coherence(samples, rest, 0.5), [0.0, 12 / 7])
    np.testing.assert_allclose(backward_coherence(samples, rest, 1.0), [0.0, 1.0])
    assert backward_coherence(samples, np.zeros((0, 2)), 0.99).tolist() == [0.0, 0.0]


def test_forward_contrast_prefers_samples_near_the_strong_mode_and_far_from_the_weak_one():
    strong = np.array([0.0, 0.1, 0.2, 5.0])[:, None, None] * np.ones((4, 2, 1))
    weak = np.array([5.0, 5.1, 4.9, 5.2])[:, None, None] * np.ones((4, 2, 1))
    f = forward_contrast(strong, weak)
    # K = 2: sample 0: nearest strong 0.1, 0.2 -> 0.15, nearest weak 4.9, 5.0 -> 4.95; sample 3: 4.8, 4.9 and 0, 0.1
    np.testing.assert_allclose(f, [0.15 - 4.95, 0.1 - 4.85, 0.15 - 4.75, 4.85 - 0.05])
    assert int(np.argmin(f)) == 0


def test_bid_picks_the_sample_that_continues_the_old_plan():
    # sample 2 keeps the plan of the first call (offset 0 + 0.0), the others drift
    policy = OffsetSamples([0.0, 0.5, 0.02, -0.3])
    ex = BIDExecutor(policy, BIDConfig(samples=4, n=3), num_envs=1, record=True)
    out = [float(ex.act(np.array([[float(t)]]))[0, 0]) for t in range(9)]
    # first call: no previous chunk, sample 0 (offset 0). Later calls: the remainder of the previous
    # (chosen) chunk is s0 + k with offset o_prev; the closest sample has the offset closest to o_prev
    assert [r.signals["chosen"] for r in ex.records] == [0, 0, 0]
    assert out == [float(t) for t in range(9)]
    np.testing.assert_allclose(ex.records[1].signals["coherence"], [0.0, 0.5, 0.02, 0.3])
    assert ex.exec_lengths[0] == [3, 3, 3]
    assert ex.policy_calls.tolist() == [3] and ex.samples.tolist() == [12] and ex.nfe.tolist() == [120]


def test_bid_switches_to_the_known_most_coherent_sample():
    class Drifting(OffsetSamples):
        """Sample 0 drifts by +1 per call; sample 3 always reproduces the previous chosen chunk's plan."""

        def predict_chunk(self, obs, num_samples=None):
            out = super().predict_chunk(obs, num_samples)
            samples = out.samples.copy()
            samples[:, 0] += len(self.queries)
            return dvac.ChunkOutput(actions=samples[:, 0], nfe=out.nfe, samples=samples)

    ex = BIDExecutor(Drifting([0.0, 2.0, -2.0, 1.0]), BIDConfig(samples=4, n=4), num_envs=1, record=True)
    out = [float(ex.act(np.array([[float(t)]]))[0, 0]) for t in range(8)]
    # call 0 runs sample 0 = s + k + 1; at call 1 the old remainder is 4 + k + 1; candidates (step 4):
    # s0: 4+k+2, s1: 4+k+2, s2: 4+k-2, s3: 4+k+1 -> sample 3 (distance 0) wins
    assert [r.signals["chosen"] for r in ex.records] == [0, 3]
    assert out == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]


def test_forward_variant_queries_the_weak_policy_with_the_same_observations_and_counts_it():
    strong = OffsetSamples([0.0, 0.1, 0.2, 3.0])
    weak = OffsetSamples([2.9, 3.0, 3.1, 3.2], nfe=6)
    ex = BIDExecutor(strong, BIDConfig(samples=4, n=4, forward=True), weak_policy=weak, num_envs=1, record=True)
    obs = {"observation": np.array([[0.0]]), "noise": np.zeros((1, 4, 8, 1))}
    ex.act(obs)
    assert weak.queries[0] is strong.queries[0]  # same observations, same noise
    rec = ex.records[0]
    assert rec.signals["chosen"] == 0 and len(rec.signals["contrast"]) == 4
    assert ex.nfe.tolist() == [4 * 10 + 4 * 6] and ex.samples.tolist() == [8] and ex.policy_calls.tolist() == [1]
    with pytest.raises(ValueError, match="weak_policy"):
        BIDExecutor(strong, BIDConfig(samples=4, forward=True))


def test_names_and_build():
    assert parse_method("bid-N4").name == "bid-N4-n4"
    for name in ("bid-N4-n4", "bid-N8-n2-fwd", "bid-N4-n4-decay0.5"):
        assert parse_method(name).name == name
    spec = parse_method("bid-N4-n4-fwd")
    assert spec.needs == Needs(weak_policy=True, samples=4) and spec.strategy(16)["cost"]["samples_per_query"] == 8
    assert parse_method("bid-N4-n4").needs == Needs(samples=4)
    with pytest.raises(ValueError, match=r"'bid-N4-n4-fwd' needs BuildContext.weak_policy \(a weaker chunk policy"):
        spec.build_executor(OffsetSamples([0.0]), 1)
    weak = OffsetSamples([1.0])
    assert spec.build_executor(OffsetSamples([0.0]), 2, weak_policy=weak).weak_policy is weak
    # a weak policy given to a method that did not declare it never reaches its build
    assert parse_method("bid-N4-n4").build_executor(OffsetSamples([0.0]), 2, weak_policy=weak).weak_policy is None
    with pytest.raises(ValueError, match="chunk size"):
        parse_method("bid-N4-n20").check_chunk_size(16)
    with pytest.raises(ValueError, match="samples"):
        parse_method("bid-N1-n4")
    with pytest.raises(ValueError, match="decay"):
        BIDConfig(samples=4, decay=0.0)
