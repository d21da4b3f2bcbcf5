"""Shared fixtures: analytic flows with known answers."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def point_mass_velocity(target: np.ndarray):
    """The exact flow to a point mass a (t=1 noise): x_t = t*noise + (1-t)*a, so v = (x - a) / t."""

    def velocity(x, t):
        return (x - target) / t[:, None, None]

    return velocity
