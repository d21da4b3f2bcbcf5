"""Euler sampling of a flow-matching policy that also returns its clean-action estimates.

TIME CONVENTION: ``"noise_at_1"`` (default; pi0, openpi, LeRobot) integrates from t_0 = 1 (noise) to
t_M = 0 (data) on the uniform grid t_i = 1 - i/M with dt = -1/M, so x_{i+1} = x_i + dt * v_i and the clean
estimate is z_i = x_i - t_i * v_i (paper Eqs. euler_update, x0hat). ``"noise_at_0"`` (GR00T, FLIPPED)
integrates t_i = i/M with dt = +1/M and z_i = x_i + (1 - t_i) * v_i.

With uniform Euler steps the last estimate equals the returned chunk up to float rounding: z_{M-1} = x_{M-1}
- t_{M-1} v_{M-1} = x_M in exact arithmetic, but t_{M-1} = 1 - (M-1)/M is not exactly 1/M in binary floating
point (1 - 9/10 != 0.1). Integrations use this as a check that the time convention was read correctly.

Only the last ``tail`` estimates are ever held (L arrays, O(L*B*H*D) memory, not O(M*B*H*D)).
No extra network evaluations: the estimates reuse the velocities the Euler loop computes anyway.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._array import at_least_float32, device, host_view, is_array, same_framework
from ._validate import require_int, require_tail
from .maths import check_convention, half_dtype, namespace_of, real_dtype, tail_variance

__all__ = ["SampleResult", "StepInfo", "sample", "euler_times"]


@dataclass(frozen=True)
class StepInfo:
    """What an ``on_step`` hook sees at denoising step i (before the Euler update)."""

    index: int
    """i in 0..M-1."""
    t: float
    """Denoising time t_i."""
    x: Any
    """Sample x_i, (B, H, D)."""
    velocity: Any
    """v_i = velocity_fn(x_i, t_i), (B, H, D)."""
    estimate: Any
    """Clean estimate z_i, (B, H, D)."""


@dataclass(frozen=True)
class SampleResult:
    """The record of one sampling run (arrays are of the input's kind and device)."""

    actions: Any
    """Final sample x_M, (B, H, D): the action chunk the policy returns."""
    estimates: Any
    """Clean estimates z_i of the last ``tail`` steps (all M if tail is None), (B, K, H, D), denoising order."""
    times: Any
    """t_i of the returned estimates, (K,)."""
    variance: Any | None
    """Tail variance V(k), (B, H), when ``tail`` was given; else None."""
    nfe: int
    """Network (velocity) evaluations spent: M."""


def _result(actions: Any, estimates: Any, times: Any, variance: Any, nfe: int) -> SampleResult:
    """``SampleResult(...)`` for the hot path: the frozen dataclass's fields set as its ``__init__`` sets them,
    without its five ``object.__setattr__`` calls (the instance is frozen alike afterwards)."""
    result = object.__new__(SampleResult)
    fields = result.__dict__
    fields["actions"], fields["estimates"], fields["times"] = actions, estimates, times
    fields["variance"], fields["nfe"] = variance, nfe
    return result


def euler_times(num_steps: int, convention: str = "noise_at_1") -> list[float]:
    """The M denoising times t_0..t_{M-1} at which the velocity is evaluated (uniform Euler grid)."""
    check_convention(convention)
    if convention == "noise_at_1":
        return [1.0 - i / num_steps for i in range(num_steps)]
    return [i / num_steps for i in range(num_steps)]


def sample(
    velocity_fn: Callable[[Any, Any], Any],
    noise: Any,
    num_steps: int,
    *,
    tail: int | None = None,
    convention: str = "noise_at_1",
    weights: Any = None,
    on_step: Callable[[StepInfo], None] | None = None,
) -> SampleResult:
    """Integrate a velocity field from noise with M uniform Euler steps, keeping the clean estimates.

    Args:
        velocity_fn: ``velocity_fn(x, t) -> v`` with x (B, H, D) and t (B,) (the same time for every row),
            returning v (B, H, D). Wrap conditioning (observations, language) in a closure.
        noise: x_0, (B, H, D), any Array-API array (NumPy, torch, JAX).
        num_steps: M >= 1.
        tail: L, keep only the last L estimates and compute their variance; None keeps all M and
            computes no variance. 2 <= L <= M.
        convention: time direction (see the module docstring).
        weights: optional (D,) per-dimension weights for the variance (see :func:`dvac.tail_variance`).
        on_step: optional hook called once per step with a :class:`StepInfo` (e.g. logging, RTC-style
            inspection). It observes; it does not change the integration.

    Returns:
        SampleResult with actions (B, H, D), estimates (B, K, H, D), times (K,), variance (B, H) | None, nfe = M.
    """
    plan = _plan(num_steps, tail, convention)  # validated and cached: the per-call checks cost ~0.3 us
    times, first_kept = plan.times, plan.first_kept
    on_host = type(noise) is np.ndarray  # NumPy's own full: the Array API wrapper costs more than it does
    if not on_host:  # an ndarray is an array: its namespace is looked up only where the general path needs it
        try:
            namespace_of(noise)
        except TypeError:
            raise ValueError(
                f"noise must be a NumPy, torch or JAX array of shape (B, H, D), got {type(noise).__name__}"
            ) from None
    if noise.ndim != 3:
        raise ValueError(f"noise must have shape (B, H, D), got noise.shape={tuple(noise.shape)}")
    if not real_dtype(noise.dtype):  # bool noise would integrate from 0/1 corners, complex from a plane
        raise ValueError(f"noise must have a real (floating) dtype, not bool or complex, got noise.dtype={noise.dtype}")
    batch = noise.shape[0]
    dt = plan.dt
    kept: list[Any] = []  # with on_step: the clean estimates of the tail steps only
    kept_x: list[Any] = []  # without: the tail's x_i and v_i (references, no work per step)
    kept_v: list[Any] = []
    x = noise
    is_torch = not on_host and type(noise).__module__ == "torch"
    new_full = getattr(noise, "new_full", None) if is_torch else None
    dev = None if on_host or new_full is not None else device(noise)
    host_dtype = noise.dtype if on_host else _torch_host_dtype(noise.dtype) if is_torch and noise.is_cpu else None
    if on_step is None and host_dtype is not None and host_dtype in _HOST_DTYPES:
        # The M time rows made at once, (M, B), each step's t a row of it: the values np.full / new_full would
        # make (t_i cast to the dtype), in one call instead of M. The loop keeps references, nothing more.
        rows = plan.time_column(host_dtype).repeat(batch, axis=1)
        t_rows = rows if on_host else _torch_from_numpy()(rows).unbind(0)
        for i in range(num_steps):
            v = velocity_fn(x, t_rows[i])
            if i == 0:
                _check_velocity(v, x)
            if i >= first_kept:
                kept_x.append(x)
                kept_v.append(v)
            x = x + dt * v
        if weights is None:
            host = _host_capture(kept_x, kept_v, plan, tail is not None, is_torch)
            if host is not None:  # NumPy, or torch CPU through zero-copy views: the same float ops, no dispatch
                estimates, variance, kept_times = host
                return _result(x, estimates, kept_times, variance, num_steps)
        times = ()  # integrated: the general capture below takes the kept steps
    xp = namespace_of(noise)
    for i, t in enumerate(times):
        if on_host:
            t_batch = np.full((batch,), t, dtype=noise.dtype)
        elif new_full is not None:  # torch: the tensor's own method, same dtype and device, no wrapper layer
            t_batch = new_full((batch,), t)
        else:
            t_batch = xp.full((batch,), t, dtype=noise.dtype, device=dev)
        v = velocity_fn(x, t_batch)
        if i == 0:
            _check_velocity(v, x)
        if on_step is not None:
            # clean_estimate(x, v, t) inlined: the hot loop skips re-validating what was checked above.
            # Widened first: in 16-bit floats x - t*v of two nearly equal numbers keeps ~3 digits.
            xw = at_least_float32(x) if half_dtype(x.dtype) else x
            vw = at_least_float32(v) if half_dtype(v.dtype) else v
            z = xw - t * vw if convention == "noise_at_1" else xw + (1.0 - t) * vw
            if i >= first_kept:  # estimates before the tail are never needed: not even computed
                kept.append(z)
            on_step(StepInfo(index=i, t=t, x=x, velocity=v, estimate=z))
        elif i >= first_kept:
            kept_x.append(x)
            kept_v.append(v)
        x = x + dt * v
    dev = device(noise) if dev is None else dev
    if on_step is not None:
        estimates = xp.stack(kept, axis=1)
        del kept
    else:
        estimates = _estimates(kept_x, kept_v, plan.times[first_kept:], convention, xp, dev)
        del kept_x, kept_v
    kept_times = xp.asarray(plan.times[first_kept:], dtype=estimates.dtype, device=dev)
    if tail is None:
        variance = None
    elif weights is None:  # shapes and dtype are known good here: skip tail_variance's checks
        variance = _variance_of(estimates, xp)
    else:
        variance = tail_variance(estimates, tail, weights=weights)
    return SampleResult(actions=x, estimates=estimates, times=kept_times, variance=variance, nfe=num_steps)


@dataclass(frozen=True)
class _Plan:
    """What one (num_steps, tail, convention) needs, validated once: its times and kept steps."""

    times: tuple[float, ...]
    dt: float
    first_kept: int
    keep: int
    convention: str
    cache: dict[Any, Any]  # per NumPy dtype: read-only host arrays derived from the times (see below)

    def time_column(self, dtype: np.dtype) -> np.ndarray:
        """The M times t_i cast to ``dtype``, (M, 1), read-only: broadcast into each call's (M, B) rows."""
        key = ("column", dtype)
        column = self.cache.get(key)
        if column is None:
            column = self.cache[key] = np.asarray(self.times, dtype=dtype).reshape(-1, 1)
            column.flags.writeable = False
        return column

    def host_factors(self, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kept steps' constants cast to ``dtype``, read-only: the (K, 1) factors t_i (1 - t_i for
        noise_at_0, formed in Python floats), their (K,) times (copied out) and K as a 0-d array, the divisor
        of the variance's means (a 0-d array of the dtype divides as the Python int does, cast to the same
        value, with less conversion per call)."""
        key = ("factors", dtype)
        constants = self.cache.get(key)
        if constants is None:
            kept = self.times[self.first_kept:]
            values = kept if self.convention == "noise_at_1" else tuple(1.0 - t for t in kept)
            factors = np.asarray(values, dtype=dtype).reshape(-1, 1)
            times = np.asarray(kept, dtype=dtype)
            count = np.asarray(self.keep, dtype=dtype)
            factors.flags.writeable = times.flags.writeable = count.flags.writeable = False
            constants = self.cache[key] = (factors, times, count)
        return constants


_PLANS: dict[tuple[Any, Any, Any], _Plan] = {}


def _plan(num_steps: Any, tail: Any, convention: Any) -> _Plan:
    """The validated plan of a sampling call, cached by its exact arguments (ints and strs only)."""
    key = (num_steps, tail, convention)
    if type(num_steps) is int and (tail is None or type(tail) is int) and type(convention) is str:
        plan = _PLANS.get(key)
        if plan is not None:
            return plan
    check_convention(convention)
    num_steps = require_int("num_steps", num_steps, low=1)
    if tail is not None:
        tail = require_tail(tail, num_steps)
    times = tuple(euler_times(num_steps, convention))
    keep = num_steps if tail is None else tail
    plan = _Plan(times=times, dt=(-1.0 if convention == "noise_at_1" else 1.0) / num_steps,
                 first_kept=num_steps - keep, keep=keep, convention=convention, cache={})
    if type(key[0]) is int and (tail is None or type(key[1]) is int):
        if len(_PLANS) > 256:
            _PLANS.clear()
        _PLANS[key] = plan
    return plan


def _host_capture(xs: list[Any], vs: list[Any], plan: _Plan, with_variance: bool,
                  is_torch: bool) -> tuple[Any, ...] | None:
    """Estimates (B, K, H, D), variance (B, H) | None and times (K,) of the kept steps, or None where it cannot.

    Applies to NumPy arrays and CPU torch tensors outside autograd whose kept x_i (and v_i) have one shape
    and stack to one float32/float64 dtype (stacking promotes as the general path's stack does; 16-bit
    noise takes the general path, which widens it); returns arrays of the input's kind. The kept x_i and
    v_i are each joined once into a buffer, read as (K, B*H*D), and every formula then runs once on all K
    steps, a handful of calls instead of two per step: z = x - f * v with f the (K, 1) factors t_i
    (1 - t_i for noise_at_0) cast to the dtype, as the per-step product casts its Python scalar. The
    variance is :func:`_steps_first_variance`: the same float operations in the same order as the
    per-step formula and :func:`dvac.tail_variance` (elementwise IEEE products and differences, sums
    over K in sequence); tests/test_capture_reference.py compares the bits.
    """
    keep = plan.keep
    shape = tuple(xs[0].shape)  # (B, H, D)
    if is_torch:
        torch = sys.modules["torch"]
        try:  # stack refuses unequal shapes; numpy() refuses autograd, CUDA and bfloat16 (the general path)
            x, v = torch.stack(xs).numpy(), torch.stack(vs).numpy()
        except (RuntimeError, TypeError):
            return None
    else:
        for a in xs:  # np.concatenate would join unequal batch sizes: one shape, and NumPy's own arrays
            if type(a) is not np.ndarray or a.shape != shape:
                return None
        for a in vs:
            if type(a) is not np.ndarray or a.shape != shape:
                return None
        x, v = np.concatenate(xs), np.concatenate(vs)
    # Mixed dtypes were promoted as the general path's stack promotes them (16-bit widened exactly).
    if x.dtype not in _HOST_DTYPES or v.dtype is not x.dtype or x.shape != v.shape:
        return None
    xs.clear()
    vs.clear()
    factors, times, count = plan.host_factors(x.dtype)
    # (K, B*H*D) views of the joined buffers: elementwise the same operations, and NumPy iterates two
    # dimensions with less set-up per call than four
    size = x.size // keep
    x, v = x.reshape(keep, size), v.reshape(keep, size)
    est = np.multiply(v, factors, out=v)
    if plan.convention == "noise_at_1":
        np.subtract(x, est, out=est)
    else:
        np.add(x, est, out=est)
    variance = _steps_first_variance(est, shape, scratch=x, count=count) if with_variance else None
    estimates, times = est.reshape(keep, *shape).transpose(1, 0, 2, 3), times.copy()
    if not is_torch:
        return estimates, variance, times
    wrap = _torch_from_numpy()
    return wrap(estimates), None if variance is None else wrap(variance), wrap(times)


_HOST_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


_TORCH_HOST: dict[Any, np.dtype] = {}


def _torch_host_dtype(dtype: Any) -> np.dtype | None:
    """The NumPy dtype of a torch float32/float64 dtype, else None (no tensor conversion: a lookup)."""
    if not _TORCH_HOST:  # torch is loaded: a torch tensor got here
        torch = sys.modules["torch"]
        _TORCH_HOST.update({torch.float32: np.dtype(np.float32), torch.float64: np.dtype(np.float64)})
    return _TORCH_HOST.get(dtype)


def _torch_from_numpy() -> Callable[[np.ndarray], Any]:
    """``torch.from_numpy`` (zero-copy). Only reached for torch inputs, so torch is loaded already; the
    core never imports a framework itself (tests/test_layers.py)."""
    return sys.modules["torch"].from_numpy


_FACTORS: dict[Any, Any] = {}


def _estimates(xs: list[Any], vs: list[Any], times: list[float], convention: str, xp: Any, dev: Any) -> Any:
    """The clean estimates (B, K, H, D) of the kept steps in four array operations (not two per step).

    Empties ``xs`` and ``vs`` (their arrays are stacked, then dropped).

    z_i = x_i - t_i v_i (noise_at_1) or x_i + (1 - t_i) v_i (noise_at_0), elementwise exactly as the
    per-step formula computes it: the factor t_i (or 1 - t_i, formed in Python floats) is cast to v's
    dtype, as the Python scalar of the per-step product is.
    """
    x = _stack(xs, xp)
    xs.clear()  # the per-step arrays go as soon as they are stacked: peak memory stays O(L*B*H*D)
    v = _stack(vs, xp)
    vs.clear()
    if half_dtype(x.dtype):
        x = xp.astype(x, xp.float32)
    if half_dtype(v.dtype):
        v = xp.astype(v, xp.float32)
    values = tuple(times) if convention == "noise_at_1" else tuple(1.0 - t for t in times)
    key = (values, v.dtype, str(dev), type(v))
    factor = _FACTORS.get(key)
    if factor is None:
        if len(_FACTORS) > 64:
            _FACTORS.clear()
        factor = xp.reshape(xp.asarray(values, dtype=v.dtype, device=dev), (1, len(values), 1, 1))
        _FACTORS[key] = factor
    if isinstance(x, np.ndarray) and isinstance(v, np.ndarray) and x.dtype == v.dtype:
        np.multiply(v, factor, out=v)  # in place on the arrays stacked above: the same operations
        return np.subtract(x, v, out=x) if convention == "noise_at_1" else np.add(x, v, out=x)
    return x - factor * v if convention == "noise_at_1" else x + factor * v


def _stack(arrays: list[Any], xp: Any) -> Any:
    """``xp.stack(arrays, axis=1)``; NumPy's stack costs more than filling a preallocated array."""
    first = arrays[0]
    if isinstance(first, np.ndarray) and all(type(a) is np.ndarray and a.dtype == first.dtype for a in arrays):
        out = np.empty((first.shape[0], len(arrays), *first.shape[1:]), dtype=first.dtype)
        for j, a in enumerate(arrays):
            out[:, j] = a
        return out
    return xp.stack(arrays, axis=1)


def _steps_first_variance(est: np.ndarray, shape: tuple[int, ...], scratch: np.ndarray | None = None,
                          count: Any = None) -> np.ndarray:
    """Tail variance (B, H) of NumPy estimates laid out steps first, ``est`` (L, B*H*D), ``shape`` (B, H, D).

    np.mean's Python layer is most of its cost at these sizes: the same ufuncs, sums over L in sequence
    (NumPy reduces a non-innermost axis element by element), in place where they can be, the sum over D
    on a (B*H, D) view (an innermost reduction of D values as on (B, H, D): the same order). ``scratch``:
    an array of est's shape and dtype that may be overwritten (the deviations go there), else one is
    allocated. ``count``: L as a 0-d array of est's dtype (the same quotients as the int L), else L.
    """
    batch, horizon, dims = shape
    steps = est.shape[0]
    divisor = steps if count is None else count
    mean = np.add.reduce(est, axis=0)
    np.divide(mean, divisor, out=mean)
    dev = np.subtract(est, mean, out=scratch)
    np.square(dev, out=dev)
    per_dim = np.add.reduce(dev, axis=0)
    np.divide(per_dim, divisor, out=per_dim)
    return np.add.reduce(per_dim.reshape(batch * horizon, dims), axis=1).reshape(batch, horizon)


def _variance_of(estimates: Any, xp: Any) -> Any:
    """tail_variance(estimates, L) of exactly the L stacked estimates (B, L, H, D), at least float32."""
    host = host_view(estimates)
    if host is not None and host.dtype in (np.float32, np.float64):  # NumPy, or a CPU torch tensor's view
        batch, steps, horizon, dims = host.shape
        steps_first = host.transpose(1, 0, 2, 3).reshape(steps, batch * horizon * dims)  # a copy, or a view
        variance = _steps_first_variance(steps_first, (batch, horizon, dims))
        return variance if host is estimates else _torch_from_numpy()(variance)
    mean = xp.mean(estimates, axis=-3, keepdims=True)
    return xp.sum(xp.mean((estimates - mean) ** 2, axis=-3), axis=-1)


def _check_velocity(v: Any, x: Any) -> None:
    """The first velocity must be an array of x's framework and shape (not a scalar, list or None)."""
    if type(v) is type(x) and tuple(v.shape) == tuple(x.shape):
        return
    if not is_array(v):
        raise ValueError(
            f"velocity_fn must return an array of shape {tuple(x.shape)} like its input x, got {type(v).__name__}"
        )
    if not same_framework(v, x):
        raise ValueError(
            f"velocity_fn returned a {type(v).__module__}.{type(v).__name__} for a "
            f"{type(x).__module__}.{type(x).__name__} input: pass noise of the framework the velocity uses"
        )
    if tuple(v.shape) != tuple(x.shape):
        raise ValueError(f"velocity_fn must return shape {tuple(x.shape)}, got {tuple(v.shape)}")
