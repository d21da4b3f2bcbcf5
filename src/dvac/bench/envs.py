"""MetaWorld v3 environments for the DVAC benchmark: seeded layouts, test conditions, phase labels.

:func:`make_env` wraps one MetaWorld 3.1.1 task in a standard Gymnasium environment
(``reset(seed=...) -> (obs, info)``, ``step(a) -> (obs, reward, terminated, truncated, info)``)
and fixes MetaWorld's traps:

* ``MetaWorld.reset(seed=...)`` ignores its seed, and the goal-observable classes freeze the
  object/goal layout after construction. The wrapper unfreezes the layout
  (``_freeze_rand_vec = False``, ``seeded_rand_vec = True``) and calls ``env.seed(seed)`` on
  ``reset(seed=seed)``, so a seed gives one reproducible layout and different seeds give
  different layouts; ``reset()`` without a seed draws the next layout from the same stream.
* MetaWorld truncates at ``max_path_length`` = 500 steps and *raises* when stepped beyond. The
  wrapper truncates at ``EnvConfig.max_episode_steps`` (<= 500) and raises a clear
  ``RuntimeError`` when stepped after the episode ended.
* MetaWorld never terminates; here ``terminated`` is True at the first success when
  ``EnvConfig.terminate_on_success`` (the default).
* Observations are MetaWorld's 39-dim state vectors (no rendering: it is slow on CPU).
* The physics is stepped one MuJoCo substep at a time so that the phase labeler sees every
  substep's contacts (:func:`dvac.bench.phases.PhaseLabeler.observe_substep`); the trajectory
  is bit-identical to MetaWorld's own ``mj_step(nstep=5)``.

Conditions (:data:`CONDITIONS`), each driven by its own RNG seeded from the layout seed, so the
layout of seed s is the same under every condition:

* ``"clean"``: nothing added.
* ``"perturbed"``: once per episode, at a step drawn uniformly from
  ``EnvConfig.perturbation_step_range``, the task's object is displaced by
  ``perturbation_magnitude`` metres in a uniformly random horizontal direction, so a policy that
  keeps executing an open-loop chunk misses. What moves (see :func:`perturbation_target`):
  a free object (puck, peg, nut, hammer) moves through the ``qpos`` of its free joint, with its
  velocity zeroed, the way MetaWorld's ``_set_obj_xyz`` places objects; the goal stays (the
  task is to bring the object there). An articulated or fixed fixture (drawer, door, button
  box) has no free joint, so its root body is shifted through ``model.body_pos`` *together with
  the goal*, because its goal is defined in the fixture's frame; for ``reach`` tasks only the
  goal moves. The displacement never teleports an object out of the gripper: it waits while
  the gripper touches the object, and it rejects directions that would make the object
  penetrate the robot or another object, or take a goal outside MetaWorld's goal space or an
  object out of the hand's reach (16 evenly spaced directions are tried, in random order). It
  is applied at the start of a step, before that step's action is simulated, so the step's
  observation already shows it; ``info["perturbed"]`` is True on that step and
  ``info["perturbation"]`` describes it. A displacement that stays impossible all episode
  (disassemble's nut cannot leave its peg sideways) never happens: the summary's
  ``perturbation`` is then None.
* ``"actuation_noise"``: i.i.d. Gaussian noise (``actuation_noise_std``) is added to every
  commanded action, and the result is clipped to the action space before it is executed.
* ``"obs_noise"``: i.i.d. Gaussian noise (``obs_noise_std``) is added to every returned
  observation (all 39 entries); success and phase labels use the true state.

Every step's ``info`` carries ``success`` (bool), ``operating_raw`` (bool, the raw phase label
of :class:`dvac.bench.phases.PhaseLabeler`), ``perturbed`` (bool), ``perturbation`` (dict or
None), ``executed_action`` (4,), ``observation_clean`` (39,), ``step`` (0-based index of the
step) and MetaWorld's own metrics; the last step of an episode also carries
``episode_summary`` (:class:`EpisodeSummary`, with the smoothed phase labels).

Seeds: layouts for training demonstrations are drawn from seeds ``0, 1, ...`` and must stay
below :data:`EVAL_SEED_BASE`; evaluation uses seeds from :data:`EVAL_SEED_BASE` = 1_000_000 on
(:func:`evaluation_seeds`), so no evaluation layout is ever seen in training.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np

from dvac.bench.phases import (
    ROLE_FREE_OBJECT,
    ROLE_STATIC,
    PhaseLabeler,
    classify_bodies,
    smooth_phase_labels,
)

from .checks import require_float, require_int

TASKS: tuple[str, ...] = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "hand-insert-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-open-v3",
    "faucet-close-v3",
    "hammer-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "pick-place-wall-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "plate-slide-v3",
    "plate-slide-side-v3",
    "plate-slide-back-v3",
    "plate-slide-back-side-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "soccer-v3",
    "stick-push-v3",
    "stick-pull-v3",
    "push-v3",
    "push-wall-v3",
    "push-back-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-open-v3",
    "window-close-v3",
)
"""The 50 MetaWorld v3 task names, in MetaWorld's (MT50) order."""

CONDITIONS: tuple[str, ...] = ("clean", "perturbed", "actuation_noise", "obs_noise")
"""Test conditions understood by :class:`EnvConfig`."""

MAX_PATH_LENGTH = 500
"""MetaWorld's hard episode limit; its ``step`` raises beyond it."""

OBSERVATION_DIM = 39
ACTION_DIM = 4

EVAL_SEED_BASE = 1_000_000
"""Evaluation layout seeds start here; training seeds must be smaller (disjoint layouts)."""

GOAL_PERTURBATION_TASKS = frozenset({"reach-v3", "reach-wall-v3"})
"""Tasks whose object is irrelevant: the ``perturbed`` condition moves their goal instead."""

_NUM_PERTURBATION_DIRECTIONS = 16  # directions tried per step before deferring to the next step
_PENETRATION_TOLERANCE = 0.002  # metres; deeper contacts after a displacement reject it
_CONDITION_STREAM = 0xD7AC  # mixed into the layout seed for the condition's own RNG


def resolve_task(name: str) -> str:
    """Canonical MetaWorld v3 name of a task (``"peg-insert-side"`` -> ``"peg-insert-side-v3"``).

    Case, surrounding blanks and ``_`` vs ``-`` are ignored; the ``-v3`` suffix is optional.

    Raises:
        ValueError: the name is not a MetaWorld v3 task (the message suggests close names).
    """
    if not isinstance(name, str):
        raise ValueError(f"task must be a string, got {name!r}")
    normalized = name.strip().lower().replace("_", "-")
    if not normalized.endswith("-v3"):
        normalized = f"{normalized}-v3"
    if normalized in TASKS:
        return normalized
    close = difflib.get_close_matches(normalized, TASKS, n=3, cutoff=0.5)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ValueError(f"unknown MetaWorld task {name!r}{hint} (see dvac.bench.envs.TASKS)")


def evaluation_seeds(num_episodes: int, offset: int = 0) -> list[int]:
    """Layout seeds for evaluation: ``EVAL_SEED_BASE + offset + i`` for ``i < num_episodes``."""
    if isinstance(num_episodes, bool) or not isinstance(num_episodes, (int, np.integer)):
        raise ValueError(f"num_episodes must be an int, got {num_episodes!r}")
    if num_episodes < 0:
        raise ValueError(f"num_episodes must be >= 0, got {num_episodes}")
    if isinstance(offset, bool) or not isinstance(offset, (int, np.integer)) or offset < 0:
        raise ValueError(f"offset must be an int >= 0, got {offset!r}")
    return [EVAL_SEED_BASE + int(offset) + i for i in range(int(num_episodes))]


@dataclass(frozen=True)
class EnvConfig:
    """One benchmark environment: a task under a test condition."""

    task: str
    """MetaWorld v3 task; normalised by :func:`resolve_task` (the ``-v3`` suffix is optional)."""
    condition: str = "clean"
    """One of :data:`CONDITIONS`."""
    max_episode_steps: int = 300
    """Truncation limit, <= 500 (MetaWorld's own limit). Measured with the scripted experts
    (100 layouts each): at 300 steps every benchmark task keeps its 500-step success rate
    within 1 point clean and within 5 points under DART noise 0.1 (peg-insert-side: 0.87 vs
    0.88 clean, 0.81 vs 0.86 noisy; its slowest successes take 350-400 steps)."""
    perturbation_magnitude: float = 0.05
    """``perturbed`` only: horizontal displacement in metres (> 0, at most 0.2)."""
    perturbation_step_range: tuple[int, int] = (5, 15)
    """``perturbed`` only: the displacement is scheduled at a step drawn uniformly from this
    inclusive range (0-based step index): during the approach, before the scripted experts
    start closing on their objects (after 14-40 steps). Later displacements leave even the
    closed-loop expert unable to recover, because it is already closing its fingers on thin
    air: with (15, 30) its success falls to 0.50 on pick-place, 0.26 on assembly and 0.64 on
    hammer, against >= 0.96 with (5, 15) on every benchmark task except peg-insert-side
    (0.86, its clean rate)."""
    actuation_noise_std: float = 0.1
    """``actuation_noise`` only: std of the Gaussian noise added to each action entry (the
    experts keep >= 0.96 success on the benchmark tasks; 0.3 drops assembly to 0.60)."""
    obs_noise_std: float = 0.005
    """``obs_noise`` only: std of the Gaussian noise added to each observation entry (metres
    for positions). At 0.005 the experts keep >= 0.90 success on the benchmark tasks except
    peg-insert-side, whose high-gain insertion fails even at 0.001 (0.20); at 0.01 push and
    assembly fail too (0.02, 0.16)."""
    terminate_on_success: bool = True
    """End the episode (``terminated=True``) at the first successful step."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "task", resolve_task(self.task))
        if self.condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {self.condition!r}")
        require_int("max_episode_steps", self.max_episode_steps, low=1, high=MAX_PATH_LENGTH)
        require_float("perturbation_magnitude", self.perturbation_magnitude, low=0.0, high=0.2)
        if not self.perturbation_magnitude > 0:
            raise ValueError(
                f"perturbation_magnitude must be > 0, got {self.perturbation_magnitude!r}"
            )
        window = tuple(self.perturbation_step_range)
        if len(window) != 2:
            raise ValueError(
                f"perturbation_step_range must be (first, last), got {self.perturbation_step_range!r}"
            )
        first, last = window
        require_int("perturbation_step_range[0]", first, low=0)
        require_int("perturbation_step_range[1]", last, low=0)
        # The window must fit in the episode only where it is used (a clean run may be short).
        if first > last or (self.condition == "perturbed" and last >= self.max_episode_steps):
            raise ValueError(
                "perturbation_step_range must satisfy 0 <= first <= last < max_episode_steps "
                f"({self.max_episode_steps}), got {self.perturbation_step_range!r}"
            )
        object.__setattr__(self, "perturbation_step_range", (int(first), int(last)))
        require_float("actuation_noise_std", self.actuation_noise_std, low=0.0)
        require_float("obs_noise_std", self.obs_noise_std, low=0.0)
        if not isinstance(self.terminate_on_success, bool):
            raise ValueError(
                f"terminate_on_success must be a bool, got {self.terminate_on_success!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly copy of the fields."""
        fields = dataclasses.asdict(self)
        fields["perturbation_step_range"] = list(self.perturbation_step_range)
        return fields


@dataclass(frozen=True)
class PerturbationRecord:
    """What the ``perturbed`` condition moved, and when."""

    step: int
    """0-based index of the step at whose start the displacement was applied."""
    scheduled_step: int
    """The step drawn from the window (``step`` is later when the gripper was touching)."""
    kind: str
    """``"free_object"``, ``"fixture"`` or ``"goal"`` (see :func:`perturbation_target`)."""
    body: str
    """Name of the displaced body (``"goal"`` for goal-only perturbations)."""
    displacement: tuple[float, float, float]
    """World-frame displacement in metres (z is always 0)."""
    goal_displaced: bool
    """Whether the goal moved by the same displacement."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class EpisodeSummary:
    """Per-episode record kept by :class:`MetaWorldEnv` (also ``info["episode_summary"]``)."""

    task: str
    condition: str
    seed: int | None
    """Layout seed passed to ``reset`` (None when the layout continued the previous stream)."""
    length: int
    """Number of steps taken."""
    success: bool
    """Whether any step succeeded."""
    first_success_step: int | None
    """0-based index of the first successful step."""
    terminated: bool
    truncated: bool
    perturbation: PerturbationRecord | None
    operating_raw: np.ndarray
    """``(length,)`` bool, raw per-step phase labels."""
    operating: np.ndarray
    """``(length,)`` bool, smoothed labels (:func:`dvac.bench.phases.smooth_phase_labels`)."""


@dataclass(frozen=True)
class PerturbationTarget:
    """What the ``perturbed`` condition displaces in one task (see :func:`perturbation_target`)."""

    kind: str
    """``"free_object"`` (moved by its free joint's qpos), ``"fixture"`` (moved by
    ``model.body_pos`` together with the goal) or ``"goal"`` (only the goal moves)."""
    body_id: int
    """Id of the body with the free joint, or of the fixture's root body; -1 for ``"goal"``."""
    body_name: str
    geom_mask: np.ndarray
    """``(ngeom,)`` bool, the geoms that move (empty selection for ``"goal"``)."""
    qpos_address: int
    """First qpos entry of the free joint (x, y, z, quaternion); -1 unless ``"free_object"``."""
    dof_address: int
    """First qvel entry of the free joint (6 dofs); -1 unless ``"free_object"``."""


def perturbation_target(task: str, metaworld_env) -> PerturbationTarget:
    """Find what the ``perturbed`` condition displaces in a (reset) MetaWorld environment.

    The task's object is the non-robot, non-static body nearest to the first object position of
    MetaWorld's observation (``_get_pos_objects()[:3]``, i.e. ``obs[4:7]``): geom, site and body
    positions are all candidates. If a body with a free joint lies on that body's chain to the
    world it is a free object; otherwise its top-level ancestor is the fixture that holds it.
    Tasks in :data:`GOAL_PERTURBATION_TASKS` move their goal instead.
    """
    task = resolve_task(task)
    model, data = metaworld_env.model, metaworld_env.data
    if task in GOAL_PERTURBATION_TASKS:
        return PerturbationTarget("goal", -1, "goal", np.zeros(model.ngeom, dtype=bool), -1, -1)

    body_role, body_free_owner = classify_bodies(model)
    is_object = body_role >= ROLE_FREE_OBJECT  # free or constrained object bodies
    object_position = np.asarray(metaworld_env._get_pos_objects(), dtype=np.float64)[:3]
    candidates = [
        (data.xpos, np.arange(model.nbody)),
        (data.geom_xpos, np.asarray(model.geom_bodyid)),
        (data.site_xpos, np.asarray(model.site_bodyid)),
    ]
    best_body, best_distance = -1, math.inf
    for positions, owner_body in candidates:
        if len(owner_body) == 0:
            continue
        distances = np.linalg.norm(positions - object_position, axis=1)
        distances[~is_object[owner_body]] = math.inf
        index = int(np.argmin(distances))
        if distances[index] < best_distance:
            best_body, best_distance = int(owner_body[index]), float(distances[index])
    if best_body < 0:
        raise ValueError(f"task {task!r} has no object body to perturb")

    import mujoco

    if body_role[best_body] == ROLE_FREE_OBJECT:
        owner = int(body_free_owner[best_body])
        joint = next(
            model.body_jntadr[owner] + k
            for k in range(model.body_jntnum[owner])
            if model.jnt_type[model.body_jntadr[owner] + k] == mujoco.mjtJoint.mjJNT_FREE
        )
        moving_bodies = body_free_owner == owner
        kind, body, qpos_address, dof_address = (
            "free_object",
            owner,
            int(model.jnt_qposadr[joint]),
            int(model.jnt_dofadr[joint]),
        )
    else:
        body = int(model.body_rootid[best_body])
        moving_bodies = np.asarray(model.body_rootid) == body
        kind, qpos_address, dof_address = "fixture", -1, -1
    geom_mask = moving_bodies[np.asarray(model.geom_bodyid)]
    return PerturbationTarget(
        kind, body, model.body(body).name, geom_mask, qpos_address, dof_address
    )


class MetaWorldEnv(gymnasium.Env):
    """A MetaWorld v3 task as a Gymnasium environment (see the module docstring).

    Observations: ``(39,)`` float64. Actions: ``(4,)`` in [-1, 1] (xyz end-effector delta and
    gripper effort); out-of-range actions are clipped.

    Args:
        config: the task and condition.
        seed: layout seed used by the first ``reset()`` that is called without a seed.
    """

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig, seed: int) -> None:
        if not isinstance(config, EnvConfig):
            raise ValueError(f"config must be an EnvConfig, got {type(config).__name__}")
        require_int("seed", seed, low=0)
        self.config = config
        self._initial_seed: int | None = int(seed)
        self._mw = _make_metaworld_env(config.task)
        model = self._mw.model
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, shape=(OBSERVATION_DIM,), dtype=np.float64
        )
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self.labeler = PhaseLabeler(model)
        _observe_substeps(self._mw, self.labeler)
        # reset() restores these: the fixture perturbation edits the model, and not every task's
        # reset_model() rewrites the positions it moved.
        self._initial_body_pos = model.body_pos.copy()
        self._initial_site_pos = model.site_pos.copy()
        self._condition_rng: np.random.Generator | None = None
        self._episode_seed: int | None = None
        self._elapsed_steps = 0
        self._needs_reset = True
        self._ended_by = "not started"
        self._raw_labels: list[bool] = []
        self._first_success_step: int | None = None
        self._terminated = False
        self._truncated = False
        self._perturbation: PerturbationRecord | None = None
        self._perturbation_due: int | None = None
        self._target: PerturbationTarget | None = None

    # -- Gymnasium API -------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``seed`` sets the layout (None: the next layout of the stream)."""
        if seed is None and self._initial_seed is not None:
            seed = self._initial_seed
        self._initial_seed = None
        super().reset(seed=seed)
        if seed is not None:
            require_int("seed", seed, low=0)
            seed = int(seed)
            # MetaWorld ignores reset(seed=...): its layout RNG is seeded only by env.seed().
            self._mw.seed(seed)
            self._condition_rng = np.random.default_rng(
                np.random.SeedSequence([seed, _CONDITION_STREAM])
            )
        self._episode_seed = seed
        model = self._mw.model
        model.body_pos[:] = self._initial_body_pos
        model.site_pos[:] = self._initial_site_pos
        clean_obs, mw_info = self._mw.reset()
        self.labeler.reset(self._mw.data)

        self._elapsed_steps = 0
        self._needs_reset = False
        self._raw_labels = []
        self._first_success_step = None
        self._terminated = self._truncated = False
        self._perturbation = None
        self._perturbation_due = None
        self._target = None
        if self.config.condition == "perturbed":
            first, last = self.config.perturbation_step_range
            self._perturbation_due = int(self._rng.integers(first, last + 1))
            self._target = perturbation_target(self.config.task, self._mw)

        info = dict(mw_info)
        info.update(
            seed=seed,
            observation_clean=np.array(clean_obs, dtype=np.float64),
            perturbed=False,
            perturbation=None,
        )
        return self._observe(clean_obs), info

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            raise RuntimeError(
                f"the episode has {self._ended_by}; call reset() before step() "
                "(MetaWorld itself raises once its 500-step limit is passed)"
            )
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        step_index = self._elapsed_steps

        perturbed_now = False
        if self._perturbation_due is not None and step_index >= self._perturbation_due:
            record = self._try_perturb(step_index)
            if record is not None:
                self._perturbation, self._perturbation_due, perturbed_now = record, None, True

        if self.config.condition == "actuation_noise":
            action = action + self._rng.normal(0.0, self.config.actuation_noise_std, ACTION_DIM)
        executed = np.clip(action, -1.0, 1.0).astype(np.float32)
        clean_obs, reward, _, _, mw_info = self._mw.step(executed)
        self._elapsed_steps += 1

        success = bool(mw_info.get("success", False))
        phase = self.labeler.label(self._mw.data, self._mw._get_pos_objects())
        self._raw_labels.append(phase.operating)
        if success and self._first_success_step is None:
            self._first_success_step = step_index
        terminated = success and self.config.terminate_on_success
        truncated = not terminated and self._elapsed_steps >= self.config.max_episode_steps

        info = {key: _to_builtin(value) for key, value in mw_info.items()}
        info.update(
            success=success,
            operating_raw=phase.operating,
            perturbed=perturbed_now,
            perturbation=self._perturbation.to_dict() if perturbed_now else None,
            executed_action=executed,
            observation_clean=np.array(clean_obs, dtype=np.float64),
            step=step_index,
        )
        if terminated or truncated:
            self._needs_reset = True
            self._terminated, self._truncated = terminated, truncated
            self._ended_by = (
                "terminated (success)"
                if terminated
                else f"been truncated at max_episode_steps={self.config.max_episode_steps}"
            )
            info["episode_summary"] = self.episode_summary()
        return self._observe(clean_obs), float(reward), terminated, truncated, info

    def close(self) -> None:
        self._mw.close()

    # -- episode records -----------------------------------------------------------------------

    @property
    def metaworld_env(self):
        """The wrapped MetaWorld environment (its ``model`` and ``data`` are MuJoCo's)."""
        return self._mw

    @property
    def elapsed_steps(self) -> int:
        return self._elapsed_steps

    @property
    def episode_seed(self) -> int | None:
        return self._episode_seed

    @property
    def perturbation(self) -> PerturbationRecord | None:
        """The displacement applied in the current episode, if any yet."""
        return self._perturbation

    def episode_summary(self) -> EpisodeSummary:
        """Record of the current (or just finished) episode."""
        raw = np.asarray(self._raw_labels, dtype=bool)
        return EpisodeSummary(
            task=self.config.task,
            condition=self.config.condition,
            seed=self._episode_seed,
            length=self._elapsed_steps,
            success=self._first_success_step is not None,
            first_success_step=self._first_success_step,
            terminated=self._terminated,
            truncated=self._truncated,
            perturbation=self._perturbation,
            operating_raw=raw,
            operating=smooth_phase_labels(raw),
        )

    # -- conditions ----------------------------------------------------------------------------

    @property
    def _rng(self) -> np.random.Generator:
        if self._condition_rng is None:  # pragma: no cover - reset() always seeds it first
            raise RuntimeError("call reset(seed=...) first")
        return self._condition_rng

    def _observe(self, clean_obs: np.ndarray) -> np.ndarray:
        obs = np.array(clean_obs, dtype=np.float64)
        if self.config.condition == "obs_noise":
            obs = obs + self._rng.normal(0.0, self.config.obs_noise_std, obs.shape)
        return obs

    def _try_perturb(self, step_index: int) -> PerturbationRecord | None:
        """Displace the target now if that is physically clean; None defers to the next step."""
        target = self._target
        assert target is not None and self._perturbation_due is not None
        if target.kind != "goal" and self.labeler.gripper_touches(self._mw.data, target.geom_mask):
            return None  # never teleport an object out of (or into) the fingers
        # Evenly spaced directions from a random offset, tried in random order: a uniformly
        # random direction among those that keep the scene valid.
        offset = float(self._rng.uniform(0.0, 2.0 * math.pi))
        magnitude = self.config.perturbation_magnitude
        for k in self._rng.permutation(_NUM_PERTURBATION_DIRECTIONS):
            angle = offset + 2.0 * math.pi * int(k) / _NUM_PERTURBATION_DIRECTIONS
            delta = np.array([magnitude * math.cos(angle), magnitude * math.sin(angle), 0.0])
            if not self._stays_in_bounds(target, delta):
                continue
            undo = self._displace(target, delta)
            if target.kind != "goal" and self._penetrates(target):
                undo()
                continue
            return PerturbationRecord(
                step=step_index,
                scheduled_step=self._perturbation_due,
                kind=target.kind,
                body=target.body_name,
                displacement=(float(delta[0]), float(delta[1]), 0.0),
                goal_displaced=target.kind in ("fixture", "goal"),
            )
        return None

    def _stays_in_bounds(self, target: PerturbationTarget, delta: np.ndarray) -> bool:
        """Whether the displaced scene stays observable and reachable.

        A moved goal must stay inside MetaWorld's ``goal_space`` (the observation clips the goal
        to it, so a goal outside would be invisible: reach's goal space is only 20 x 10 cm);
        a moved object must stay inside the hand's reach (``mocap_low``/``mocap_high``).
        """
        mw = self._mw
        if target.kind in ("fixture", "goal") and mw.goal_space is not None:
            goal = np.asarray(mw._target_pos, dtype=np.float64)
            low, high = mw.goal_space.low, mw.goal_space.high
            inside_before = np.all(goal >= low - 1e-9) and np.all(goal <= high + 1e-9)
            moved = goal + delta
            inside_after = np.all(moved >= low - 1e-9) and np.all(moved <= high + 1e-9)
            if inside_before and not inside_after:
                return False
        if target.kind in ("fixture", "free_object"):
            position = np.asarray(mw._get_pos_objects(), dtype=np.float64)[:2] + delta[:2]
            if np.any(position < mw.mocap_low[:2]) or np.any(position > mw.mocap_high[:2]):
                return False
        return True

    def _displace(self, target: PerturbationTarget, delta: np.ndarray):
        """Move the target by ``delta`` (3,) and return a function that undoes it."""
        import mujoco

        mw, model, data = self._mw, self._mw.model, self._mw.data
        if target.kind == "free_object":
            qpos, qvel = data.qpos.copy(), data.qvel.copy()
            new_qpos, new_qvel = qpos.copy(), qvel.copy()
            new_qpos[target.qpos_address : target.qpos_address + 2] += delta[:2]
            new_qvel[target.dof_address : target.dof_address + 6] = 0.0
            mw.set_state(new_qpos, new_qvel)  # runs mj_forward
            return lambda: mw.set_state(qpos, qvel)

        # Fixture or goal: the goal moves with the fixture (it is defined in its frame).
        saved = (
            model.body_pos.copy(),
            model.site_pos.copy(),
            np.array(mw._target_pos, dtype=np.float64),
            None if mw.obj_init_pos is None else np.array(mw.obj_init_pos, dtype=np.float64),
        )
        if target.kind == "fixture":
            model.body_pos[target.body_id] += delta
            if mw.obj_init_pos is not None:
                mw.obj_init_pos = np.asarray(mw.obj_init_pos, dtype=np.float64) + delta
        mw._target_pos = np.asarray(mw._target_pos, dtype=np.float64) + delta
        goal_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
        if goal_site >= 0 and model.site_bodyid[goal_site] == 0:
            model.site_pos[goal_site] += delta  # a world-frame goal marker
        mujoco.mj_forward(model, data)

        def undo() -> None:
            model.body_pos[:], model.site_pos[:] = saved[0], saved[1]
            mw._target_pos = saved[2]
            if saved[3] is not None:
                mw.obj_init_pos = saved[3]
            mujoco.mj_forward(model, data)

        return undo

    def _penetrates(self, target: PerturbationTarget) -> bool:
        """Whether the moved geoms penetrate the robot or another object (not the table)."""
        data = self._mw.data
        if data.ncon == 0:
            return False
        pairs = np.asarray(data.contact.geom[: data.ncon], dtype=np.int64).reshape(-1, 2)
        depth = np.asarray(data.contact.dist[: data.ncon])
        moved = target.geom_mask[pairs]
        crossing = moved[:, 0] ^ moved[:, 1]
        other = np.where(moved[:, 0], pairs[:, 1], pairs[:, 0])
        roles = self.labeler.geom_role[other]
        bad = crossing & (roles != ROLE_STATIC) & (depth < -_PENETRATION_TOLERANCE)
        return bool(np.any(bad))


def make_env(config: EnvConfig, seed: int) -> MetaWorldEnv:
    """A Gymnasium environment for ``config`` whose first ``reset()`` uses layout ``seed``."""
    return MetaWorldEnv(config, seed)


class EnvBatch:
    """B independent environments stepped together, for an evaluation loop (no auto-reset).

    ``reset(seeds)`` starts one episode per environment; ``step(actions)`` steps only the
    environments whose episode is still running (``active``) and returns, for the others, their
    last observation, zero reward and an empty info. ``summaries[i]`` holds environment i's
    :class:`EpisodeSummary` once its episode has ended.
    """

    def __init__(self, config: EnvConfig, num_envs: int) -> None:
        require_int("num_envs", num_envs, low=1)
        self.config = config
        self.envs = [make_env(config, seed=0) for _ in range(int(num_envs))]
        self._active = np.zeros(len(self.envs), dtype=bool)
        self._last_obs = np.zeros((len(self.envs), OBSERVATION_DIM))
        self.summaries: list[EpisodeSummary | None] = [None] * len(self.envs)

    @property
    def num_envs(self) -> int:
        return len(self.envs)

    @property
    def active(self) -> np.ndarray:
        """``(B,)`` bool: environments whose episode is still running."""
        return self._active.copy()

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        """Start an episode in every environment with the given layout seeds; ``(B, 39)``."""
        if len(seeds) != self.num_envs:
            raise ValueError(f"seeds must have {self.num_envs} entries, got {len(seeds)}")
        for i, (env, seed) in enumerate(zip(self.envs, seeds, strict=True)):
            self._last_obs[i], _ = env.reset(seed=int(seed))
        self._active[:] = True
        self.summaries = [None] * self.num_envs
        return self._last_obs.copy()

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Step the active environments with ``actions`` (B, 4); rows of ended ones are ignored.

        Returns:
            ``(obs (B, 39), reward (B,), terminated (B,), truncated (B,), infos)``.
        """
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, {ACTION_DIM}), got {actions.shape}"
            )
        if not self._active.any():
            raise RuntimeError("every episode has ended; call reset(seeds) first")
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(self._active):
            obs, rewards[i], terminated[i], truncated[i], infos[i] = self.envs[i].step(actions[i])
            self._last_obs[i] = obs
            if terminated[i] or truncated[i]:
                self._active[i] = False
                self.summaries[i] = infos[i]["episode_summary"]
        return self._last_obs.copy(), rewards, terminated, truncated, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()


class ExpertPolicy:
    """MetaWorld's scripted expert for one task, as a function ``obs -> action``.

    Accepts ``(39,)`` or ``(B, 39)`` observations and returns ``(4,)`` or ``(B, 4)`` float32
    actions clipped to [-1, 1] (MetaWorld clips them the same way when it executes them, so the
    clipping changes no behaviour; it keeps demonstration labels inside the action space).
    Every call passes a copy of the observation (some experts, e.g. door's, write into it) and
    silences the experts' "Constant(s) may be too high" warnings.
    """

    def __init__(self, task: str) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        self.task = resolve_task(task)
        self._policy = ENV_POLICY_MAP[self.task]()

    def __call__(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1:] != (OBSERVATION_DIM,) or obs.ndim not in (1, 2):
            raise ValueError(f"obs must have shape (39,) or (B, 39), got {obs.shape}")
        batch = obs.reshape(-1, OBSERVATION_DIM)
        actions = np.empty((batch.shape[0], ACTION_DIM), dtype=np.float32)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for i, row in enumerate(batch):
                actions[i] = self._policy.get_action(row.copy())
        actions = np.clip(actions, -1.0, 1.0)
        return actions[0] if obs.ndim == 1 else actions


def expert_policy(task: str) -> ExpertPolicy:
    """The scripted expert of ``task`` (see :class:`ExpertPolicy`)."""
    return ExpertPolicy(task)


def _make_metaworld_env(task: str):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"]()
    # The goal-observable classes freeze the layout drawn at construction; unfreeze it and draw
    # layouts from the env's own seeded RNG (env.seed) instead of NumPy's global one.
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    return env


def _observe_substeps(mw, labeler: PhaseLabeler) -> None:
    """Make ``mw`` step its physics one MuJoCo step at a time and show each to ``labeler``.

    Replaces (on this instance only) gymnasium's ``MujocoEnv._step_mujoco_simulation``, which
    runs ``mj_step(model, data, nstep=n_frames)``: n single steps are the same computation, so
    the trajectory is unchanged (tested bit for bit); the labeler sees every substep's contacts.
    """
    import mujoco

    model, data = mw.model, mw.data

    def step_mujoco_simulation(ctrl, n_frames) -> None:
        data.ctrl[:] = ctrl
        for _ in range(int(n_frames)):
            mujoco.mj_step(model, data)
            labeler.observe_substep(data)
        # As gymnasium does: force-related quantities are not computed otherwise.
        mujoco.mj_rnePostConstraint(model, data)

    mw._step_mujoco_simulation = step_mujoco_simulation


def _to_builtin(value):
    if isinstance(value, np.generic):
        return value.item()
    return value
