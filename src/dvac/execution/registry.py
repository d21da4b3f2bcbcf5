"""The one registry of execution strategies: a method name <-> a strategy family and its frozen config.

Every tool that names a strategy (the CLI's ``--methods``, the benchmark's presets and work units, the
analysis of recorded episodes) goes through :func:`parse_method`, so a name means the same thing
everywhere. A *family* (the :class:`StrategyFamily` contract) parses its names (``fixed-8``,
``dvac-alpha2-L3``) and prints the canonical name back, describes the strategy as JSON (recorded with every
episode), checks it against a chunk size, declares its **role** (:data:`ROLES`: the fixed reference, the
null model, an oracle, or a deployable rule) and what a config **needs** (:class:`Needs`: the simulator, a
weak policy, a cap on the seeds, samples per query), and builds its executor from a :class:`BuildContext`
that carries exactly what it declared.

:data:`FAMILIES` is the whole list of built-in families that run from their name alone; adding a strategy
is its module plus one line there (:data:`ARTIFACT_FAMILIES`: those whose names point at a fitted artifact,
the learned gate). A family from outside the package is added for the life of the process with
:func:`register`, or for a block with :func:`registered`::

    with registered(MyFamily()):      # parse_method("my-thing-3") works in the CLI and the benchmark
        ...

A name is owned by at most one family: :func:`parse_method` asks every family and refuses a name that two
of them claim, so the answer never depends on the order of registration. Names are case-sensitive;
``parse_method(name).name`` is the canonical form results are filed under (``dvac-tau1e-3`` becomes
``dvac-tau0.001``), and a name whose canonical form would not parse back to the same config is refused.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol

from ..rule import DVACConfig
from .adaptive import DVACFamily
from .base import ChunkExecutor, ChunkPolicy
from .bid import BIDFamily
from .context import DEPLOYABLE, FIXED, NULL_MODEL, ORACLE, ROLES, BuildContext, Needs, Simulator
from .disagreement import DisagreeFamily
from .dvac_variants import DVACVariantFamily
from .ensemble import TEFamily
from .fixed import FixedConfig, FixedFamily
from .gate import GATES
from .multi_sample import SpreadFamily
from .naming import format_number
from .oracle import HindsightFamily, ShadowFamily
from .random_length import RandomFamily
from .speed import SpeedFamily

__all__ = [
    "StrategyFamily",
    "MethodSpec",
    "FixedConfig",
    "Needs",
    "BuildContext",
    "Simulator",
    "FIXED",
    "NULL_MODEL",
    "ORACLE",
    "DEPLOYABLE",
    "ROLES",
    "FAMILIES",
    "ARTIFACT_FAMILIES",
    "register",
    "unregister",
    "registered",
    "families",
    "parse_method",
    "kind_role",
    "method_syntaxes",
    "default_methods",
    "format_number",
]


class StrategyFamily(Protocol):
    """One family of execution strategies (fixed horizons, DVAC, ...): the contract :func:`register` checks."""

    kind: str
    """The ``strategy.kind`` recorded with every episode, e.g. ``"fixed"``; unique in the registry. A kind
    starts with ``"oracle"`` exactly when the role is :data:`ORACLE`, so records stay readable without it."""
    role: str
    """One of :data:`ROLES`: how the analysis treats the family's results."""
    syntax: str
    """How its names are written, for help texts and error messages, e.g. ``"'fixed-N' (e.g. fixed-8)"``."""
    examples: tuple[str, ...]
    """Canonical names the family owns (checked at registration: each parses back to itself, by this family only)."""

    def parse(self, name: str) -> Any | None:
        """The family's frozen config for ``name``; None when the name is not of this family (never raise
        for a name of another family); ValueError when it is, with a bad value (naming it)."""

    def name(self, config: Any) -> str:
        """The canonical method name of ``config``."""

    def strategy(self, config: Any, chunk_size: int) -> dict[str, Any]:
        """The JSON description recorded with each episode (``{"kind": ..., parameters}``)."""

    def check(self, config: Any, chunk_size: int) -> None:
        """Raise ValueError when ``config`` cannot run with chunks of ``chunk_size`` actions."""

    def needs(self, config: Any) -> Needs:
        """What running ``config`` takes beyond the policy (the simulator, a weak policy, seeds, samples)."""

    def build(self, config: Any, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        """The executor that runs ``config`` on ``policy``; ``context`` carries what :meth:`needs` declared."""


FAMILIES: tuple[StrategyFamily, ...] = (
    FixedFamily(),         # fixed-N                                   fixed.py
    DVACFamily(),          # dvac-alphaA, dvac-tauT                    adaptive.py
    DVACVariantFamily(),   # dvac-alpha2-hyst2, dvac-q0.9, dvac-z2     dvac_variants.py
    TEFamily(),            # te-m0.01                                  ensemble.py
    RandomFamily(),        # random-2-16, random-mean8 (null model)    random_length.py
    SpeedFamily(),         # speed-min, speed-thr0.05                  speed.py
    DisagreeFamily(),      # disagree-eps0.05, disagree-s4-eps0.05     disagreement.py
    SpreadFamily(),        # spread-S4-tau0.01, spread-S4-elbow        multi_sample.py
    BIDFamily(),           # bid-N4-n4, bid-N4-n4-fwd                  bid.py
    ShadowFamily(),        # oracle-shadow-eps0.05                     oracle.py
    HindsightFamily(),     # oracle-hindsight-k10 (needs the simulator) oracle.py
)
"""The built-in strategy families, in the order help texts list them."""

ARTIFACT_FAMILIES: tuple[StrategyFamily, ...] = (
    GATES,                 # gate-<sha8>-c0.5 (a fitted artifact)      gate.py
)
"""Built-in families whose methods name a fitted artifact, loaded by content (``dvac.execution.gate_store``):
registered after :data:`FAMILIES` and never unregistered, but not in it, since their methods cannot run
without an artifact file (a preset of every family, a table of every method, lists :data:`FAMILIES`)."""

_REQUIRED = ("parse", "name", "strategy", "check", "needs", "build")
_families: dict[str, StrategyFamily] = {}


def _owns(family: StrategyFamily, name: str) -> bool:
    """Whether ``family`` claims ``name`` (a config, or a ValueError about the name's values)."""
    try:
        return family.parse(name) is not None
    except ValueError:
        return True


def _claims(name: str) -> list[tuple[StrategyFamily, Any]]:
    """(family, config or the ValueError it raised) for every registered family that claims ``name``."""
    found: list[tuple[StrategyFamily, Any]] = []
    for family in _families.values():
        try:
            config = family.parse(name)
        except ValueError as err:
            found.append((family, err))
            continue
        if config is not None:
            found.append((family, config))
    return found


def _check_family(family: Any) -> None:
    """Refuse a family that does not keep the contract of :class:`StrategyFamily` (before it is added)."""
    kind = getattr(family, "kind", None)
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"a strategy family needs a non-empty string kind, got kind={kind!r} ({type(family).__name__})")
    missing = [m for m in _REQUIRED if not callable(getattr(family, m, None))]
    if missing:
        raise ValueError(f"strategy family {kind!r} lacks the method(s) {missing} of dvac.execution.StrategyFamily")
    role = getattr(family, "role", None)
    if role not in ROLES:
        raise ValueError(f"strategy family {kind!r} needs a role in {ROLES}, got role={role!r}")
    if kind.startswith("oracle") != (role == ORACLE):
        raise ValueError(f"strategy family {kind!r} has role={role!r}: a kind starts with 'oracle' exactly when "
                         "the role is 'oracle' (recorded episodes are read by their kind)")
    if not isinstance(getattr(family, "syntax", None), str) or not family.syntax:
        raise ValueError(f"strategy family {kind!r} needs a non-empty string syntax, got syntax={getattr(family, 'syntax', None)!r}")
    examples = getattr(family, "examples", None)
    if not isinstance(examples, tuple) or not examples or not all(isinstance(e, str) for e in examples):
        raise ValueError(f"strategy family {kind!r} needs examples, a non-empty tuple of method names, got {examples!r}")
    if kind in _families:
        raise ValueError(f"a strategy family of kind {kind!r} is already registered")
    for example in examples:
        config = family.parse(example)
        if config is None or family.name(config) != example:
            got = None if config is None else family.name(config)
            raise ValueError(f"strategy family {kind!r}: its example {example!r} must parse to a config whose "
                             f"canonical name is itself, got {got!r}")
        family.needs(config)  # must answer for every config it parses
    for other in _families.values():
        for name in other.examples:
            if _owns(family, name):
                raise ValueError(f"strategy family {kind!r} claims {name!r}, a name of family {other.kind!r}")
        for name in examples:
            if _owns(other, name):
                raise ValueError(f"strategy family {other.kind!r} already claims {name!r}, an example of family {kind!r}")


def register(family: StrategyFamily) -> StrategyFamily:
    """Add a strategy family for the rest of the process (its contract is checked first); returns it.

    Raises ValueError when its kind is taken, it lacks part of the :class:`StrategyFamily` contract, or it
    claims another family's names (or another claims its own). Tests use :func:`registered` instead.
    """
    _check_family(family)
    _families[family.kind] = family
    return family


def unregister(kind: str) -> StrategyFamily:
    """Remove the registered family of ``kind`` (not a built-in one); returns it."""
    if any(f.kind == kind for f in (*FAMILIES, *ARTIFACT_FAMILIES)):
        raise ValueError(f"the built-in strategy family {kind!r} cannot be unregistered")
    if kind not in _families:
        raise ValueError(f"no strategy family of kind {kind!r} is registered (registered: {sorted(_families)})")
    return _families.pop(kind)


@contextmanager
def registered(family: StrategyFamily) -> Iterator[StrategyFamily]:
    """Register ``family`` for the ``with`` block only (unregistered on the way out, also on an error)."""
    register(family)
    try:
        yield family
    finally:
        unregister(family.kind)


def families() -> tuple[StrategyFamily, ...]:
    """The registered families: :data:`FAMILIES`, :data:`ARTIFACT_FAMILIES`, then the ones :func:`register`
    added, in that order."""
    return tuple(_families.values())


def kind_role(kind: str) -> str:
    """The role of the strategy recorded with ``kind`` (its family's :attr:`StrategyFamily.role`).

    For a kind no family here registers (a record of another version or tool), the kind's own prefix
    tells the oracles (:func:`register` keeps that rule), and anything else reads as deployable.
    """
    family = _families.get(str(kind))
    if family is not None:
        return family.role
    return ORACLE if str(kind).startswith("oracle") else DEPLOYABLE


def method_syntaxes(sep: str = "; ") -> str:
    """How every registered family's names are written, in registry order (for help texts and errors)."""
    return sep.join(f.syntax for f in _families.values())


@dataclass(frozen=True)
class MethodSpec:
    """A parsed method: its family's ``kind`` and the family's frozen config; ``name`` is canonical."""

    kind: str
    config: Any

    def __post_init__(self) -> None:
        if self.kind not in _families:
            raise ValueError(f"method kind must be one of {sorted(_families)}, got kind={self.kind!r}")

    @property
    def family(self) -> StrategyFamily:
        return _families[self.kind]

    @classmethod
    def fixed(cls, n: int) -> MethodSpec:
        """``fixed-n``: execute n actions per chunk."""
        return cls(kind="fixed", config=FixedConfig(n=n))

    @classmethod
    def dvac(cls, **rule: Any) -> MethodSpec:
        """A DVAC method from :class:`dvac.DVACConfig` fields, e.g. ``MethodSpec.dvac(alpha=2.0)``."""
        return cls(kind="dvac", config=DVACConfig(**rule))

    @property
    def name(self) -> str:
        return self.family.name(self.config)

    @property
    def role(self) -> str:
        """One of :data:`ROLES`."""
        return self.family.role

    @property
    def needs(self) -> Needs:
        """What running this method takes beyond the policy (see :class:`Needs`)."""
        return self.family.needs(self.config)

    @property
    def variance_tail(self) -> int | None:
        """The L this strategy measures the denoising variance over (None: the caller's default)."""
        tail = getattr(self.config, "tail", None)
        return tail if isinstance(tail, int) else None

    def strategy(self, chunk_size: int) -> dict[str, Any]:
        """The JSON form recorded with every episode."""
        return self.family.strategy(self.config, chunk_size)

    def check_chunk_size(self, chunk_size: int) -> None:
        """Raise when the method cannot run with chunks of ``chunk_size`` actions."""
        self.family.check(self.config, chunk_size)

    @property
    def max_seeds(self) -> int | None:
        """How many of a unit's layout seeds the strategy runs (the first ones), or None for all of them."""
        return self.needs.max_seeds

    def check_latency(self, chunk_size: int, latency: int) -> None:
        """Raise ValueError when the method cannot run with inference delay ``latency`` and chunks of
        ``chunk_size`` actions: the executor's own check, built on shape-only stand-ins (no model, no
        simulator), so a run can be refused before any work."""
        if not latency:
            return
        needs = self.needs
        unused = _ShapeOnly(chunk_size)
        stand_in = Simulator(state_of=unused.refuse, make_env=unused.refuse, noise_for=unused.refuse,
                             replicate_noise_for=unused.refuse, reseed_lookahead=unused.refuse)
        context = BuildContext(num_envs=1, record=False, latency=latency,
                               weak_policy=unused if needs.weak_policy else None,
                               simulator=stand_in if needs.simulator else None)
        self.build(unused, context)

    def build(self, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        """The family's executor for ``policy``, given only the parts of ``context`` its :attr:`needs` declare;
        ``context.latency`` d > 0 then simulates chunks arriving d control steps late.

        Raises ValueError, naming the method and the missing part, when ``context`` lacks something declared.
        """
        if not isinstance(context, BuildContext):
            raise ValueError(f"context must be a dvac.execution.BuildContext, got {type(context).__name__}")
        needs = self.needs
        for part in ("weak_policy", "simulator"):
            if getattr(needs, part) and getattr(context, part) is None:
                raise ValueError(f"method {self.name!r} needs BuildContext.{part} ({_WHAT[part]}), got none")
        given = dataclasses.replace(context, weak_policy=context.weak_policy if needs.weak_policy else None,
                                    simulator=context.simulator if needs.simulator else None)
        executor = self.family.build(self.config, policy, given)
        if executor.num_samples != needs.samples:
            raise ValueError(f"method {self.name!r} declares samples={needs.samples} per query but its executor "
                             f"draws num_samples={executor.num_samples}")
        if context.latency:
            executor.latency = context.latency
        return executor

    def build_executor(self, policy: ChunkPolicy, num_envs: int, *, record: bool = True, latency: int = 0,
                       weak_policy: ChunkPolicy | None = None, simulator: Simulator | None = None) -> ChunkExecutor:
        """:meth:`build` with a context of these fields."""
        return self.build(policy, BuildContext(num_envs=num_envs, record=record, latency=latency,
                                               weak_policy=weak_policy, simulator=simulator))


_WHAT = {
    "weak_policy": "a weaker chunk policy of the same shapes; the benchmark loads <checkpoint>/weak, saved with "
                   "TrainConfig.weak_checkpoint_at",
    "simulator": "snapshots and look-ahead rollouts; the benchmark's run_unit supplies it",
}


class _ShapeOnly:
    """A chunk policy that only has a chunk size: enough to build an executor and check its settings."""

    def __init__(self, chunk_size: int) -> None:
        self.chunk_size = chunk_size

    def refuse(self, *args: Any) -> Any:
        raise RuntimeError("a shape-only stand-in is for checks, not for rollouts")

    predict_chunk = refuse


def parse_method(name: str) -> MethodSpec:
    """The :class:`MethodSpec` of a method name such as ``fixed-8``, ``dvac-alpha2`` or ``dvac-tau0.01``.

    Raises ValueError for a name no family owns (listing the syntaxes), one two families claim (naming
    both), a bad value in an owned name (the family's message), or a value the canonical name cannot carry.
    """
    if not isinstance(name, str):
        raise ValueError(f"method must be a string such as 'fixed-8' or 'dvac-alpha2', got {name!r}")
    name = name.strip()
    claims = _claims(name)
    if not claims:
        raise ValueError(f"unknown method {name!r}: expected one of: {method_syntaxes()}")
    if len(claims) > 1:
        raise ValueError(f"method {name!r} is claimed by the strategy families {[f.kind for f, _ in claims]}: "
                         "a name must belong to one family (rename one family's syntax)")
    family, config = claims[0]
    if isinstance(config, ValueError):
        raise config
    canonical = family.name(config)
    if family.parse(canonical) != config:
        raise ValueError(f"method {name!r} has no exact canonical name: it would be filed as {canonical!r}, "
                         "which means another config (a parameter below the names' 10-decimal precision?)")
    return MethodSpec(kind=family.kind, config=config)


def default_methods(
    fixed: Sequence[int] = (1, 2, 4, 8, 16),
    alphas: Sequence[float] = (1.0, 2.0, 3.0),
    taus: Sequence[float] = (),
) -> list[str]:
    """Method names: fixed horizons, then DVAC with fixed tau, then DVAC adaptive."""
    return (
        [MethodSpec.fixed(n).name for n in fixed]
        + [MethodSpec.dvac(tau=t).name for t in taus]
        + [MethodSpec.dvac(alpha=a).name for a in alphas]
    )


for _family in (*FAMILIES, *ARTIFACT_FAMILIES):
    register(_family)
del _family
