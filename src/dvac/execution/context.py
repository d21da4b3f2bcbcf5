"""What a strategy family declares it needs, and what its ``build`` gets: :class:`Needs`, :class:`BuildContext`.

A family says, per config, what running it takes beyond a chunk policy (:class:`Needs`: the simulator's
snapshots, a weak checkpoint, a cap on the seeds, extra samples per query); whoever runs it (the benchmark's
``run_unit``, a test, a user) supplies exactly that in a :class:`BuildContext`, and the registry refuses a
context that lacks something declared. So the caller asks *what* a method needs, never *which* method it is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .._validate import require_bool, require_int
from .protocol import ChunkPolicy

__all__ = ["FIXED", "NULL_MODEL", "ORACLE", "DEPLOYABLE", "ROLES", "Needs", "Simulator", "BuildContext"]

FIXED = "fixed"
"""The fixed-horizon reference points: the cost frontier is their envelope."""
NULL_MODEL = "null model"
"""Strategies with no information about when to replan (random lengths): the null curve."""
ORACLE = "oracle"
"""Headroom measurements that use what a robot cannot know (the future, a shadow query each step)."""
DEPLOYABLE = "deployable"
"""Rules a robot can run: the methods the frontier and the null model judge."""
ROLES = (FIXED, NULL_MODEL, ORACLE, DEPLOYABLE)


@dataclass(frozen=True)
class Needs:
    """What running one strategy config takes beyond a chunk policy and the number of environments."""

    simulator: bool = False
    """Snapshots of the live simulator and look-ahead environments (:attr:`BuildContext.simulator`)."""
    weak_policy: bool = False
    """A weaker chunk policy of the same shapes, e.g. an early checkpoint (:attr:`BuildContext.weak_policy`)."""
    max_seeds: int | None = None
    """Evaluate only the first K layout seeds of a unit (an expensive strategy); None: all of them."""
    samples: int = 1
    """Chunks sampled from the policy per query (S > 1: ``predict_chunk(obs, num_samples=S)``, S x NFE)."""

    def __post_init__(self) -> None:
        require_bool("simulator", self.simulator)
        require_bool("weak_policy", self.weak_policy)
        if self.max_seeds is not None:
            require_int("max_seeds", self.max_seeds, low=1)
        require_int("samples", self.samples, low=1)


@dataclass(frozen=True)
class Simulator:
    """The live simulator of a rollout, as a strategy that looks ahead sees it."""

    state_of: Callable[[int], Any]
    """``state_of(env_id) -> snapshot`` of environment env_id's live simulator, now."""
    make_env: Callable[[], Any]
    """Builds one look-ahead env (same task and condition) with ``set_state(snapshot)``,
    ``step(a) -> (obs, reward, terminated, truncated, info)``, ``episode_seed`` and ``elapsed_steps``."""
    noise_for: Callable[[int, int], Any]
    """``noise_for(seed, step) -> (H, A)`` flow noise, the rollout's own."""
    lookahead_policy: ChunkPolicy | None = None
    """The policy of look-ahead queries (None: the strategy's own policy)."""
    task_index: int | None = None
    """Task id passed to a multi-task policy's look-ahead queries (None: single task)."""
    replicate_noise_for: Callable[[int, int, int, int], Any] | None = None
    """``replicate_noise_for(seed, decision_step, replicate, step) -> (H, A)``: fresh flow noise for look-ahead
    replicate r of the decision at decision_step, not the rollout's (the expected-outcome oracle,
    ``oracle-hindsight-e<R>``); None: the simulator offers no replicates."""
    reseed_lookahead: Callable[[Any, int, int], None] | None = None
    """``reseed_lookahead(env, decision_step, replicate)``: give a look-ahead env just restored from a snapshot a
    fresh condition RNG (actuation and observation noise) for that replicate; None: no replicates."""


@dataclass(frozen=True)
class BuildContext:
    """What a family's ``build`` gets besides its config and the policy (only the parts it declared)."""

    num_envs: int
    """B, environments the executor runs."""
    record: bool = True
    """Keep a :class:`~dvac.execution.DecisionRecord` of every query."""
    latency: int = 0
    """d, control steps between an observation and the arrival of its chunk (set on the built executor)."""
    weak_policy: ChunkPolicy | None = None
    """The weak policy, for a strategy whose :class:`Needs` declare ``weak_policy``."""
    simulator: Simulator | None = None
    """The live simulator, for a strategy whose :class:`Needs` declare ``simulator``."""

    def __post_init__(self) -> None:
        require_int("num_envs", self.num_envs, low=1)
        require_bool("record", self.record)
        require_int("latency", self.latency, low=0)
        if self.weak_policy is not None and not hasattr(self.weak_policy, "predict_chunk"):
            raise ValueError(f"weak_policy must be a chunk policy (with predict_chunk), got {type(self.weak_policy).__name__}")
        if self.simulator is not None and not isinstance(self.simulator, Simulator):
            raise ValueError(f"simulator must be a dvac.execution.Simulator, got {type(self.simulator).__name__}")
