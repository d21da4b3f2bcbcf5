"""The JAX server-side loop (jax.lax.scan) against the core NumPy sampler."""

from __future__ import annotations

import numpy as np
import pytest

import dvac
from dvac.integrations import jax_sample_with_estimates


@pytest.fixture(scope="module")
def jax():
    """jax, imported when this file's tests run, not when it is collected (about 2 s of CPU in every xdist
    worker, which collects every file; skipped with the reason when it is not installed)."""
    return pytest.importorskip("jax", reason="jax is not installed (pip install jax==0.10.2 for the CPU build)")


def wiggly(target, xp):
    """v = (x - a) / t perturbed by a t-dependent wiggle: the estimates move, then settle."""

    def velocity(x, t):
        tb = t[:, None, None]
        return (x - target) / xp.maximum(tb, 0.05) + xp.sin(4 * x) * tb * (1 - tb) * 2.0

    return velocity


@pytest.mark.parametrize("convention", ["noise_at_1", "noise_at_0"])
def test_scan_loop_matches_the_core_sampler(jax, convention):
    jnp = jax.numpy
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(2, 5, 3)).astype(np.float32)
    target = rng.normal(size=(2, 5, 3)).astype(np.float32)
    if convention == "noise_at_0":

        def np_velocity(x, t):
            return -wiggly(target, np)(x, 1 - t)

        def jax_velocity(x, t):
            return -wiggly(jnp.asarray(target), jnp)(x, 1 - t)
    else:
        np_velocity, jax_velocity = wiggly(target, np), wiggly(jnp.asarray(target), jnp)

    ref = dvac.sample(np_velocity, noise, 10, tail=4, convention=convention)
    fn = jax.jit(lambda n: jax_sample_with_estimates(jax_velocity, n, 10, 4, convention=convention))
    actions, estimates, variance = fn(jnp.asarray(noise))
    np.testing.assert_allclose(np.asarray(actions), ref.actions, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(estimates), ref.estimates, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(variance), ref.variance, rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(np.asarray(variance), np.asarray(dvac.tail_variance(estimates, 4)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(estimates[:, -1]), np.asarray(actions), rtol=1e-5, atol=1e-5)
    assert float(np.asarray(variance).max()) > 1e-4


def test_tail_equal_to_steps_and_bad_arguments(jax):
    jnp = jax.numpy
    noise = jnp.ones((1, 4, 2))
    actions, estimates, variance = jax_sample_with_estimates(lambda x, t: x, noise, 3, 3)
    assert estimates.shape == (1, 3, 4, 2) and variance.shape == (1, 4)
    with pytest.raises(ValueError, match="tail must be an integer with 2 <= tail <= num_steps=3"):
        jax_sample_with_estimates(lambda x, t: x, noise, 3, 4)
    with pytest.raises(ValueError, match="noise must have shape"):
        jax_sample_with_estimates(lambda x, t: x, jnp.ones((4, 2)), 3, 2)
