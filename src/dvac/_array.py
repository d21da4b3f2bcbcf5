"""Array-API plumbing shared by the core, the integrations and the benchmark (internal, but documented).

The core accepts NumPy arrays, torch tensors and JAX arrays through the Array API standard
(`array-api-compat`), so one code path serves every framework and results stay on the caller's
device. Only :func:`to_numpy` copies to the host, and the core calls it only for the small integer
decisions (and the per-row thresholds) that drive a Python-side action queue.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from array_api_compat import array_namespace, device, is_jax_array, is_torch_array

__all__ = ["array_namespace", "device", "to_numpy", "host_view", "is_array", "is_half", "at_least_float32", "same_framework"]


def is_array(x: Any) -> bool:
    """True when ``x`` is an array the Array API layer understands (not a Python scalar)."""
    try:
        array_namespace(x)
    except TypeError:
        return False
    return True


def to_numpy(x: Any) -> np.ndarray:
    """Copy any supported array (NumPy, torch on any device, JAX) to a host NumPy array."""
    if isinstance(x, np.ndarray):
        return x
    if is_torch_array(x):
        x = x.detach().to("cpu")
        if str(x.dtype) == "torch.bfloat16":  # NumPy has no bfloat16: widen exactly to float32
            x = x.float()
        return x.numpy()
    if is_jax_array(x):
        return np.asarray(x)
    return np.asarray(x)


def host_view(x: Any) -> np.ndarray | None:
    """``x`` as NumPy without a copy: a NumPy array, or a CPU torch tensor outside autograd; else None.

    The hot paths use it to run their few float operations through NumPy's ufuncs (the same IEEE
    operations as torch's CPU kernels, without the dispatch cost); anything else takes the Array API path.
    """
    if type(x) is np.ndarray:
        return x
    if type(x).__module__ != "torch" or x.requires_grad:
        return None
    try:
        return x.numpy()  # zero-copy; refuses CUDA, bfloat16 and conj/neg views (those take the general path)
    except (RuntimeError, TypeError):
        return None


def is_half(x: Any) -> bool:
    """True for 16-bit floats (float16, bfloat16) of any framework."""
    return str(getattr(x, "dtype", "")).split(".")[-1] in ("float16", "bfloat16")


def at_least_float32(x: Any) -> Any:
    """``x`` itself, or an exact float32 copy of a 16-bit float array on the same device.

    The denoising variance of a pi0-class policy is ~1e-5 .. 1e-3 in normalized units; its squares and the
    window's sigma underflow or lose all precision in float16/bfloat16, so every variance, mean, sigma and
    tau is computed in at least float32 whatever the input dtype.
    """
    if not is_half(x):
        return x
    xp = array_namespace(x)
    return xp.astype(x, xp.float32)


def same_framework(a: Any, b: Any) -> bool:
    """Whether two arrays come from the same array library (NumPy, torch, JAX, ...)."""
    return array_namespace(a) is array_namespace(b) or type(a).__module__.split(".")[0] == type(b).__module__.split(".")[0]
