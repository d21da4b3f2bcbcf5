"""The cheap hot paths of sample() and DVAC.decide give the same bits as the general formulas they replace."""

from __future__ import annotations

import numpy as np
import pytest

import dvac
from dvac.maths import adaptive_threshold, execution_length, lengths_host, threshold_host


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_host_helpers_equal_the_public_functions(dtype):
    rng = np.random.default_rng(0)
    for _ in range(200):
        b, m, h = rng.integers(1, 9), rng.integers(1, 6), rng.integers(1, 17)
        window = (rng.lognormal(size=(b, m, h)) * 10 ** rng.uniform(-5, 1)).astype(dtype)
        counts = rng.integers(1, m + 1, size=b)
        alpha = float(rng.uniform(0, 4))
        tau = threshold_host(window, counts, alpha)
        assert tau.tobytes() == adaptive_threshold(window, counts, alpha).tobytes()
        n_min = int(rng.integers(1, h + 1))
        n_max = int(rng.integers(n_min, h + 1))
        variance = window[:, 0]
        got = lengths_host(variance, tau.astype(dtype), n_min, n_max)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, execution_length(variance, tau.astype(dtype), n_min=n_min, n_max=n_max))
        scalar = float(np.median(variance))
        np.testing.assert_array_equal(lengths_host(variance, scalar, n_min, n_max),
                                      execution_length(variance, scalar, n_min=n_min, n_max=n_max))


def _ring(history, m):
    """The rule's window as it holds it: chunk c in slot c mod m (a ring buffer)."""
    window = np.empty((history[0].shape[0], m, history[0].shape[1]))
    for c in range(len(history) - m, len(history)):
        window[:, c % m] = history[c]
    return window


def test_steady_state_tau_equals_the_general_threshold_of_the_window():
    rng = np.random.default_rng(1)
    rule = dvac.DVAC(alpha=1.7, window=3, num_envs=4)
    history = []
    for step in range(9):
        v = rng.lognormal(size=(4, 12)) * 1e-3
        got = rule.decide_detailed(v)
        if step >= 3:  # windows full: the fast path; compare with the masked formula on the same window
            window = _ring(history, 3)
            want = adaptive_threshold(window, np.full(4, 3), 1.7)
            assert got.tau.tobytes() == want.astype(np.float64).tobytes()
        history.append(v)
    sub = rule.decide_detailed(rng.lognormal(size=(2, 12)) * 1e-3, [3, 1])  # a gathered subset: same path
    window = _ring(history, 3)[[3, 1]]
    assert sub.tau.tobytes() == adaptive_threshold(window, np.full(2, 3), 1.7).astype(np.float64).tobytes()


@pytest.mark.parametrize("convention", ["noise_at_1", "noise_at_0"])
@pytest.mark.parametrize("dtype", ["float16", "float32", "float64"])
def test_batched_estimates_equal_the_per_step_formula(convention, dtype):
    # on_step makes sample() compute z_i step by step; without it the estimates come from stacked x, v.
    rng = np.random.default_rng(2)
    w = rng.normal(size=(5, 5)).astype(dtype) * 0.4
    noise = rng.normal(size=(3, 8, 5)).astype(dtype)

    def velocity(x, t):
        return (np.tanh(x @ w) + t[:, None, None] * x).astype(dtype)

    fast = dvac.sample(velocity, noise, 7, tail=4, convention=convention)
    slow = dvac.sample(velocity, noise, 7, tail=4, convention=convention, on_step=lambda info: None)
    for name in ("actions", "estimates", "variance", "times"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    assert fast.estimates.dtype == (np.float32 if dtype == "float16" else np.dtype(dtype))


@pytest.mark.parametrize("dtype", ["bfloat16", "float16", "float32", "float64"])
def test_batched_estimates_equal_the_per_step_formula_torch(dtype):
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    dt = getattr(torch, dtype)
    w = (torch.randn(5, 5) * 0.4).to(dt)
    noise = torch.randn(3, 8, 5).to(dt)
    fast = dvac.sample(lambda x, t: torch.tanh(x @ w) + t[:, None, None] * x, noise, 6, tail=3)
    slow = dvac.sample(lambda x, t: torch.tanh(x @ w) + t[:, None, None] * x, noise, 6, tail=3,
                       on_step=lambda info: None)
    for name in ("actions", "estimates", "variance", "times"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.dtype == b.dtype and torch.equal(a, b), name


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # tau of 3e38s overflows (as it always did)
def test_finite_check_catches_each_bad_value_and_passes_huge_finite_ones():
    for bad, what in [(np.nan, "nan"), (np.inf, "inf"), (-1e-9, "-1e-09")]:
        v = np.full((2, 4), 1e-3)
        v[1, 2] = bad
        with pytest.raises(ValueError, match=rf"variance must be finite and >= 0.*first at index \(1, 2\): .*{what}"):
            dvac.DVAC().decide(v)
    huge = np.full((2, 4), 3e38, dtype=np.float32)  # finite, at the edge of float32
    assert dvac.DVAC().decide(huge).tolist() == [4, 4]


def test_window_view_is_a_copy_in_the_callers_framework():
    rule = dvac.DVAC()
    rule.decide(np.ones((2, 4)))
    view = rule._window
    view[:] = 7.0
    assert rule._window[0, 0, 0] == 1.0  # the rule's own window is untouched
    rule.reset()
    assert rule._window is None


@pytest.mark.parametrize("framework", ["numpy", "torch"])
def test_steady_whole_batch_decisions_equal_the_general_path(framework):
    # Two rules see the same chunks; one always takes the general path (env_ids given), the other the
    # steady whole-batch path whenever it applies. Partial resets and partial decisions break steadiness
    # on the way; every N_exec must agree, and so must the windows afterwards.
    rng = np.random.default_rng(3)
    fast = dvac.DVAC(alpha=1.3, window=3, n_min=2, num_envs=5)
    general = dvac.DVAC(alpha=1.3, window=3, n_min=2, num_envs=5)
    convert = (lambda a: a) if framework == "numpy" else pytest.importorskip("torch").from_numpy
    everyone = list(range(5))
    for step in range(60):
        v = (rng.lognormal(size=(5, 9)) * 1e-3).astype(np.float32)
        if step % 17 == 11:
            fast.reset([1, 3])
            general.reset([1, 3])
        if step % 13 == 7:  # a partial decision: rows 0 and 2 only
            got, want = fast.decide(convert(v[[0, 2]]), [0, 2]), general.decide(convert(v[[0, 2]]), [0, 2])
        else:
            got, want = fast.decide(convert(v)), general.decide(convert(v), everyone)
        assert got.dtype == want.dtype == np.int64
        np.testing.assert_array_equal(got, want)
    assert fast._full and fast._steady_slot is None  # the fast path was in use, with per-row slots
    np.testing.assert_array_equal(np.asarray(fast._window), np.asarray(general._window))


def test_steady_path_still_refuses_bad_variances():
    rule = dvac.DVAC(window=2)
    for _ in range(3):
        rule.decide(np.full((2, 4), 1e-3))
    assert rule._full and rule._steady_slot is not None
    bad = np.full((2, 4), 1e-3)
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"first at index \(1, 3\)"):
        rule.decide(bad)
    with pytest.raises(ValueError, match="H=5"):
        rule.decide(np.full((2, 5), 1e-3))
    with pytest.raises(ValueError, match="num_envs=2"):
        rule.decide(np.full((3, 4), 1e-3))


def _steady_tau_with_scalars(window, alpha):
    """tau (B,) of full windows (B, m, H) by the steady formula in the window's dtype, alpha and m*H passed as
    the scalars they are (NumPy promotes a Python float to the window's dtype, a NumPy float64 to float64,
    then the in-place result is cast back)."""
    b, m, h = window.shape
    mu = np.add.reduce(window, axis=(1, 2), keepdims=True)
    np.divide(mu, float(m * h), out=mu)
    sigma = np.add.reduce((window - mu) ** 2, axis=(1, 2), keepdims=True)
    np.divide(sigma, float(m * h), out=sigma)
    np.sqrt(sigma, out=sigma)
    np.multiply(sigma, alpha, out=sigma)
    np.add(mu, sigma, out=sigma)
    return sigma.reshape(b)


@pytest.mark.parametrize("alpha", [1.1, np.float64(1.1), np.float32(1.3), 2, np.int64(3)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_steady_tau_keeps_the_promotion_of_each_kind_of_alpha(alpha, dtype):
    # The steady path holds alpha, n_min and n_max as 0-d arrays; each must keep the promotion of the scalar
    # it stands for. Where the public threshold computes in the window's dtype (all but a NumPy float64 or
    # int64 alpha against a float32 window, which it computes in float64) its bits are the steady ones too.
    rng = np.random.default_rng(4)
    rule = dvac.DVAC(alpha=alpha, window=3, n_min=np.int64(2), n_max=np.int32(7), num_envs=4)
    history = []
    for step in range(7):
        v = (rng.lognormal(size=(4, 9)) * 1e-3).astype(dtype)
        n_exec = rule.decide(v)
        if step >= 3:
            window = _ring(history, 3).astype(dtype)  # exact: the float32 values came from float32
            tau = _steady_tau_with_scalars(window, alpha)
            assert rule._steady.tau[:, 0].tobytes() == tau.tobytes()
            public = adaptive_threshold(window, np.full(4, 3), alpha)
            if public.dtype == dtype:
                assert public.tobytes() == tau.tobytes()
            np.testing.assert_array_equal(n_exec, execution_length(v, tau, n_min=2, n_max=7))
        history.append(v)
    assert rule._steady is not None


def test_a_strided_window_decides_like_a_contiguous_one():
    # The steady path sums the window through a (B, m*H) view, which only a C-contiguous window has (a reshaped
    # copy would miss the window's later writes): any other layout is decided by the general path, alike.
    rng = np.random.default_rng(12)
    contiguous, strided = dvac.DVAC(window=2), dvac.DVAC(window=2)
    for _ in range(3):
        v = rng.lognormal(size=(3, 6)) * 1e-3
        contiguous.decide(v)
        strided.decide(v)
    strided._host = np.asfortranarray(strided._host)
    assert strided._full and not strided._host.flags.c_contiguous
    for step in range(6):  # a growing scale: a threshold from stale values would cut every chunk at once
        v = rng.lognormal(size=(3, 6)) * 1e-3 * 4.0**step
        np.testing.assert_array_equal(strided.decide(v), contiguous.decide(v))
    np.testing.assert_array_equal(strided._window, contiguous._window)
