"""Array-API plumbing shared by the core modules.

The core accepts NumPy arrays, torch tensors and JAX arrays through the Array API standard
(`array-api-compat`), so one code path serves every framework and results stay on the caller's
device. Only :func:`to_numpy` copies to the host, and the core calls it only for the small integer
decisions (and the per-row thresholds) that drive a Python-side action queue.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from array_api_compat import array_namespace, device, is_jax_array, is_torch_array

__all__ = ["array_namespace", "device", "to_numpy", "is_array", "check_env_ids"]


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
        return x.detach().to("cpu").numpy()
    if is_jax_array(x):
        return np.asarray(x)
    return np.asarray(x)


def check_env_ids(env_ids: Any, num_envs: int) -> np.ndarray:
    """Environment ids as int64 (b,): None means all of them; raise unless distinct integers in [0, num_envs)."""
    if env_ids is None:
        return np.arange(num_envs)
    rows = np.asarray(list(env_ids) if isinstance(env_ids, list | tuple | range) else to_numpy(env_ids))
    if rows.ndim != 1 or (rows.size and rows.dtype.kind not in "iu"):
        raise ValueError(f"env_ids must be a 1-D sequence of integers, got env_ids={env_ids!r}")
    rows = rows.astype(np.int64)
    if rows.size and (rows.min() < 0 or rows.max() >= num_envs):
        raise ValueError(f"env_ids must lie in [0, {num_envs}), got env_ids={rows.tolist()}")
    if len(np.unique(rows)) != len(rows):
        raise ValueError(f"env_ids must not repeat, got env_ids={rows.tolist()}")
    return rows
