"""Simulator snapshots of a :class:`~dvac.bench.envs.MetaWorldEnv`: everything a restored env needs to
continue bit-identically (used by the hindsight oracle's look-ahead, :class:`dvac.execution.oracle.HindsightOracle`, through :mod:`dvac.bench.hindsight`).

A snapshot holds

* MuJoCo's full integration state (``mj_getState(..., mjSTATE_INTEGRATION)``: time, qpos, qvel, act,
  the solver's warm start, ctrl, applied forces, mocap poses, equality flags, user data), plus the
  model fields that the episode edits (``body_pos`` and ``site_pos``: the perturbation moves fixtures
  and goals, MetaWorld rewrites its goal sites every step);
* MetaWorld's own episode attributes (``curr_path_length``, the frame-stacked ``_prev_obs``, the
  layout ``_target_pos`` / ``obj_init_pos``, reward bookkeeping such as ``pickCompleted``, its RNG):
  every attribute of plain data type is copied, so a task's private bookkeeping is never missed
  (attributes that are live views of MuJoCo's arrays, such as pick-place's ``init_left_pad``, are
  kept as views: restored as the same view of the target env's arrays, so they follow the physics);
* the wrapper's episode state (step counter, success and termination flags, the raw phase labels,
  the perturbation schedule and record, the condition RNG) and the phase labeller's state.

Restoring writes the state back and recomputes MuJoCo's positions and contacts (``mj_forward``, then
the state once more, since ``mj_forward`` rewrites the solver's warm start), so what is read before the
next step (contacts, body positions) is that of the snapshot; solver outputs (``qacc``, ``efc_force``)
may differ in the last bits until the next step recomputes them from the state. A snapshot may be
restored any number of times, into the env it came from or into another env of the same
:class:`~dvac.bench.envs.EnvConfig` (task, condition, step limit, noise levels).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["EnvSnapshot", "capture", "restore"]

# The wrapper's attributes that are not episode state: every other one is (counters, flags, labels,
# the perturbation schedule and records, the condition RNG), whatever it is called.
_WRAPPER_EXCLUDED = frozenset({
    "config", "_mw", "labeler", "observation_space", "action_space", "_initial_body_pos", "_initial_site_pos",
})
# Types of MetaWorld attributes that are episode data (MuJoCo handles, spaces, renderers are not).
_PLAIN_TYPES = (np.ndarray, np.generic, int, float, bool, str, type(None), np.random.Generator, list, tuple, dict)
_MW_EXCLUDED = frozenset({"model", "data", "mujoco_renderer", "_ezpickle_args", "_ezpickle_kwargs", "fullpath"})


@dataclass(frozen=True)
class EnvSnapshot:
    """The state of one MetaWorldEnv between two control steps (treat as opaque)."""

    config: Any
    """The env's :class:`~dvac.bench.envs.EnvConfig`; only an env of the same config can restore it."""
    physics: np.ndarray
    """MuJoCo's mjSTATE_INTEGRATION vector."""
    body_pos: np.ndarray
    site_pos: np.ndarray
    metaworld: dict[str, Any]
    metaworld_views: dict[str, tuple[str, str, int, tuple[int, ...], tuple[int, ...], str]]
    """MetaWorld attributes that are live views of MuJoCo arrays, located in those arrays."""
    wrapper: dict[str, Any]
    labeler: dict[str, Any]


def _is_mujoco_view(value: Any) -> bool:
    """Whether ``value`` is a NumPy view of MuJoCo's own memory (e.g. ``data.xpos[i]``)."""
    root = value
    while isinstance(root, np.ndarray) and root.base is not None:
        root = root.base
    return root is not value and not isinstance(root, np.ndarray)


def _is_episode_data(key: str, value: Any, excluded: frozenset[str]) -> bool:
    # Live views of MuJoCo's arrays follow the restored physics by themselves; copying one would cut
    # that link (pick-place's init_left_pad is such a view, and its reward reads it).
    return key not in excluded and isinstance(value, _PLAIN_TYPES) and not _is_mujoco_view(value)


def _plain_attributes(obj: Any, excluded: frozenset[str] = frozenset()) -> dict[str, Any]:
    return {k: copy.deepcopy(v) for k, v in vars(obj).items() if _is_episode_data(k, v, excluded)}


def _plain_attributes_names(obj: Any) -> list[str]:
    return [k for k, v in vars(obj).items() if _is_episode_data(k, v, _MW_EXCLUDED)]


_ARRAY_FIELDS: dict[type, list[str]] = {}


def _array_fields(obj: Any) -> list[str]:
    """Names of the NumPy-array attributes of an MjData / MjModel (cached per type)."""
    kind = type(obj)
    if kind not in _ARRAY_FIELDS:
        _ARRAY_FIELDS[kind] = [k for k in dir(obj) if not k.startswith("_")
                               and isinstance(getattr(obj, k, None), np.ndarray)]
    return _ARRAY_FIELDS[kind]


def _locate_views(mw: Any) -> dict[str, tuple[str, str, int, tuple[int, ...], tuple[int, ...], str]]:
    """MetaWorld attributes that are views of MuJoCo memory, as (owner, field, byte offset, shape,
    strides, dtype), so that they can be rebuilt as the same view of another env's MuJoCo arrays."""
    located = {}
    for key, value in vars(mw).items():
        if key in _MW_EXCLUDED or not isinstance(value, np.ndarray) or not _is_mujoco_view(value):
            continue
        address = value.__array_interface__["data"][0]
        for owner in ("data", "model"):
            holder = getattr(mw, owner)
            for name in _array_fields(holder):
                array = getattr(holder, name)
                start = array.__array_interface__["data"][0]
                if start <= address < start + array.nbytes:
                    located[key] = (owner, name, address - start, value.shape, value.strides, value.dtype.str)
                    break
            if key in located:
                break
        else:
            raise ValueError(f"cannot snapshot {type(mw).__name__}.{key}: a view of MuJoCo memory outside data/model")
    return located


def _rebuild_view(mw: Any, owner: str, name: str, offset: int, shape: tuple[int, ...],
                  strides: tuple[int, ...], dtype: str) -> np.ndarray:
    array = getattr(getattr(mw, owner), name)
    return np.ndarray(shape, dtype=np.dtype(dtype), buffer=array, offset=offset, strides=strides)


def capture(env: Any) -> EnvSnapshot:
    """Snapshot ``env`` (a MetaWorldEnv) now; nothing in it is shared with the live env."""
    import mujoco

    mw = env.metaworld_env
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    physics = np.empty(mujoco.mj_stateSize(mw.model, spec))
    mujoco.mj_getState(mw.model, mw.data, physics, spec)
    return EnvSnapshot(
        config=env.config,
        physics=physics,
        body_pos=mw.model.body_pos.copy(),
        site_pos=mw.model.site_pos.copy(),
        metaworld=_plain_attributes(mw, _MW_EXCLUDED),
        metaworld_views=_locate_views(mw),
        wrapper={k: copy.deepcopy(v) for k, v in vars(env).items() if k not in _WRAPPER_EXCLUDED},
        labeler=_plain_attributes(env.labeler),
    )


def restore(env: Any, snapshot: EnvSnapshot) -> None:
    """Put ``env`` into the state of ``snapshot`` (which stays usable for further restores)."""
    import mujoco

    if not isinstance(snapshot, EnvSnapshot):
        raise ValueError(f"snapshot must be an EnvSnapshot from get_state(), got {type(snapshot).__name__}")
    if snapshot.config != env.config:
        raise ValueError(f"snapshot is of an env with config {snapshot.config}, but this env runs {env.config} "
                         "(task, condition, step limit and noise levels must all match)")
    mw = env.metaworld_env
    mw.model.body_pos[:] = snapshot.body_pos
    mw.model.site_pos[:] = snapshot.site_pos
    known = set(snapshot.metaworld) | set(snapshot.metaworld_views)
    for key in set(_plain_attributes_names(mw)) - known:
        delattr(mw, key)  # bookkeeping that the task created after the snapshot (e.g. pickCompleted)
    for key, value in snapshot.metaworld.items():
        setattr(mw, key, copy.deepcopy(value))
    for key, where in snapshot.metaworld_views.items():
        setattr(mw, key, _rebuild_view(mw, *where))
    for key, value in snapshot.wrapper.items():
        setattr(env, key, copy.deepcopy(value))
    for key, value in snapshot.labeler.items():
        setattr(env.labeler, key, copy.deepcopy(value))
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    mujoco.mj_setState(mw.model, mw.data, snapshot.physics, spec)
    # Positions and contacts for whatever reads them before the next step; mj_forward also rewrites
    # the solver's warm start (part of the state), so the state is set once more afterwards.
    mujoco.mj_forward(mw.model, mw.data)
    mujoco.mj_setState(mw.model, mw.data, snapshot.physics, spec)
