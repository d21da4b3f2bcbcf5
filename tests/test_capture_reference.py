"""sample(tail=L) + DVAC.decide give the bits of a straightforward reference implementation.

The reference is the textbook loop: a fresh time array per step, z_i = x_i - t_i v_i formed per step for the
last L steps, stacked, their variance by its formula (dvac.tail_variance), and the decision of each row from
its own window laid out as the rule's ring buffer holds it (chunk c in slot c mod m), through the public
dvac.maths functions. Estimates, variance, actions, times, tau and N_exec must match bit for bit, in float32
and float64, NumPy and torch (CPU torch's variance is formed on NumPy views of its tensors, as the sampler
documents).
"""

from __future__ import annotations

import numpy as np
import pytest

import dvac
from dvac.maths import adaptive_threshold, execution_length, tail_variance

B, H, D, M, L, WINDOW = 4, 9, 3, 7, 5, 3  # L and m*H not powers of 2: a reordered division shows


def reference_sample(velocity, noise, num_steps, tail, convention):
    """(actions, estimates (B, L, H, D), times (L,), variance (B, H)) by the per-step formulas."""
    torch_in = not isinstance(noise, np.ndarray)
    noise_at_1 = convention == "noise_at_1"
    dt = (-1.0 if noise_at_1 else 1.0) / num_steps
    x, zs, ts = noise, [], []
    for i in range(num_steps):
        t = 1.0 - i / num_steps if noise_at_1 else i / num_steps
        t_batch = noise.new_full((noise.shape[0],), t) if torch_in else np.full((noise.shape[0],), t, dtype=noise.dtype)
        v = velocity(x, t_batch)
        if i >= num_steps - tail:
            zs.append(x - t * v if noise_at_1 else x + (1.0 - t) * v)
            ts.append(t)
        x = x + dt * v
    if torch_in:
        import torch

        estimates = torch.stack(zs, dim=1)
        variance = torch.from_numpy(tail_variance(estimates.numpy(), tail))
        times = torch.tensor(ts, dtype=noise.dtype)
    else:
        estimates = np.stack(zs, axis=1)
        variance = tail_variance(estimates, tail)
        times = np.asarray(ts, dtype=noise.dtype)
    return x, estimates, times, variance


def reference_decision(history, current, alpha, n_min, n_max):
    """(tau (B,), N_exec (B,)) of the chunk ``current`` (B, H) after the chunks ``history`` (all rows alike)."""
    b, horizon = current.shape
    window = np.zeros((b, WINDOW, horizon), dtype=current.dtype)
    for c in range(max(0, len(history) - WINDOW), len(history)):
        window[:, c % WINDOW] = history[c]
    count = min(len(history), WINDOW)
    if count == 0:  # the first chunk of an episode is its own window
        window[:, 0], count = current, 1
    tau = adaptive_threshold(window, np.full(b, count), alpha)
    return tau, execution_length(current, tau, n_min=n_min, n_max=n_max)


def _host(a):
    return a if isinstance(a, np.ndarray) else a.numpy()


def _same(a, b, what):
    a, b = _host(a), _host(b)
    assert a.dtype == b.dtype and a.shape == b.shape, what
    assert a.tobytes() == b.tobytes(), f"{what}: max |diff| {np.max(np.abs(a.astype(float) - b.astype(float)))}"


@pytest.mark.parametrize("convention", ["noise_at_1", "noise_at_0"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("framework", ["numpy", "torch"])
def test_sample_and_decide_equal_the_reference_bits(framework, dtype, convention):
    rng = np.random.default_rng(7)
    w1 = rng.normal(size=(H * D + 1, 32)).astype(dtype) * 0.5
    w2 = rng.normal(size=(32, H * D)).astype(dtype) * 0.5
    if framework == "numpy":
        def velocity(x, t):  # a small MLP: the estimates settle unevenly along the chunk
            h = np.tanh(np.concatenate([x.reshape(x.shape[0], -1), t[:, None]], axis=1) @ w1)
            return (h @ w2).reshape(x.shape) - x

        as_input = np.asarray
    else:
        torch = pytest.importorskip("torch")
        tw1, tw2 = torch.from_numpy(w1), torch.from_numpy(w2)

        def velocity(x, t):
            h = torch.tanh(torch.cat([x.reshape(x.shape[0], -1), t[:, None]], dim=1) @ tw1)
            return (h @ tw2).reshape(x.shape) - x

        as_input = torch.from_numpy
    alpha, n_min, n_max = 1.1, 2, H - 1
    rule = dvac.DVAC(alpha=alpha, window=WINDOW, tail=L, n_min=n_min, n_max=n_max)
    history, decided = [], set()
    for chunk in range(2 * WINDOW + 3):  # the windows fill, then the steady whole-batch path decides
        noise = as_input(rng.normal(size=(B, H, D)).astype(dtype))
        got = dvac.sample(velocity, noise, M, tail=L, convention=convention)
        actions, estimates, times, variance = reference_sample(velocity, noise, M, L, convention)
        for name, want in (("actions", actions), ("estimates", estimates), ("times", times), ("variance", variance)):
            _same(getattr(got, name), want, name)
            assert type(getattr(got, name)) is type(noise), name
        steady = rule._full
        n_exec = rule.decide(got.variance)
        tau, want_n = reference_decision(history, _host(variance), alpha, n_min, n_max)
        _same(n_exec, want_n, f"N_exec of chunk {chunk}")
        if steady:  # the fast path leaves its tau in its buffer: the same bits as the reference's
            _same(rule._steady.tau[:, 0], tau, f"tau of chunk {chunk}")
        decided.update(n_exec.tolist())
        history.append(_host(variance).copy())
    assert rule._steady is not None  # the steady path was exercised
    assert len(decided) > 1  # not a degenerate field where every chunk runs alike


def test_fast_path_falls_back_for_what_it_cannot_take():
    # A velocity of another dtype than the noise (promoted by NumPy), a 16-bit torch input and a torch velocity
    # under autograd: the general path answers, with the reference's bits where the reference applies.
    rng = np.random.default_rng(8)
    noise = rng.normal(size=(B, H, D)).astype(np.float32)
    widening = dvac.sample(lambda x, t: 0.5 * x.astype(np.float64), noise, M, tail=L)
    want = reference_sample(lambda x, t: 0.5 * x.astype(np.float64), noise, M, L, "noise_at_1")
    for got, ref, name in zip((widening.actions, widening.estimates, widening.variance), (want[0], want[1], want[3]),
                              ("actions", "estimates", "variance"), strict=True):
        _same(got, ref, name)
    torch = pytest.importorskip("torch")
    half = dvac.sample(lambda x, t: 0.5 * x, torch.from_numpy(noise).half(), M, tail=L)
    assert half.variance.dtype == torch.float32 and half.estimates.dtype == torch.float32
    scale = torch.tensor(0.5, requires_grad=True)
    with torch.enable_grad():
        graded = dvac.sample(lambda x, t: scale * x, torch.from_numpy(noise), M, tail=L)
    assert graded.estimates.requires_grad  # the general path, in torch ops
    want = reference_sample(lambda x, t: 0.5 * x, torch.from_numpy(noise), M, L, "noise_at_1")
    _same(graded.estimates.detach(), want[1], "estimates under autograd")
    np.testing.assert_allclose(graded.variance.detach().numpy(), want[3].numpy(), rtol=1e-6)  # torch's own sums


def test_integer_variances_decide_in_the_steady_state_like_their_float_values():
    # The steady whole-batch path forms its deviations in the window's own buffers: an integer window goes
    # to the general path, which decides as for the same values in float64.
    ints, floats = dvac.DVAC(window=2), dvac.DVAC(window=2)
    rng = np.random.default_rng(9)
    for _ in range(6):
        v = rng.integers(0, 50, size=(3, 6))
        np.testing.assert_array_equal(ints.decide(v), floats.decide(v.astype(np.float64)))
    assert ints._full and floats._full


def test_a_copied_rule_in_the_steady_state_keeps_deciding_like_the_original():
    # The steady path writes the window through views of it; a pickled or deep-copied rule must write into
    # its own window, not into detached copies of those views.
    import copy
    import pickle

    rule = dvac.DVAC(window=2)
    rng = np.random.default_rng(10)
    for _ in range(4):
        rule.decide(rng.lognormal(size=(3, 6)) * 1e-3)
    assert rule._steady is not None
    copies = [pickle.loads(pickle.dumps(rule)), copy.deepcopy(rule)]
    for _ in range(5):
        v = rng.lognormal(size=(3, 6)) * 1e-3
        want = rule.decide(v)
        for twin in copies:
            np.testing.assert_array_equal(twin.decide(v), want)
    for twin in copies:
        np.testing.assert_array_equal(twin._window, rule._window)


@pytest.mark.parametrize("framework", ["numpy", "torch"])
@pytest.mark.parametrize("shape", [(1, 16, 7), (3, 5, 8), (2, 9, 13), (2, 4, 1), (0, 4, 3)])
def test_other_batch_and_action_shapes_equal_the_reference_bits(framework, shape):
    # The fast path sums over D on a (B*H, D) view of its flat buffers: one row, no row, and D on both
    # sides of 8 (where NumPy's innermost sums turn pairwise) must still give the reference's bits.
    rng = np.random.default_rng(11)
    b, h, d = shape
    w = rng.normal(size=(d, d)) * 0.7
    if framework == "numpy":
        def velocity(x, t):
            return np.tanh(x @ w) + t[:, None, None] * x

        noise = rng.normal(size=shape)
    else:
        torch = pytest.importorskip("torch")
        tw = torch.from_numpy(w)

        def velocity(x, t):
            return torch.tanh(x @ tw) + t[:, None, None] * x

        noise = torch.from_numpy(rng.normal(size=shape))
    for convention in ("noise_at_1", "noise_at_0"):
        got = dvac.sample(velocity, noise, 6, tail=4, convention=convention)
        actions, estimates, times, variance = reference_sample(velocity, noise, 6, 4, convention)
        for name, want in (("actions", actions), ("estimates", estimates), ("times", times), ("variance", variance)):
            _same(getattr(got, name), want, f"{name} of shape {shape}, {convention}")
        assert tuple(got.variance.shape) == (b, h)
