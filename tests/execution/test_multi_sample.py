"""Multi-sample spread: U(k) exactly on hand-made samples, the three cut rules, sample 0 executed, exact costs."""

from __future__ import annotations

import numpy as np
import pytest

import dvac
from dvac.execution import parse_method
from dvac.execution.multi_sample import SpreadConfig, SpreadExecutor, elbow_length, sample_spread


class SamplesPolicy:
    """Returns scripted samples (b, S, H, A) from ``samples_fn(obs)``; actions = sample 0; nfe = S * 10."""

    chunk_size, action_dim = 8, 2

    def __init__(self, samples_fn):
        self.samples_fn = samples_fn
        self.calls: list[int | None] = []

    def predict_chunk(self, obs, num_samples=None):
        self.calls.append(num_samples)
        samples = np.asarray(self.samples_fn(np.asarray(obs), num_samples), dtype=np.float64)
        return dvac.ChunkOutput(actions=samples[:, 0], variance=np.zeros(samples.shape[:1] + samples.shape[2:3]),
                                nfe=10 * samples.shape[1], samples=samples)


def samples_with_spread(spread_of_k, num_samples, *, base=0.0):
    """S samples whose U(k) is exactly spread_of_k[k]: sample s = base + c_k * z_s on dim 0, z = +-1 pattern."""
    spread_of_k = np.asarray(spread_of_k, dtype=np.float64)
    z = np.array([1.0 if s % 2 == 0 else -1.0 for s in range(num_samples)])
    z -= z.mean()
    scale = np.sqrt(spread_of_k / (z**2).mean())  # population variance of c * z is c^2 mean(z^2)
    out = np.zeros((num_samples, len(spread_of_k), 2))
    out[:, :, 0] = base + z[:, None] * scale[None]
    out[:, :, 1] = base  # identical across samples: no spread
    return out


def test_sample_spread_is_the_population_variance_summed_over_dims():
    samples = np.array([[[[0.0, 1.0], [2.0, 0.0]], [[2.0, 3.0], [2.0, 4.0]]]])  # (1, S=2, H=2, A=2)
    # k=0: dims (0,2) and (1,3): var = 1 + 1 = 2;  k=1: dims (2,2) and (0,4): var = 0 + 4 = 4
    np.testing.assert_array_equal(sample_spread(samples), [[2.0, 4.0]])
    u = np.array([0.0, 0.5, 1.0, 3.0])
    np.testing.assert_allclose(sample_spread(samples_with_spread(u, 4)[None]), [u], atol=1e-12)
    with pytest.raises(ValueError, match="S>=2"):
        sample_spread(np.zeros((1, 1, 3, 2)))


def test_elbow_is_the_last_index_before_the_spread_rises():
    # U flat at 0 then 1: C bends at index 4, so indices 0..3 run
    np.testing.assert_array_equal(elbow_length(np.array([[0, 0, 0, 0, 1, 1, 1, 1.0]]), n_min=1, n_max=8), [4])
    # only the last index is uncertain: 7 actions run
    np.testing.assert_array_equal(elbow_length(np.array([[0, 0, 0, 0, 0, 0, 0, 1.0]]), n_min=1, n_max=8), [7])
    # flat (linear C), decreasing (concave C) and all-zero spreads have no elbow: N_max
    flat = np.array([[1.0] * 8, [8, 7, 6, 5, 4, 3, 2, 1.0], [0.0] * 8])
    np.testing.assert_array_equal(elbow_length(flat, n_min=1, n_max=6), [6, 6, 6])
    # U(0) counts: a rise at k = 1 cuts after one action, clipped to [n_min, n_max]
    np.testing.assert_array_equal(elbow_length(np.array([[0, 5, 5, 5, 5, 5, 5, 5.0]]), n_min=1, n_max=8), [1])
    np.testing.assert_array_equal(elbow_length(np.array([[0, 5, 5, 5, 5, 5, 5, 5.0]]), n_min=3, n_max=8), [3])
    # a gradual rise: U(k) = k^2 first exceeds its mean (17.5) at k = 5
    np.testing.assert_array_equal(elbow_length(np.arange(8.0)[None] ** 2, n_min=1, n_max=8), [5])
    np.testing.assert_array_equal(elbow_length(np.array([[0, 0, 0, 0, 0, 0, 0, 1.0]]), n_min=1, n_max=5), [5])
    with pytest.raises(ValueError, match="n_min"):
        elbow_length(np.zeros((1, 4)), n_min=2, n_max=5)


def test_fixed_tau_cuts_before_the_first_spread_above_tau_and_executes_sample_0():
    u = np.array([0.0, 0.001, 0.004, 0.02, 0.03, 0.0, 0.0, 0.0])

    def samples_fn(obs, s):
        return np.stack([samples_with_spread(u, s, base=float(o[0])) for o in obs])

    policy = SamplesPolicy(samples_fn)
    ex = SpreadExecutor(policy, SpreadConfig(samples=4, mode="tau", tau=0.01), num_envs=2, record=True)
    out = [ex.act(np.array([[10.0 * t], [10.0 * t + 1]])) for t in range(6)]
    assert policy.calls == [4, 4]  # one batched call of S = 4 per query
    assert ex.exec_lengths == [[3, 3], [3, 3]]  # U(3) = 0.02 > 0.01: actions 0..2 run
    # the executed actions are sample 0's (z_0 > 0 on dim 0), planned at steps 0 and 3
    expected0 = samples_with_spread(u, 4, base=0.0)[0, :3, 0]
    np.testing.assert_allclose([a[0, 0] for a in out[:3]], expected0)
    assert [a[0, 1] for a in out] == [0.0, 0.0, 0.0, 30.0, 30.0, 30.0]
    # costs: 2 committed calls, 4 samples each, NFE 4 x 10 per call
    assert ex.policy_calls.tolist() == [2, 2] and ex.queries.tolist() == [2, 2]
    assert ex.samples.tolist() == [8, 8] and ex.nfe.tolist() == [80, 80]
    rec = ex.records[0]
    np.testing.assert_allclose(rec.signals["spread"], u, atol=1e-12)
    assert rec.tau == 0.01 and rec.n_exec == 3


def test_adaptive_spread_equals_the_dvac_rule_on_the_spread_sequences(rng):
    table = rng.lognormal(sigma=1.0, size=(12, 8)) * 1e-2

    def samples_fn(obs, s):
        return np.stack([samples_with_spread(table[int(o[0]) % 12], s) for o in obs])

    ex = SpreadExecutor(SamplesPolicy(samples_fn), SpreadConfig(samples=3, mode="alpha", alpha=1.0, window=3),
                        num_envs=1, record=True)
    for t in range(40):
        ex.act(np.array([[float(t)]]))
    rule = dvac.DVAC(alpha=1.0, window=3, num_envs=1)
    expected = [int(rule.decide(sample_spread(samples_with_spread(table[r.step % 12], 3)[None]))[0])
                for r in ex.records]
    assert ex.exec_lengths[0][:-1] == expected[:-1] and ex.exec_lengths[0][-1] <= expected[-1]
    assert len(set(expected)) > 1  # the rule did vary the length


def test_elbow_mode_through_the_executor():
    u = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    policy = SamplesPolicy(lambda obs, s: np.stack([samples_with_spread(u, s) for _ in obs]))
    ex = SpreadExecutor(policy, parse_method("spread-S4-elbow").config, num_envs=1, record=True)
    for _ in range(10):
        ex.act(np.zeros((1, 1)))
    assert ex.exec_lengths[0] == [5, 5] and ex.records[0].tau is None


def test_names_configs_and_chunk_size_checks():
    for name in ("spread-S4-tau0.01", "spread-S4-alpha2", "spread-S4-elbow", "spread-S8-alpha1.5-m3-nmin2-nmax12"):
        assert parse_method(name).name == name and parse_method(name).kind == "spread"
    assert parse_method("spread-S4-tau1e-2").name == "spread-S4-tau0.01"
    assert parse_method("spread-S4-alpha2-m5").name == "spread-S4-alpha2"
    spec = parse_method("spread-S4-alpha2")
    assert spec.strategy(16)["n_max"] == 16 and spec.strategy(16)["cost"]["samples_per_query"] == 4
    with pytest.raises(ValueError, match="samples"):
        parse_method("spread-S1-tau0.01")
    with pytest.raises(ValueError, match="tau"):
        parse_method("spread-S4-tau0")
    with pytest.raises(ValueError, match="N_max"):
        parse_method("spread-S4-elbow-nmax20").check_chunk_size(16)
    with pytest.raises(ValueError, match="mode"):
        SpreadConfig(samples=4, mode="entropy")
    with pytest.raises(ValueError, match="tau"):
        SpreadConfig(samples=4, mode="alpha", tau=0.1, alpha=2.0)
    ex = parse_method("spread-S4-tau0.01").build_executor(SamplesPolicy(lambda o, s: None), 2)
    assert isinstance(ex, SpreadExecutor) and ex.num_samples == 4


@pytest.mark.parametrize("batch_block", [None, 8])
def test_sample_zero_is_the_single_sample_chunk_of_the_same_noise(batch_block):
    """With FlowChunkPolicy, sample s of an S-sample query from noise[:, s] is the chunk a single-sample query
    gets from that noise, so spread-S4 executes what fixed-N would from the same state. Bit for bit with the
    evaluation's fixed-size blocks (every (row, sample) pair is a row of the blocks); without them the two
    calls run 12 and 3 rows, and a float32 forward pass's rounding depends on its batch size on some CPUs
    (measured: up to 6e-7 on an AMD EPYC VM), so there the chunks agree to float32 rounding only."""
    torch = pytest.importorskip("torch")
    from dvac.bench.policy import (
        FlowChunkPolicy,
        FlowPolicy,
        PolicyConfig,
        compute_normalization_stats,
    )

    rng = np.random.default_rng(0)
    config = PolicyConfig(obs_dim=5, action_dim=3, chunk_size=8, width=32, depth=1, num_heads=2, num_steps=4)
    stats = compute_normalization_stats(rng.normal(size=(50, 5)).astype(np.float32),
                                        rng.uniform(-1, 1, (50, 3)).astype(np.float32))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = FlowPolicy(config, stats)
        for p in model.parameters():  # adaLN-Zero starts as the zero field: give it a nonzero one
            torch.nn.init.normal_(p, std=0.2)
    policy = FlowChunkPolicy(model, num_steps=4, tail=2, batch_block=batch_block)
    obs = rng.normal(size=(3, 5)).astype(np.float32)
    noise = rng.standard_normal((3, 4, 8, 3)).astype(np.float32)
    many = policy.predict_chunk({"observation": obs, "noise": noise}, num_samples=4)
    for s in range(4):
        one = policy.predict_chunk({"observation": obs, "noise": noise[:, s]})
        if batch_block is None:
            np.testing.assert_allclose(many.samples[:, s], one.actions, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(many.sample_variances[:, s], one.variance, rtol=1e-3, atol=1e-9)
        else:
            np.testing.assert_array_equal(many.samples[:, s], one.actions)
            np.testing.assert_array_equal(many.sample_variances[:, s], one.variance)
    np.testing.assert_array_equal(many.actions, many.samples[:, 0])
    one = policy.predict_chunk({"observation": obs, "noise": noise[:, 0]})
    assert many.nfe == 4 * one.nfe == 16
    assert sample_spread(many.samples).min() > 0  # different noise, different samples
