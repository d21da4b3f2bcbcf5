"""Phase labels from simulator state: is the robot OPERATING on an object or just MOVING?

DVAC's premise is that precision matters most while the gripper is in contact-rich interaction
with the scene ("operating") and least while it travels ("moving"). This module gives that
notion an operational, testable definition for MetaWorld's Sawyer scenes, computed from the
MuJoCo model and data alone (contacts ``data.contact`` / ``data.ncon``, body positions,
geometry distances) so that it never depends on a task's reward code.

Definitions
-----------
Bodies are classified once per model:

* **gripper**: the body ``right_hand`` and all its descendants (``hand``, ``rightclaw``,
  ``rightpad``, ``leftclaw``, ``leftpad``).
* **robot**: everything else under the robot's base, and the mocap body (never an object).
* **static scene**: the world body (floor), ``tablelink`` and ``RetainingWall``.
* **free object**: a body with a free joint on its chain to the world (a puck, peg, nut, hammer),
  together with its descendants.
* **constrained object**: any other body (a door, drawer, button box, window, faucet, or a
  static fixture such as a peg box or a wall): it has no free joint, so it can only move along
  its hinges/slides, or not at all.

A step's *raw* label is OPERATING when, after the step's physics, at least one of:

1. a gripper geom touches a constrained object (pushing a button, pulling a handle, bumping a
   wall): the contact itself is the task-relevant interaction;
2. a gripper geom touches a free object that is also in contact with anything other than the
   gripper -- the table included -- (grasping or pushing an object that rests on the table,
   inserting a held peg into its box). We deliberately count the table: an object that touches
   the gripper *and* its support is being acquired, pushed or placed, and only an object that
   touches nothing but the gripper is being *carried*, which is MOVING;
3. the gripper opening changes by more than ``opening_change_threshold`` within one step while the
   gripper's centre point (midway between the two finger pads) is within ``near_object_distance``
   (8 cm) of one of the task's object points (closing on or releasing the object). The object
   points are MetaWorld's object positions from the observation (``obs[4:7]``, and ``obs[11:14]``
   for two-object tasks), e.g. the puck's centre or the door's handle, which the caller passes in.
   Distances to whole fixtures would be wrong here: the door-open expert closes its gripper
   while passing within 6 cm of the door panel, 19 cm from the handle it is heading for.

The gripper opening is MetaWorld's own observation feature (``obs[3]``): the distance between
the ``rightclaw`` and ``leftclaw`` bodies divided by 0.1 m and clipped to [0, 1], so the default
threshold 0.01 is 1 mm of finger travel per step. Measured on scripted experts, closing moves
the fingers by 0.4-7 mm per step, while the contact jitter of a held object stays below 0.7 mm.

Contacts are counted as MuJoCo reports them; the Sawyer finger geoms have a 1 mm margin, so
"touching" means "within 1 mm". Rules 1 and 2 look at the contacts after *every* physics substep
of the control step (MetaWorld runs 5 MuJoCo steps of 2.5 ms per control step; the environment
feeds them to :meth:`PhaseLabeler.observe_substep`), because an impact can start and end
between two control steps: the drawer-open expert hits the handle and the drawer coasts on.

Post-processing per episode (:func:`smooth_phase_labels`): interior runs of at most ``gap``
MOVING steps between OPERATING steps are filled, then every OPERATING step is widened by
``widen`` steps on each side, so a segment covers the approach just before a contact and the
retreat just after it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvac._validate import require_int

GRIPPER_ROOT_BODY = "right_hand"
"""Name of the body whose subtree is the gripper (hand, claws and pads)."""

ROBOT_ROOT_BODIES = ("base", "mocap")
"""Top-level bodies that belong to the robot (the arm is under ``base``)."""

STATIC_SCENE_BODIES = ("tablelink", "RetainingWall")
"""Top-level bodies of the static scene; the world body (the floor) is static too."""

FINGER_BODIES = ("rightclaw", "leftclaw")
"""The two bodies whose distance is MetaWorld's gripper opening."""

PAD_BODIES = ("rightpad", "leftpad")
"""The finger pads; the gripper's centre point is midway between them."""

MAX_FINGER_DISTANCE = 0.1
"""Metres; MetaWorld normalises the finger distance by this and clips to [0, 1]."""

# Geom roles, one per geom of the model.
ROLE_ROBOT = 0
ROLE_GRIPPER = 1
ROLE_STATIC = 2
ROLE_FREE_OBJECT = 3
ROLE_CONSTRAINED_OBJECT = 4


@dataclass(frozen=True)
class RawPhase:
    """The raw (unsmoothed) phase of one step and the evidence behind it."""

    operating: bool
    """True when any of the three rules below holds."""
    touching_constrained: bool
    """Rule 1: a gripper geom touches a constrained object."""
    engaging_free_object: bool
    """Rule 2: a gripper geom touches a free object that also touches something else."""
    actuating_near_object: bool
    """Rule 3: the gripper opening changed by more than the threshold near an object point."""
    gripper_opening: float
    """Normalised gripper opening in [0, 1] after the step (MetaWorld's ``obs[3]``)."""


class PhaseLabeler:
    """Per-step raw OPERATING labels for one MuJoCo model (see the module docstring).

    Stateful through the previous gripper opening (rule 3) and the contacts accumulated over the
    current control step's substeps: call :meth:`reset` after every environment reset,
    optionally :meth:`observe_substep` after every physics substep, and :meth:`label` once
    after every control step.

    Args:
        model: the ``mujoco.MjModel`` of a MetaWorld Sawyer scene.
        opening_change_threshold: rule 3's minimum per-step change of the normalised opening.
        near_object_distance: rule 3's maximum distance, in metres, from the gripper's centre
            point to an object point.
    """

    def __init__(
        self,
        model,
        *,
        opening_change_threshold: float = 0.01,
        near_object_distance: float = 0.08,
    ) -> None:
        if not opening_change_threshold > 0:
            raise ValueError(
                f"opening_change_threshold must be > 0, got {opening_change_threshold!r}"
            )
        if not near_object_distance > 0:
            raise ValueError(f"near_object_distance must be > 0, got {near_object_distance!r}")
        self.model = model
        self.opening_change_threshold = float(opening_change_threshold)
        self.near_object_distance = float(near_object_distance)
        self.geom_role, self.geom_free_owner = classify_geoms(model)
        # The same tables as Python lists: a step has a handful of contacts, which plain indexing reads
        # faster than NumPy's per-call set-up (the rules run after every physics substep).
        self._roles = self.geom_role.tolist()
        self._owners = self.geom_free_owner.tolist()
        self._finger_body_ids = tuple(_body_id(model, name) for name in FINGER_BODIES)
        self._pad_body_ids = tuple(_body_id(model, name) for name in PAD_BODIES)
        self._previous_opening: float | None = None
        self._substep_constrained = False
        self._substep_engaging = False

    def reset(self, data) -> None:
        """Start an episode: remember its initial gripper opening, forget substep contacts."""
        self._previous_opening = self.gripper_opening(data)
        self._substep_constrained = self._substep_engaging = False

    def gripper_opening(self, data) -> float:
        """Normalised gripper opening in [0, 1], as in MetaWorld's observation ``obs[3]``."""
        right, left = self._finger_body_ids
        distance = float(np.linalg.norm(data.xpos[right] - data.xpos[left]))
        return float(np.clip(distance / MAX_FINGER_DISTANCE, 0.0, 1.0))

    def gripper_center(self, data) -> np.ndarray:
        """Point midway between the finger pads, ``(3,)`` world frame."""
        right, left = self._pad_body_ids
        return 0.5 * (data.xpos[right] + data.xpos[left])

    def gripper_touches(self, data, geom_mask: np.ndarray) -> bool:
        """Whether any gripper geom is in contact with a geom selected by ``geom_mask`` (ngeom,)."""
        pairs = _contact_pairs(data)
        if pairs.shape[0] == 0:
            return False
        gripper = self.geom_role[pairs] == ROLE_GRIPPER
        selected = geom_mask[pairs]
        return bool(np.any((gripper[:, 0] & selected[:, 1]) | (gripper[:, 1] & selected[:, 0])))

    def observe_substep(self, data) -> None:
        """Accumulate the contacts of an intermediate physics substep (rules 1 and 2).

        MetaWorld runs 5 MuJoCo steps per control step; an impact can begin and end between two
        control steps (the drawer expert *hits* the handle and the drawer coasts), so the
        environment calls this after every substep and :meth:`label` ORs the accumulated
        contacts with those of the final state.
        """
        touching_constrained, engaging_free = self._contact_rules(data)
        self._substep_constrained |= touching_constrained
        self._substep_engaging |= engaging_free

    def label(self, data, object_points: np.ndarray) -> RawPhase:
        """Raw phase of the control step that ended in ``data`` (call once per step).

        Args:
            data: the ``mujoco.MjData`` after the step.
            object_points: ``(K, 3)`` (or ``(3,)``) world positions of the task's objects, for
                rule 3 (MetaWorld's ``_get_pos_objects()`` reshaped to ``(K, 3)``).
        """
        object_points = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
        touching_constrained, engaging_free = self._contact_rules(data)
        touching_constrained |= self._substep_constrained
        engaging_free |= self._substep_engaging
        self._substep_constrained = self._substep_engaging = False

        opening = self.gripper_opening(data)
        previous = self._previous_opening
        self._previous_opening = opening
        actuating_near = False
        if previous is not None and abs(opening - previous) > self.opening_change_threshold:
            distances = np.linalg.norm(object_points - self.gripper_center(data), axis=1)
            actuating_near = bool(np.any(distances < self.near_object_distance))

        return RawPhase(
            operating=touching_constrained or engaging_free or actuating_near,
            touching_constrained=touching_constrained,
            engaging_free_object=engaging_free,
            actuating_near_object=actuating_near,
            gripper_opening=opening,
        )

    def _contact_rules(self, data) -> tuple[bool, bool]:
        """(rule 1, rule 2) for the contacts currently in ``data``.

        Rule 1: some contact joins a gripper geom to a constrained object's geom. Rule 2: some contact joins
        a gripper geom to a free object's geom, and that object also touches a geom that is not the gripper's.
        """
        ncon = data.ncon
        if ncon == 0:
            return False, False
        roles, owners = self._roles, self._owners
        pairs = data.contact.geom[:ncon].tolist()
        partners = []  # the non-gripper geom of every contact between a gripper geom and another one
        for a, b in pairs:
            gripper_a, gripper_b = roles[a] == ROLE_GRIPPER, roles[b] == ROLE_GRIPPER
            if gripper_a != gripper_b:
                partners.append(b if gripper_a else a)
        if not partners:
            return False, False
        touching_constrained = any(roles[p] == ROLE_CONSTRAINED_OBJECT for p in partners)
        held_objects = {owners[p] for p in partners if roles[p] == ROLE_FREE_OBJECT}
        for owner in held_objects:
            for a, b in pairs:
                in_a, in_b = owners[a] == owner, owners[b] == owner
                if in_a != in_b and roles[b if in_a else a] != ROLE_GRIPPER:
                    return touching_constrained, True
        return touching_constrained, False


def classify_geoms(model) -> tuple[np.ndarray, np.ndarray]:
    """Role of every geom and, for free-object geoms, the body that owns the free joint.

    Returns:
        ``(geom_role (ngeom,) int64, geom_free_owner (ngeom,) int64)``: roles are the
        ``ROLE_*`` constants; ``geom_free_owner`` is the id of the nearest body with a free
        joint on the geom's chain to the world, or -1 when there is none.
    """
    body_role, body_free_owner = classify_bodies(model)
    geom_body = np.asarray(model.geom_bodyid, dtype=np.int64)
    return body_role[geom_body], body_free_owner[geom_body]


def classify_bodies(model) -> tuple[np.ndarray, np.ndarray]:
    """Role of every body and the owner of its free joint (see :func:`classify_geoms`).

    Returns:
        ``(body_role (nbody,) int64, body_free_owner (nbody,) int64)``.
    """
    import mujoco

    gripper_root = _body_id(model, GRIPPER_ROOT_BODY)
    robot_roots = {_body_id(model, name) for name in ROBOT_ROOT_BODIES}
    static_roots = {0} | {
        body
        for name in STATIC_SCENE_BODIES
        if (body := mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)) >= 0
    }
    parents = np.asarray(model.body_parentid)
    roots = np.asarray(model.body_rootid)
    free = mujoco.mjtJoint.mjJNT_FREE

    body_role = np.empty(model.nbody, dtype=np.int64)
    body_free_owner = np.full(model.nbody, -1, dtype=np.int64)
    for body in range(model.nbody):
        chain = _ancestors(parents, body)  # body, parent, ..., up to (excluding) the world
        if gripper_root in chain:
            body_role[body] = ROLE_GRIPPER
        elif int(roots[body]) in robot_roots:
            body_role[body] = ROLE_ROBOT
        elif int(roots[body]) in static_roots:
            body_role[body] = ROLE_STATIC
        else:
            owners = [
                b
                for b in chain
                if any(
                    model.jnt_type[model.body_jntadr[b] + k] == free
                    for k in range(model.body_jntnum[b])
                )
            ]
            if owners:
                body_role[body] = ROLE_FREE_OBJECT
                body_free_owner[body] = owners[0]
            else:
                body_role[body] = ROLE_CONSTRAINED_OBJECT
    return body_role, body_free_owner


def smooth_phase_labels(raw: np.ndarray, gap: int = 5, widen: int = 2) -> np.ndarray:
    """Episode-level post-processing of raw OPERATING labels.

    First every interior run of at most ``gap`` False steps that has True on both sides is set to
    True (a contact that flickers for a few steps is one interaction); then every True step is
    widened by ``widen`` steps on both sides (binary dilation, clipped at the episode's ends).

    Args:
        raw: ``(T,)`` bool, raw per-step labels (True = OPERATING).
        gap: longest run of MOVING steps between OPERATING steps that is filled; >= 0.
        widen: steps added on each side of every OPERATING step; >= 0.

    Returns:
        ``(T,)`` bool, the smoothed labels (a new array).
    """
    labels = np.asarray(raw)
    if labels.ndim != 1:
        raise ValueError(f"raw must be 1-D (T,), got shape {labels.shape}")
    if labels.dtype != np.bool_:
        if labels.size and not np.all((labels == 0) | (labels == 1)):
            raise ValueError(f"raw must be boolean (or 0/1), got values of dtype {labels.dtype}")
        labels = labels.astype(bool)
    gap = require_int("gap", gap, low=0)
    widen = require_int("widen", widen, low=0)

    filled = labels.copy()
    true_steps = np.flatnonzero(labels)
    if true_steps.size >= 2:
        run_lengths = np.diff(true_steps) - 1  # False steps between consecutive True steps
        for k in np.flatnonzero((run_lengths > 0) & (run_lengths <= gap)):
            filled[true_steps[k] + 1 : true_steps[k + 1]] = True

    widened = filled.copy()
    for shift in range(1, int(widen) + 1):
        widened[shift:] |= filled[:-shift]
        widened[:-shift] |= filled[shift:]
    return widened


def phase_segments(labels: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True in ``labels`` (T,) as half-open ``(start, stop)`` step ranges."""
    labels = np.asarray(labels, dtype=bool)
    if labels.ndim != 1:
        raise ValueError(f"labels must be 1-D (T,), got shape {labels.shape}")
    padded = np.concatenate(([False], labels, [False])).astype(np.int8)
    edges = np.diff(padded)
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def _contact_pairs(data) -> np.ndarray:
    """Geom ids of the active contacts, ``(ncon, 2)`` int64."""
    if data.ncon == 0:
        return np.zeros((0, 2), dtype=np.int64)
    return np.asarray(data.contact.geom[: data.ncon], dtype=np.int64).reshape(-1, 2)


def _ancestors(parents: np.ndarray, body: int) -> list[int]:
    chain = []
    while body != 0:
        chain.append(body)
        body = int(parents[body])
    return chain


def _body_id(model, name: str) -> int:
    import mujoco

    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if body < 0:
        raise ValueError(f"the model has no body named {name!r}; is it a MetaWorld Sawyer scene?")
    return int(body)
