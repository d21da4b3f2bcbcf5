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

__all__ = ["array_namespace", "device", "to_numpy", "is_array"]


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
