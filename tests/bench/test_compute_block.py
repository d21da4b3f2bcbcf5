"""Small calls on smaller passes: FlowChunkPolicy(batch_block=8) runs a few rows on a pass of ``compute_block``
rows only where that gives the bits of the 8-row block, so episodes stay byte-identical."""

from __future__ import annotations

import numpy as np
import pytest

import dvac

torch = pytest.importorskip("torch")

from bench.policies import make_checkpoint  # noqa: E402 - needs torch
from dvac.bench.policy import FlowChunkPolicy, load_checkpoint  # noqa: E402
from dvac.bench.policy.chunk_policy import _pass_layout, smallest_equivalent_block  # noqa: E402


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """Default-size policy with random weights (every output depends on every input)."""
    return load_checkpoint(make_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy", seed=3))


def _forced_full_blocks(policy: FlowChunkPolicy) -> FlowChunkPolicy:
    """The policy as it ran before compute blocks: every pass 8 rows (the last one padded)."""
    policy._compute_block = (torch.get_num_threads(), policy.batch_block)
    return policy


def test_pass_layout_covers_the_batch_with_full_blocks_and_small_passes_only_where_they_save_rows():
    assert _pass_layout(3, 8, 4) == [(0, 4)]
    assert _pass_layout(4, 8, 4) == [(0, 4)]
    assert _pass_layout(5, 8, 4) == [(0, 8)]  # two passes of 4 hold as many rows as one of 8
    assert _pass_layout(8, 8, 4) == [(0, 8)]
    assert _pass_layout(11, 8, 4) == [(0, 8), (8, 4)]
    assert _pass_layout(16, 8, 4) == [(0, 8), (8, 8)]
    assert _pass_layout(3, 8, 1) == [(0, 1), (1, 1), (2, 1)]
    assert _pass_layout(3, 8, 8) == [(0, 8)]  # no smaller pass: the old padded block
    assert _pass_layout(0, 8, 4) == [(0, 4)]


def _fake_run(first_exact: int, block: int = 8):
    """A pass over rows of a fixed batch whose values are exact only for passes of >= first_exact rows."""
    values = np.arange(block * 3, dtype=np.float32).reshape(block, 3)

    def run(rows: slice) -> dvac.ChunkOutput:
        out = values[rows].copy()
        if out.shape[0] < first_exact:
            out += np.float32(1e-7) * out  # a rounding difference, as another kernel would make
        return dvac.ChunkOutput(actions=out[:, None, :], variance=out.astype(np.float64), estimates=None, nfe=1)

    return run


@pytest.mark.parametrize(("first_exact", "expected"), [(1, 1), (3, 4), (4, 4), (5, 8), (8, 8)])
def test_smallest_equivalent_block_is_the_smallest_divisor_that_reproduces_the_block(first_exact, expected):
    assert smallest_equivalent_block(_fake_run(first_exact), 8) == expected


def test_small_calls_get_exactly_the_bits_of_the_eight_row_blocks(model):
    torch.set_num_threads(1)
    policy = FlowChunkPolicy(model, num_steps=3, tail=2, batch_block=8)
    reference = _forced_full_blocks(FlowChunkPolicy(model, num_steps=3, tail=2, batch_block=8))
    assert policy.compute_block in (1, 2, 4, 8)
    rng = np.random.default_rng(1)
    for batch in (1, 3, 5, 12):  # one small pass, one 8-row pass, 8 rows and a small pass
        obs = rng.normal(size=(batch, 39)).astype(np.float32)
        noise = rng.normal(size=(batch, 16, 4)).astype(np.float32)
        out, ref = policy.predict_chunk(obs, noise=noise), reference.predict_chunk(obs, noise=noise)
        assert ref.variance.min() > 0  # a real signal
        assert out.actions.tobytes() == ref.actions.tobytes(), batch
        assert out.variance.tobytes() == ref.variance.tobytes(), batch
    obs = rng.normal(size=(3, 39)).astype(np.float32)
    policy.reseed(7)
    reference.reseed(7)
    for _ in range(2):  # the probe drew nothing from the generator: both streams stay in step
        out, ref = policy.predict_chunk(obs), reference.predict_chunk(obs)
        assert out.actions.tobytes() == ref.actions.tobytes()
        assert out.variance.tobytes() == ref.variance.tobytes()


def test_multi_sample_calls_keep_the_bits_of_the_eight_row_blocks(model):
    torch.set_num_threads(1)
    policy = FlowChunkPolicy(model, num_steps=3, tail=2, batch_block=8)
    reference = _forced_full_blocks(FlowChunkPolicy(model, num_steps=3, tail=2, batch_block=8))
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(3, 39)).astype(np.float32)
    noise = rng.normal(size=(3, 4, 16, 4)).astype(np.float32)  # 12 (row, sample) pairs: 8 + a small pass
    out, ref = policy.predict_chunk(obs, noise=noise), reference.predict_chunk(obs, noise=noise)
    assert out.samples.tobytes() == ref.samples.tobytes()
    assert out.sample_variances.tobytes() == ref.sample_variances.tobytes()


def test_a_policy_without_blocks_has_no_compute_block(model):
    assert FlowChunkPolicy(model, num_steps=4, tail=2).compute_block is None


def test_the_probe_runs_once_per_weights_in_a_process(model, monkeypatch, tmp_path):
    import dvac.bench.policy.chunk_policy as chunk_policy

    torch.set_num_threads(1)
    probes = []
    real = chunk_policy.smallest_equivalent_block
    monkeypatch.setattr(chunk_policy, "_PROBED", {})
    monkeypatch.setattr(chunk_policy, "smallest_equivalent_block", lambda run, block: probes.append(1) or real(run, block))
    first = FlowChunkPolicy(model, num_steps=2, tail=2, batch_block=8).compute_block
    assert FlowChunkPolicy(model, num_steps=2, tail=2, batch_block=8).compute_block == first  # another unit
    assert len(probes) == 1
    other = load_checkpoint(make_checkpoint(tmp_path / "other", seed=4))
    assert FlowChunkPolicy(other, num_steps=2, tail=2, batch_block=8).compute_block in (1, 2, 4, 8)
    assert len(probes) == 2  # other weights: probed again
