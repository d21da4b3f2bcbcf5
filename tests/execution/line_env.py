"""A 1-D toy environment for the oracle tests: position p += a[0] each step, reward p, success once p >= goal.

It snapshots (p, t) exactly, so a look-ahead from a snapshot replays the live episode. Import as
``from execution.line_env import LineEnv``.
"""

from __future__ import annotations

import numpy as np


class LineEnv:
    """p += a[0]; reward p; success once p >= goal (never with the default); snapshots (p, t)."""

    def __init__(self, goal=np.inf, max_steps=64):
        self.p, self.t, self.goal, self.max_steps = 0.0, 0, goal, max_steps
        self.episode_seed = 5

    @property
    def elapsed_steps(self):
        return self.t

    def get_state(self):
        return (self.p, self.t)

    def set_state(self, state):
        self.p, self.t = state

    def step(self, action):
        self.p += float(action[0])
        self.t += 1
        success = self.p >= self.goal
        return np.array([self.p, float(self.t)]), self.p, success, self.t >= self.max_steps, {"success": success}

    def close(self):
        pass
