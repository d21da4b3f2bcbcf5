"""The DVAC maths as pure, stateless functions.

TIME CONVENTION (stated once, used everywhere unless a function says otherwise):
    ``"noise_at_1"``: t = 1 is pure noise and t = 0 is data, as in pi0, openpi and LeRobot.
    A flow-matching policy integrates dx/dt = v from t = 1 down to t = 0, the interpolant is
    x_t = t * noise + (1 - t) * action, and the target velocity is u = noise - action.
    ``"noise_at_0"`` is the flipped convention of GR00T (t = 0 noise, t = 1 data, u = action - noise);
    every formula that depends on the direction says how it flips.

Shapes follow one vocabulary: B environments (batch), H = chunk_size future actions, D action
dimensions, K recorded denoising steps, L = tail (the last L of the K estimates).
Every function accepts NumPy arrays, torch tensors or JAX arrays and returns the same kind, on the
same device (Array API standard through ``array-api-compat``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._array import array_namespace, at_least_float32, device, to_numpy
from ._validate import is_int, is_real, require_float, require_int, require_tail

CONVENTIONS = ("noise_at_1", "noise_at_0")

__all__ = [
    "CONVENTIONS",
    "check_convention",
    "clean_estimate",
    "tail_variance",
    "execution_length",
    "adaptive_threshold",
    "check_finite",
    "check_real",
]


def check_convention(convention: str) -> str:
    """Return ``convention`` or raise a ValueError naming it."""
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got convention={convention!r}")
    return convention


def _time_like(t: Any, x: Any, xp: Any) -> Any:
    """Broadcast a scalar or per-row time (B,) against x (B, H, D) as (B, 1, 1)."""
    if isinstance(t, int | float):
        return t
    t = xp.asarray(t, dtype=x.dtype, device=device(x))
    if t.ndim == 0:
        return t
    if t.ndim != x.ndim - 2 or tuple(t.shape) != tuple(x.shape[: x.ndim - 2]):
        raise ValueError(
            f"t must be a scalar or have shape {tuple(x.shape[: x.ndim - 2])} (the batch shape of x), "
            f"got t.shape={tuple(t.shape)}"
        )
    return xp.reshape(t, tuple(t.shape) + (1, 1))


def clean_estimate(x: Any, v: Any, t: Any, *, convention: str = "noise_at_1") -> Any:
    """Clean-action estimate z (the one-step prediction of the data endpoint) from a flow state.

    ``"noise_at_1"`` (pi0/openpi/LeRobot): z = x - t * v   (paper Eq. x0hat)
    ``"noise_at_0"`` (GR00T, FLIPPED):      z = x + (1 - t) * v

    Args:
        x: sample at time t, shape (B, H, D) (any leading batch shape works).
        v: velocity at (x, t), same shape as x.
        t: scalar, or per-row times of shape (B,) broadcast over the chunk.
        convention: time direction, see the module docstring.

    Returns:
        z: shape (B, H, D), same array kind and device as x; float32 when x and v are 16-bit floats
        (the difference of two nearly equal half-precision numbers keeps ~3 significant digits).
    """
    check_convention(convention)
    xp = array_namespace(x, v)
    x, v = at_least_float32(x), at_least_float32(v)
    if tuple(x.shape) != tuple(v.shape):
        raise ValueError(f"x and v must have the same shape, got x.shape={tuple(x.shape)}, v.shape={tuple(v.shape)}")
    tb = _time_like(t, x, xp)
    if convention == "noise_at_1":
        return x - tb * v
    return x + (1 - tb) * v


def tail_variance(estimates: Any, tail: int, *, weights: Any = None) -> Any:
    """Denoising variance V(k) of the last ``tail`` clean estimates (paper Eq. vk).

    V(k) = sum_d w_d * (1/L) * sum_{i in last L} (z_{i,k,d} - mean_i z_{i,k,d})^2,
    the population variance over denoising steps, summed over action dimensions.

    Args:
        estimates: clean estimates in denoising order, shape (..., K, H, D); typically (B, K, H, D).
        tail: L, how many of the last estimates to use; 2 <= L <= K.
        weights: optional non-negative per-dimension weights of shape (D,); 0 excludes a dimension
            (padded action dims, a binary gripper). None means all ones.

    Returns:
        V: shape (..., H), same array kind and device as ``estimates``; computed and returned in float32
        for 16-bit estimates (their squared deviations underflow in half precision).
    """
    xp = array_namespace(estimates)
    check_real(estimates, "estimates")
    estimates = at_least_float32(estimates)
    if estimates.ndim < 3:
        raise ValueError(f"estimates must have shape (..., K, H, D), got estimates.shape={tuple(estimates.shape)}")
    num_estimates = estimates.shape[-3]
    tail = require_tail(tail, num_estimates, "the number of estimates")
    z = estimates[..., num_estimates - tail :, :, :]
    mean = xp.mean(z, axis=-3, keepdims=True)
    per_dim = xp.mean((z - mean) ** 2, axis=-3)  # (..., H, D)
    if weights is not None:
        if hasattr(weights, "dtype") and complex_dtype(weights.dtype):  # a bool mask is fine: 0/1 weights
            raise ValueError(f"weights must be real, got weights.dtype={weights.dtype}")
        w = xp.asarray(weights, dtype=estimates.dtype, device=device(estimates))
        if w.ndim != 1 or w.shape[0] != estimates.shape[-1]:
            raise ValueError(
                f"weights must have shape ({estimates.shape[-1]},) (one per action dimension), got shape {tuple(w.shape)}"
            )
        w_host = to_numpy(w)
        if (w_host < 0).any() or not np.isfinite(w_host).all():
            raise ValueError(f"weights must be non-negative and finite, got weights={w_host.tolist()}")
        per_dim = per_dim * w
    return xp.sum(per_dim, axis=-1)


def check_finite(variance: Any, name: str = "variance", *, non_negative: bool = False) -> None:
    """Raise if any value is NaN or infinite (or negative): NaN > tau is False, so a NaN would silently run
    the whole chunk; a negative variance is a bug upstream (a variance is a mean of squares).

    The error names the first bad entry's index, e.g. (environment row, future index k).
    """
    xp = array_namespace(variance)
    ok = xp.isfinite(variance)
    if non_negative:
        ok = ok & (variance >= 0)
    if not bool(xp.all(ok)):
        host = to_numpy(variance)
        bad = np.argwhere(~np.isfinite(host) | ((host < 0) if non_negative else False))
        what = "finite and >= 0" if non_negative else "finite"
        raise ValueError(
            f"{name} must be {what}, got {len(bad)} bad value(s), first at index "
            f"{tuple(int(i) for i in bad[0])}: {host[tuple(bad[0])]!r}"
        )


def check_real(x: Any, name: str) -> None:
    """Raise unless ``x`` has a real (integer or floating) dtype: a bool array would be read as variances of
    0 and 1, and a complex one compares by its real part alone (or not at all)."""
    if not real_dtype(x.dtype):
        raise ValueError(f"{name} must have a real (floating or integer) dtype, got {name}.dtype={x.dtype}")


def _check_tau(tau: Any, variance: Any, xp: Any) -> Any:
    """``tau`` validated and shaped to compare with ``variance`` (..., H): a finite real scalar, or a finite
    real array broadcastable to ``variance.shape[:-1]``. NaN > V is False everywhere, so a NaN tau would
    silently run n_max actions; an infinite one is an overflow upstream."""
    if isinstance(tau, int | float | np.integer | np.floating | bool | np.bool_):
        if not is_real(tau) or not np.isfinite(tau):
            raise ValueError(f"tau must be finite: a real number or a real array, got tau={tau!r}")
        return float(tau)
    if not hasattr(tau, "dtype"):
        tau = np.asarray(tau)
    check_real(tau, "tau")
    tau_b = xp.asarray(tau, dtype=variance.dtype, device=device(variance))
    if not bool(xp.all(xp.isfinite(tau_b))):
        raise ValueError(f"tau must be finite, got tau={to_numpy(tau_b).tolist()}")
    return xp.broadcast_to(tau_b, tuple(variance.shape[:-1]))[..., None]


def execution_length(variance: Any, tau: Any, *, n_min: int, n_max: int) -> Any:
    """Executed prefix length N_exec from a variance sequence and a threshold (paper Eqs. Kh, Nexec).

    K_h = {k : V(k) > tau};  N_exec = n_max if K_h is empty, else max(n_min, min K_h),
    capped at n_max (the paper's rule leaves the cap implicit; it binds only when n_max < H).
    Future indices are 0-based, so the first high-variance index k means actions 0..k-1 run.

    Args:
        variance: V, shape (..., H).
        tau: threshold, a finite scalar or a finite array broadcastable to ``variance.shape[:-1]``.
        n_min: minimum executed actions, 1 <= n_min <= n_max.
        n_max: maximum executed actions, n_max <= H.

    Returns:
        N_exec: integer array (the framework's default index dtype: int64, int32 in JAX without x64) of
            shape ``variance.shape[:-1]``, same array kind and device as ``variance``.
    """
    xp = array_namespace(variance)
    check_real(variance, "variance")
    variance = at_least_float32(variance)
    horizon = variance.shape[-1]
    _check_lengths(n_min, n_max, horizon)
    check_finite(variance)
    tau_b = _check_tau(tau, variance, xp)
    high = variance > tau_b  # (..., H) bool
    high_int = xp.astype(high, xp.int32)
    first = xp.argmax(high_int, axis=-1)  # index of the first True (0 when none)
    any_high = xp.any(high, axis=-1)
    # Clipping to n_max as well: when n_max < H, a first high index beyond n_max still caps at n_max.
    n = xp.where(any_high, xp.clip(first, min=n_min, max=n_max), xp.full_like(first, n_max))
    return n


# -- hot-path helpers (internal): the sampler and the rule run them per call, so they avoid the Array API
# -- layer's per-call lookups where the answer depends only on the type or dtype.

_NAMESPACES: dict[type, Any] = {}
_HALF: dict[Any, bool] = {}
_COMPLEX: dict[Any, bool] = {}
_REAL: dict[Any, bool] = {}


def namespace_of(x: Any) -> Any:
    """``array_namespace(x)``, cached by the array's exact type (the answer depends on nothing else)."""
    xp = _NAMESPACES.get(type(x))
    if xp is None:
        xp = _NAMESPACES[type(x)] = array_namespace(x)
    return xp


def half_dtype(dtype: Any) -> bool:
    """:func:`dvac._array.is_half` of an array of this dtype (float16, bfloat16), cached by dtype."""
    half = _HALF.get(dtype)
    if half is None:
        half = _HALF[dtype] = str(dtype).split(".")[-1] in ("float16", "bfloat16")
    return half


def complex_dtype(dtype: Any) -> bool:
    """Whether arrays of this dtype (NumPy, torch or JAX) are complex, cached by dtype."""
    cplx = _COMPLEX.get(dtype)
    if cplx is None:
        cplx = _COMPLEX[dtype] = str(dtype).split(".")[-1].startswith("complex")
    return cplx


def real_dtype(dtype: Any) -> bool:
    """Whether arrays of this dtype (NumPy, torch or JAX) hold real numbers (neither bool nor complex),
    cached by dtype: the per-call check is a dict lookup."""
    real = _REAL.get(dtype)
    if real is None:
        real = _REAL[dtype] = str(dtype).split(".")[-1] not in ("bool", "bool_") and not complex_dtype(dtype)
    return real


def lengths_host(variance: np.ndarray, tau: np.ndarray | float, n_min: int, n_max: int) -> np.ndarray:
    """:func:`execution_length` on host NumPy arrays, unvalidated (callers validate once): same result.

    ``variance`` (b, H) finite; ``tau`` scalar or (b,) of variance's dtype; 1 <= n_min <= n_max <= H;
    returns int64 (b,).
    """
    b, horizon = variance.shape
    high = np.empty((b, horizon + 1), dtype=bool)  # a sentinel True at index H: "no high index" reads as H
    np.greater(variance, tau if np.ndim(tau) == 0 else np.asarray(tau)[:, None], out=high[:, :horizon])
    high[:, horizon] = True
    first = high.argmax(axis=1)  # the first high index, or H; n_max <= H caps the latter to n_max
    return np.minimum(np.maximum(first, n_min), n_max).astype(np.int64, copy=False)


def threshold_host(window_values: np.ndarray, counts: np.ndarray, alpha: float) -> np.ndarray:
    """:func:`adaptive_threshold` on host NumPy arrays, unvalidated: the same operations in the same order.

    ``window_values`` (B, m, H) float32/float64, ``counts`` (B,) int64 each >= 1; returns tau (B,).
    """
    b, m, h = window_values.shape
    valid = (np.arange(m)[None, :] < counts[:, None]).astype(window_values.dtype)[:, :, None]  # (B, m, 1)
    n_values = counts.astype(window_values.dtype) * h
    values = np.where(valid > 0, window_values, np.zeros_like(window_values))
    mu = np.sum(values, axis=(1, 2)) / n_values
    dev = (values - mu[:, None, None]) * valid
    sigma = np.sqrt(np.sum(dev**2, axis=(1, 2)) / n_values)
    return mu + alpha * sigma


def _check_lengths(n_min: int, n_max: int, horizon: int) -> None:
    if horizon < 1:
        raise ValueError(f"the chunk size H must be >= 1, got a variance with H={horizon}")
    require_int("n_min", n_min, low=1)
    if n_min > horizon:
        raise ValueError(f"n_min must be <= the chunk size H={horizon}, got n_min={n_min}")
    if not is_int(n_max) or n_max < n_min:
        raise ValueError(f"n_max must be an integer >= n_min={n_min}, got n_max={n_max!r}")
    if n_max > horizon:
        raise ValueError(f"n_max must be <= the chunk size H={horizon}, got n_max={n_max}")


def adaptive_threshold(window_values: Any, counts: Any, alpha: float) -> Any:
    """Scale-adaptive threshold tau = mu + alpha * sigma of each row's rolling window (paper Eq. zscore).

    Args:
        window_values: shape (B, m, H): up to m previous variance sequences per row; slot j of row b is
            valid when j < counts[b] (slots beyond are ignored, whatever they hold).
        counts: shape (B,), integers, the number of valid sequences per row, 1 <= counts[b] <= m (0 is
            refused: an empty window has no mean, and a NaN tau would silently mean "run N_max"; more than m
            or a fraction would weigh slots that do not exist).
        alpha: tolerance in units of the window's population standard deviation, finite and >= 0.

    Returns:
        tau: shape (B,), same array kind and device as ``window_values``.
    """
    xp = array_namespace(window_values)
    check_real(window_values, "window_values")
    window_values = at_least_float32(window_values)
    if window_values.ndim != 3:
        raise ValueError(f"window_values must have shape (B, m, H), got window_values.shape={tuple(window_values.shape)}")
    b, m, h = window_values.shape
    require_float("alpha", alpha, low=0.0)  # validated, not converted: its type keeps NumPy's promotion
    counts_host = np.asarray(counts if isinstance(counts, list | tuple | np.ndarray) else to_numpy(counts))
    if (counts_host.shape != (b,) or (counts_host.size and counts_host.dtype.kind not in "iu")
            or (counts_host < 1).any() or (counts_host > m).any()):
        raise ValueError(f"counts must have shape ({b},) with integer entries in [1, m={m}], "
                         f"got counts={counts_host.tolist()}")
    counts = xp.asarray(counts, device=device(window_values))
    slots = xp.arange(m, device=device(window_values))
    valid = xp.astype(slots[None, :] < counts[:, None], window_values.dtype)[:, :, None]  # (B, m, 1)
    n_values = xp.astype(counts, window_values.dtype) * h
    values = xp.where(valid > 0, window_values, xp.zeros_like(window_values))
    mu = xp.sum(values, axis=(1, 2)) / n_values
    dev = (values - mu[:, None, None]) * valid
    sigma = xp.sqrt(xp.sum(dev**2, axis=(1, 2)) / n_values)
    tau = mu + alpha * sigma
    if not bool(xp.all(xp.isfinite(tau))):  # a NaN tau would silently mean "run N_max"
        rows = np.flatnonzero(~np.isfinite(to_numpy(tau))).tolist()
        raise ValueError(f"window_values must be finite in their valid slots (tau = mu + alpha * sigma came out "
                         f"non-finite), got a non-finite tau in rows {rows}")
    return tau
