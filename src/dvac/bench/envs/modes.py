"""Multimodal scripted experts: K distinct ways of doing a task, each a detour around MetaWorld's expert.

A mode is a *via-point detour on the task's main transport leg*, the point where a person doing the
task by hand would choose a route: once the trigger of the task fires (the object has moved 2 cm
from where it lay when the hand first came within 6 cm of it, i.e. it is being carried or pushed to
the goal, not merely settling after the reset; for reach, the hand has covered 30 % of its way to
the goal), the expert is replaced by a straight move to a via-point placed halfway
between the hand and the expert's destination of that leg, offset by :data:`DETOUR_OFFSET_M`

* ``left``:  +offset along the horizontal normal of the leg (counter-clockwise from its direction),
* ``right``: -offset along the same normal,
* ``above``: +offset in z;

once the hand is within :data:`VIA_TOLERANCE_M` of the via-point (horizontally for ``left`` / ``right``,
whose bend is horizontal: a hand holding a puck on the table cannot sink to the leg's mid-height; in 3-D
for ``above``), or after :data:`MAX_DETOUR_STEPS`,
MetaWorld's expert takes over again, and it reads the object's state from every observation, so it
finishes the task from wherever the detour left it. The gripper command during the detour is the
expert's own (it keeps holding what it holds). K = 2 uses (left, right), K = 3 (left, right, above);
K = 1 is MetaWorld's expert unchanged. The modes were chosen from the tasks' geometry before any
policy was trained or evaluated: symmetric side detours make a bimodal action distribution whose
mean (straight ahead) is itself no demonstrated action, the textbook case of multimodality.

The episode's mode is a deterministic function of its layout seed, equally likely over the K modes:
``numpy.random.default_rng(SeedSequence([layout_seed, 0x30DE])).integers(K)`` (:func:`mode_of_seed`).
The *choice window* of an episode is ``[start, stop)``: ``start`` = the step the trigger fired (the
modes part there), ``stop`` = the step the via-point was reached plus as many steps again (the detour's
outbound leg and an equally long return leg, after which the modes' paths meet on the way to the goal),
cut at the episode's end.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dvac._validate import require_int
from dvac.bench.envs.config import resolve_task
from dvac.bench.envs.experts import ExpertPolicy

__all__ = [
    "DETOUR_OFFSET_M",
    "MAX_DETOUR_STEPS",
    "MAX_MODES",
    "MODE_NAMES",
    "MODE_TASKS",
    "VIA_TOLERANCE_M",
    "ModalExpert",
    "mode_names",
    "mode_of_seed",
]

MODE_NAMES: tuple[str, ...] = ("left", "right", "above")
"""The modes in the order K takes them: K = 2 is the first two, K = 3 all three."""
MAX_MODES = len(MODE_NAMES)
DETOUR_OFFSET_M = 0.08
"""How far the via-point lies off the straight leg (metres): a clear detour, inside the hand's reach."""
VIA_TOLERANCE_M = 0.02
"""The via-point counts as reached within this distance (metres)."""
MAX_DETOUR_STEPS = 40
"""The expert takes over after this many detour steps even if the via-point was not reached."""
_DETOUR_GAIN = 10.0  # MetaWorld's experts' own proportional gain on most tasks
_MODE_STREAM = 0x30DE  # mixed into the layout seed for the mode draw
_OBJECT_MOVED_M = 0.02  # the object has left its resting place
_HAND_AT_OBJECT_M = 0.06  # the hand is at the object (the experts grasp within a few cm of obs[4:7])
_REACH_PROGRESS = 0.3  # reach: the share of the way to the goal covered before the detour


def _goal(obs: np.ndarray) -> np.ndarray:
    return obs[-3:]


@dataclass(frozen=True)
class _TaskModes:
    """Where a task's modes part: the trigger and the destination of the leg the detour bends."""

    trigger: str
    """``"object_moved"`` (obs[4:7] moved > 2 cm since the hand reached it) or ``"hand_progress"``."""
    destination: Callable[[np.ndarray], np.ndarray]
    """obs (39,) -> xyz (3,) the expert heads for on that leg."""


MODE_TASKS: dict[str, _TaskModes] = {
    # Carry the puck to the goal.
    "pick-place-v3": _TaskModes("object_moved", _goal),
    # Push the gripped puck to the goal.
    "push-v3": _TaskModes("object_moved", _goal),
    # Carry the peg to the expert's pre-insertion point in front of the hole.
    "peg-insert-side-v3": _TaskModes("object_moved", lambda o: np.array([0.05, o[-2], 0.16])),
    # Free-space reach to the goal.
    "reach-v3": _TaskModes("hand_progress", _goal),
    # Carry the wrench to the expert's point above the peg.
    "assembly-v3": _TaskModes("object_moved", lambda o: o[-3:] + np.array([0.12, 0.0, 0.14])),
    # Carry the hammer to the expert's point in front of the nail.
    "hammer-v3": _TaskModes("object_moved", lambda o: np.array([0.05, 0.71, 0.16])),
    # Carry the ball to the expert's point above the hoop.
    "basketball-v3": _TaskModes("object_moved", lambda o: np.array([o[-3], 0.875, 0.35])),
    # Carry the cube from one bin to the goal in the other.
    "bin-picking-v3": _TaskModes("object_moved", _goal),
    # Sweep the puck across the table into the hole.
    "sweep-into-v3": _TaskModes("object_moved", _goal),
    # Pull the puck back toward the goal.
    "push-back-v3": _TaskModes("object_moved", _goal),
}
"""Tasks that have modes, with their choice points (see the module docstring)."""


def mode_names(num_modes: int) -> tuple[str, ...]:
    """The names of the first ``num_modes`` modes (1: ``("expert",)``, MetaWorld's expert unchanged)."""
    num_modes = require_int("num_modes", num_modes, low=1, high=MAX_MODES)
    return ("expert",) if num_modes == 1 else MODE_NAMES[:num_modes]


def mode_of_seed(layout_seed: int, num_modes: int) -> int:
    """The mode (0..num_modes-1) of the episode with this layout seed; 0 when ``num_modes`` is 1."""
    layout_seed = require_int("layout_seed", layout_seed, low=0)
    num_modes = require_int("num_modes", num_modes, low=1, high=MAX_MODES)
    if num_modes == 1:
        return 0
    rng = np.random.default_rng(np.random.SeedSequence([layout_seed, _MODE_STREAM]))
    return int(rng.integers(num_modes))


def _via_point(hand: np.ndarray, destination: np.ndarray, mode_name: str) -> np.ndarray:
    """The detour's via-point: halfway along ``hand -> destination``, offset by the mode."""
    middle = hand + 0.5 * (destination - hand)
    if mode_name == "above":
        return middle + np.array([0.0, 0.0, DETOUR_OFFSET_M])
    heading = destination[:2] - hand[:2]
    norm = float(np.linalg.norm(heading))
    # A leg with no horizontal extent has no left/right: bend it along y (the table's width).
    normal = np.array([0.0, 1.0]) if norm < 1e-6 else np.array([-heading[1], heading[0]]) / norm
    sign = 1.0 if mode_name == "left" else -1.0
    return middle + sign * DETOUR_OFFSET_M * np.r_[normal, 0.0]


class ModalExpert:
    """MetaWorld's expert with a mode-specific detour (module docstring); stateful within an episode.

    Call :meth:`begin_episode` after every reset, then call it like :class:`ExpertPolicy` with
    ``(39,)`` observations, one per step in order. :attr:`choice_window` is the episode's window
    (None until the detour has ended; the trigger may never fire on a failed episode).
    """

    def __init__(self, task: str, num_modes: int) -> None:
        self.task = resolve_task(task)
        if self.task not in MODE_TASKS:
            raise ValueError(
                f"task={self.task!r} has no modes (tasks with modes: {sorted(MODE_TASKS)})"
            )
        self.num_modes = require_int("num_modes", num_modes, low=1, high=MAX_MODES)
        self._spec = MODE_TASKS[self.task]
        self._expert = ExpertPolicy(self.task)
        self.mode = 0
        self._reset_state()

    def _reset_state(self) -> None:
        self._step = 0
        self._first_obs: np.ndarray | None = None
        self._rest: np.ndarray | None = None  # the object's position when the hand first reached it
        self._start: int | None = None  # the step the trigger fired
        self._via: np.ndarray | None = None
        self._reached: int | None = None  # the step the detour ended

    def begin_episode(self, layout_seed: int, mode: int | None = None) -> int:
        """Start an episode: its mode is ``mode`` or :func:`mode_of_seed`; returns the mode."""
        self.mode = mode_of_seed(layout_seed, self.num_modes) if mode is None else require_int(
            "mode", mode, low=0, high=self.num_modes - 1)
        self._reset_state()
        return self.mode

    @property
    def mode_name(self) -> str:
        return mode_names(self.num_modes)[self.mode]

    @property
    def choice_window(self) -> tuple[int, int] | None:
        if self._start is None or self._reached is None:
            return None
        return self._start, self._reached + (self._reached - self._start)

    def _triggered(self, obs: np.ndarray) -> bool:
        first = self._first_obs
        if self._spec.trigger == "object_moved":
            if self._rest is None:
                if float(np.linalg.norm(obs[:3] - obs[4:7])) < _HAND_AT_OBJECT_M:
                    self._rest = obs[4:7].copy()
                return False
            return float(np.linalg.norm(obs[4:7] - self._rest)) > _OBJECT_MOVED_M
        total = float(np.linalg.norm(self._spec.destination(first) - first[:3]))
        covered = float(np.linalg.norm(obs[:3] - first[:3]))
        return covered >= _REACH_PROGRESS * total

    def __call__(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != (39,):
            raise ValueError(f"ModalExpert takes one (39,) observation per step, got {obs.shape}")
        action = self._expert(obs)
        step = self._step
        self._step += 1
        if self._first_obs is None:
            self._first_obs = obs.copy()
        if self.num_modes == 1 or self._reached is not None:
            return action
        hand = obs[:3]
        if self._start is None:
            if not self._triggered(obs):
                return action
            self._start = step
            self._via = _via_point(hand, self._spec.destination(obs), self.mode_name)
        miss = self._via - hand if self.mode_name == "above" else (self._via - hand)[:2]
        if float(np.linalg.norm(miss)) < VIA_TOLERANCE_M or step - self._start >= MAX_DETOUR_STEPS:
            self._reached = step
            return action
        detour = np.empty_like(action)
        detour[:3] = np.clip(_DETOUR_GAIN * (self._via - hand), -1.0, 1.0)
        detour[3] = action[3]
        return detour
