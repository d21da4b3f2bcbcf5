"""The Gymnasium wrapper of one MetaWorld v3 task (:class:`MetaWorldEnv`, :func:`make_env`).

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

Conditions (:data:`dvac.bench.envs.CONDITIONS`), each driven by its own RNG seeded from the layout
seed, so the layout of seed s is the same under every condition:

* ``"clean"``: nothing added.
* ``"perturbed"``: ``perturbation_count`` horizontal displacements of the task's object per
  episode (one by default), on a schedule drawn from the layout seed when the episode starts
  (:attr:`MetaWorldEnv.perturbation_schedule`; see :mod:`dvac.bench.envs.perturbations`). Each is
  applied at the start of a step, before that step's action is simulated, so the step's
  observation already shows it (a chunk planned at step s sees a displacement of step s - 1 or
  earlier); ``info["perturbed"]`` is True on that step and ``info["perturbation"]`` describes it.
  The summary's ``perturbations`` lists every displacement applied, ``perturbation`` the first
  (None when none could be applied all episode).
* ``"actuation_noise"``: i.i.d. Gaussian noise (``actuation_noise_std``) is added to every
  commanded action, and the result is clipped to the action space before it is executed.
* ``"obs_noise"``: i.i.d. Gaussian noise (``obs_noise_std``) is added to every returned
  observation (all 39 entries); success and phase labels use the true state.

Every step's ``info`` carries ``success`` (bool), ``operating_raw`` (bool, the raw phase label
of :class:`dvac.bench.phases.PhaseLabeler`), ``perturbed`` (bool), ``perturbation`` (dict or
None), ``executed_action`` (4,), ``observation_clean`` (39,), ``step`` (0-based index of the
step) and MetaWorld's own metrics; the last step of an episode also carries
``episode_summary`` (:class:`EpisodeSummary`, with the smoothed phase labels).

Length (~410 lines): the Gymnasium API, seeding, conditions, phase labels and snapshots of one env; the
displacement logic lives in perturbations.py and the snapshot state in snapshot.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np

from dvac._validate import require_int
from dvac.bench.envs.config import ACTION_DIM, OBSERVATION_DIM, EnvConfig
from dvac.bench.envs.perturbations import (
    NUM_PERTURBATION_DIRECTIONS,
    PerturbationRecord,
    PerturbationTarget,
    ScheduledPerturbation,
    draw_schedule,
    perturbation_target,
    try_perturbation,
)
from dvac.bench.envs.snapshot import EnvSnapshot, capture, restore
from dvac.bench.phases import PhaseLabeler, smooth_phase_labels

__all__ = ["EpisodeSummary", "MetaWorldEnv", "make_env"]

_CONDITION_STREAM = 0xD7AC  # mixed into the layout seed for the condition's own RNG
# Last word of a reseeded condition RNG's key (NumPy pads keys with zeros: a key ending in 0 could equal the
# episode's own [seed, _CONDITION_STREAM]).
_RESEEDED_STREAM = 0x5EED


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
    """The first displacement applied (None: none)."""
    operating_raw: np.ndarray
    """``(length,)`` bool, raw per-step phase labels."""
    operating: np.ndarray
    """``(length,)`` bool, smoothed labels (:func:`dvac.bench.phases.smooth_phase_labels`)."""
    perturbations: tuple[PerturbationRecord, ...] = ()
    """Every displacement applied, in step order."""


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
        self._perturbations: list[PerturbationRecord] = []
        self._schedule: tuple[ScheduledPerturbation, ...] = ()
        self._next_event = 0  # index into _schedule of the next displacement to apply
        self._failed_searches = 0  # direction searches of that event that found no valid one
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
        self._perturbations = []
        self._schedule = ()
        self._next_event = self._failed_searches = 0
        self._target = None
        if self.config.condition == "perturbed":
            self._schedule = draw_schedule(
                self._rng, self.config.perturbation_count, self.config.perturbation_step_range
            )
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
        if self._perturbation_is_due(step_index):
            record = self._try_perturb(step_index)
            if record is not None:
                perturbed_now = True
                self._perturbations.append(record)
                self._next_event += 1
                self._failed_searches = 0
                if self._perturbation is None:
                    self._perturbation = record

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
            perturbation=self._perturbations[-1].to_dict() if perturbed_now else None,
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

    def get_state(self) -> EnvSnapshot:
        """Snapshot the episode between two steps (physics, MetaWorld's and this wrapper's state).

        ``set_state`` of it, on this env or on another env of the same task and condition, continues
        the episode bit-identically (:mod:`dvac.bench.envs.snapshot`).
        """
        return capture(self)

    def set_state(self, state: EnvSnapshot) -> None:
        """Restore a :meth:`get_state` snapshot (the snapshot stays usable for further restores)."""
        restore(self, state)

    def reseed_condition(self, *key: int) -> None:
        """Replace the condition's RNG (actuation and observation noise, re-drawn perturbation directions) by a
        fresh stream of (layout seed, ``key``): a look-ahead restored from a snapshot then draws its own noise,
        not the episode's. The perturbation schedule, drawn at reset, is left as it is."""
        if self._episode_seed is None:
            raise RuntimeError("reseed_condition needs an episode started with reset(seed=...)")
        words = [require_int("key", k, low=0) for k in key]
        self._condition_rng = np.random.default_rng(
            np.random.SeedSequence([self._episode_seed, _CONDITION_STREAM, *words, _RESEEDED_STREAM])
        )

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
        """The first displacement applied in the current episode, if any yet."""
        return self._perturbation

    @property
    def perturbations(self) -> tuple[PerturbationRecord, ...]:
        """Every displacement applied in the current episode so far, in step order."""
        return tuple(self._perturbations)

    @property
    def perturbation_schedule(self) -> tuple[ScheduledPerturbation, ...]:
        """The displacements the current episode schedules (drawn at reset from the seed alone)."""
        return self._schedule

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
            perturbations=tuple(self._perturbations),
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

    def _perturbation_is_due(self, step_index: int) -> bool:
        """Whether the next scheduled displacement should be tried at this step."""
        if self._next_event >= len(self._schedule):
            return False
        if step_index < self._schedule[self._next_event].step:
            return False
        if self.config.perturbation_while_operating:
            return bool(self._raw_labels) and bool(self._raw_labels[-1])
        return True

    def _try_perturb(self, step_index: int) -> PerturbationRecord | None:
        """Displace the target now if that is physically clean; None defers to the next step.

        The event's scheduled directions are searched first; once a search found no valid
        direction, each later step searches a fresh order drawn from the condition's RNG.
        """
        assert self._target is not None
        event = self._schedule[self._next_event]
        touching = self._target.kind != "goal" and self.labeler.gripper_touches(
            self._mw.data, self._target.geom_mask
        )
        record = try_perturbation(
            self._mw,
            self.labeler,
            self._target,
            self._rng,
            magnitude=self.config.perturbation_magnitude,
            step=step_index,
            scheduled_step=event.step,
            direction=(event.offset, event.order) if self._failed_searches == 0 else None,
            index=event.index,
            rank_offset=NUM_PERTURBATION_DIRECTIONS * self._failed_searches,
        )
        if record is None and not touching:
            self._failed_searches += 1
        return record


def make_env(config: EnvConfig, seed: int) -> MetaWorldEnv:
    """A Gymnasium environment for ``config`` whose first ``reset()`` uses layout ``seed``."""
    return MetaWorldEnv(config, seed)


_COMPILED_MODELS: dict[str, Any] = {}
"""XML path -> its MuJoCo model compiled once in this process (compiling is ~0.19 s of an env's ~0.20 s)."""
_CACHED_CLASSES: dict[type, type] = {}


def _compiled_model_copy(path: str) -> Any:
    """A private copy of the model compiled from ``path``: compiled on first use, then copied (``mj_copyModel``,
    every field), so each env owns its model (MetaWorld edits its own, e.g. site positions) and its physics
    is exactly a fresh compile's."""
    import copy

    import mujoco

    model = _COMPILED_MODELS.get(path)
    if model is None:
        model = _COMPILED_MODELS[path] = mujoco.MjModel.from_xml_path(path)
    return copy.deepcopy(model)


def _initialize_from_cache(self: Any) -> tuple[Any, Any]:
    """gymnasium's ``MujocoEnv._initialize_simulation`` (model from the XML, the offscreen buffer grown to the
    render size, fresh data) with the compiled model copied instead of compiled again."""
    import mujoco

    model = _compiled_model_copy(self.fullpath)
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
    return model, mujoco.MjData(model)


def _with_model_cache(goal_cls: type) -> type:
    """MetaWorld's goal-observable class ``goal_cls`` built on its task class with the model copied from a
    once-compiled one (:func:`_initialize_from_cache`); ``goal_cls`` itself when it is not laid out as
    expected (one base, its own ``__init__`` only), so an unknown MetaWorld falls back to compiling.

    The override sits *below* the goal-observable class: its ``__init__`` calls ``super(type(env),
    env).__init__()``, which a subclass of it would turn into endless recursion."""
    cached = _CACHED_CLASSES.get(goal_cls)
    if cached is None:
        own = {k for k in vars(goal_cls) if k not in ("__module__", "__doc__", "__dict__", "__weakref__", "__parameters__")}
        if len(goal_cls.__bases__) != 1 or own != {"__init__"}:
            cached = goal_cls
        else:
            (task_cls,) = goal_cls.__bases__
            base = type(task_cls.__name__, (task_cls,), {"_initialize_simulation": _initialize_from_cache})
            cached = type(goal_cls.__name__, (base,), {"__init__": vars(goal_cls)["__init__"]})
        _CACHED_CLASSES[goal_cls] = cached
    return cached


def _make_metaworld_env(task: str):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    env = _with_model_cache(ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"])()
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
