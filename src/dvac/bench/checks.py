"""Argument checks shared by the benchmark's configs: a ValueError naming the parameter and the value."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["require_int", "require_float"]


def require_int(name: str, value: Any, *, low: int | None = None, high: int | None = None) -> None:
    """``value`` must be an integer (not a bool: ``chunk_size=True`` is a bug, not a 1) within [low, high]."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if low is not None and value < low:
        raise ValueError(f"{name} must be >= {low}, got {value!r}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be <= {high}, got {value!r}")


def require_float(name: str, value: Any, *, low: float | None = None, high: float | None = None,
                  positive: bool = False) -> None:
    """``value`` must be a finite real number within [low, high] (and > 0 when ``positive``)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and not value > 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    if low is not None and value < low:
        raise ValueError(f"{name} must be >= {low}, got {value!r}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be <= {high}, got {value!r}")
