"""The rule's edges: resets that change H, refused bad windows and weights, the user's own rule object,
mixed frameworks and malformed velocities, each with a clear ValueError."""

from __future__ import annotations

import numpy as np
import pytest

import dvac


def test_negative_variance_is_refused_with_its_index():
    v = np.zeros((2, 4))
    v[1, 2] = -1e-3
    with pytest.raises(ValueError, match=r"finite and >= 0.*index \(1, 2\)"):
        dvac.DVAC(alpha=2.0).decide(v)


def test_reset_drops_the_window_so_a_new_chunk_size_works():
    rule = dvac.DVAC(alpha=2.0)
    rule.decide(np.ones((2, 8)))
    with pytest.raises(ValueError, match="reset"):
        rule.decide(np.ones((2, 16)))
    rule.reset()
    assert rule.decide(np.ones((2, 16))).tolist() == [16, 16]


def test_adaptive_threshold_refuses_empty_windows():
    window = np.ones((2, 3, 4))
    with pytest.raises(ValueError, match=r"counts must have shape \(2,\) with integer entries in \[1, m=3\], got counts=\[1, 0\]"):
        dvac.adaptive_threshold(window, np.array([1, 0]), 2.0)
    tau = dvac.adaptive_threshold(window, np.array([1, 3]), 2.0)
    np.testing.assert_allclose(tau, [1.0, 1.0])


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_tail_variance_refuses_non_finite_weights(bad):
    with pytest.raises(ValueError, match="weights must be non-negative and finite"):
        dvac.tail_variance(np.zeros((1, 3, 4, 2)), 3, weights=np.array([1.0, bad]))


def test_executor_binds_the_users_rule_object():
    class Policy:
        chunk_size, action_dim = 4, 1

        def predict_chunk(self, obs):
            v = np.tile(np.arange(4.0), (len(obs), 1))
            return dvac.ChunkOutput(actions=np.zeros((len(obs), 4, 1)), variance=v)

    rule = dvac.DVAC(alpha=2.0)
    ex = dvac.DVACExecutor(Policy(), rule, num_envs=3)
    assert ex.rule is rule and rule.num_envs == 3
    ex.act(np.zeros((3, 1)))
    assert rule._counts.tolist() == [1, 1, 1]
    rule.reset([1])  # the user's reset acts on the executor's rule
    assert ex.rule._counts.tolist() == [1, 0, 1]
    with pytest.raises(ValueError, match="num_envs=3"):
        dvac.DVACExecutor(Policy(), rule, num_envs=2)


def test_zero_length_chunks_say_h_must_be_positive():
    with pytest.raises(ValueError, match="H >= 1"):
        dvac.DVAC(alpha=2.0).decide(np.zeros((2, 0)))
    with pytest.raises(ValueError, match="H must be >= 1"):
        dvac.execution_length(np.zeros((2, 0)), 0.1, n_min=1, n_max=1)


def test_a_rule_fed_numpy_then_torch_says_so():
    torch = pytest.importorskip("torch")
    rule = dvac.DVAC(alpha=2.0)
    rule.decide(np.ones((2, 4)))
    with pytest.raises(ValueError, match="window holds numpy.*one framework, or reset"):
        rule.decide(torch.ones(2, 4))
    rule.reset()
    assert rule.decide(torch.ones(2, 4)).tolist() == [4, 4]


def test_a_rule_fed_a_list_says_what_it_expected():
    with pytest.raises(ValueError, match="variance must be a NumPy, torch or JAX array of shape \\(B, H\\), got list"):
        dvac.DVAC().decide([[1.0, 2.0]])


@pytest.mark.parametrize(
    ("velocity", "match"),
    [
        (lambda x, t: 0.0, "velocity_fn must return an array of shape \\(2, 4, 3\\) like its input x, got float"),
        (lambda x, t: None, "got NoneType"),
        (lambda x, t: [[0.0]], "got list"),
        (lambda x, t: np.zeros((2, 4)), "velocity_fn must return shape \\(2, 4, 3\\), got \\(2, 4\\)"),
    ],
)
def test_malformed_velocities_are_named(velocity, match):
    with pytest.raises(ValueError, match=match):
        dvac.sample(velocity, np.zeros((2, 4, 3)), 4, tail=2)


def test_numpy_noise_with_a_torch_velocity_is_named():
    torch = pytest.importorskip("torch")
    with pytest.raises(ValueError, match="velocity_fn returned a torch.Tensor for a numpy.ndarray input"):
        dvac.sample(lambda x, t: torch.zeros(2, 4, 3), np.zeros((2, 4, 3)), 4, tail=2)
    with pytest.raises(ValueError, match="noise must be a NumPy, torch or JAX array"):
        dvac.sample(lambda x, t: x, [[0.0]], 4)
