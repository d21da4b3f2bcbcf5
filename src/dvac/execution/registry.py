"""The one registry of execution strategies: a method name <-> a strategy family and its frozen config.

Every tool that names a strategy (the CLI's ``--methods``, the benchmark's presets and work units, the
analysis of recorded episodes) goes through :func:`parse_method`, so a name means the same thing
everywhere. A *family* knows how to parse its names (``fixed-8``, ``dvac-alpha2-L3``), print the canonical
name back, describe the strategy as JSON (recorded with every episode), check it against a chunk size, and
build its executor. New strategies register a family::

    register(MyFamily())          # then parse_method("my-thing-3") works in the CLI and the benchmark

Names are case-sensitive and canonical: ``parse_method(name).name`` is the form results are filed under
(``dvac-tau1e-3`` becomes ``dvac-tau0.001``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from ..rule import DVACConfig
from .adaptive import DVACExecutor
from .base import ChunkExecutor, ChunkPolicy
from .fixed import FixedHorizon
from .naming import format_number
from .peers import PEER_FAMILIES
from .sampling_peers import SAMPLING_FAMILIES

__all__ = [
    "StrategyFamily",
    "MethodSpec",
    "FixedConfig",
    "register",
    "families",
    "parse_method",
    "default_methods",
    "format_number",
]


class StrategyFamily(Protocol):
    """One family of execution strategies (fixed horizons, DVAC, ...) in the registry."""

    kind: str
    """The ``strategy.kind`` recorded with every episode, e.g. ``"fixed"``."""
    syntax: str
    """How its names are written, for error messages, e.g. ``"fixed-N (e.g. fixed-8)"``."""

    def parse(self, name: str) -> Any | None:
        """The family's frozen config for ``name``, or None when the name is not of this family."""

    def name(self, config: Any) -> str:
        """The canonical method name of ``config``."""

    def strategy(self, config: Any, chunk_size: int) -> dict[str, Any]:
        """The JSON description recorded with each episode (``{"kind": ..., parameters}``)."""

    def check(self, config: Any, chunk_size: int) -> None:
        """Raise ValueError when ``config`` cannot run with chunks of ``chunk_size`` actions."""

    def build(self, config: Any, policy: ChunkPolicy, *, num_envs: int, record: bool) -> ChunkExecutor:
        """The executor that runs ``config`` on ``policy`` for ``num_envs`` environments."""


_FAMILIES: dict[str, StrategyFamily] = {}


def register(family: StrategyFamily) -> StrategyFamily:
    """Add a strategy family (its ``kind`` must be new); returns it, so it can decorate an instance."""
    if family.kind in _FAMILIES:
        raise ValueError(f"a strategy family of kind {family.kind!r} is already registered")
    _FAMILIES[family.kind] = family
    return family


def families() -> tuple[StrategyFamily, ...]:
    """The registered families, in registration order."""
    return tuple(_FAMILIES.values())


@dataclass(frozen=True)
class MethodSpec:
    """A parsed method: its family's ``kind`` and the family's frozen config; ``name`` is canonical."""

    kind: str
    config: Any

    def __post_init__(self) -> None:
        if self.kind not in _FAMILIES:
            raise ValueError(f"method kind must be one of {sorted(_FAMILIES)}, got kind={self.kind!r}")

    @property
    def family(self) -> StrategyFamily:
        return _FAMILIES[self.kind]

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
        limit = getattr(self.config, "max_seeds", None)
        return limit if isinstance(limit, int) else None

    def check_latency(self, chunk_size: int, latency: int) -> None:
        """Raise ValueError when the method cannot run with inference delay ``latency`` and chunks of
        ``chunk_size`` actions: the executor's own check, on a shape-only policy (no model needed)."""
        if not latency:
            return
        try:
            executor = self.family.build(self.config, _ShapeOnly(chunk_size), num_envs=1, record=False)
        except ValueError:  # built only where the benchmark supplies what it needs (the simulator)
            return
        executor.latency = latency

    def build_executor(self, policy: ChunkPolicy, num_envs: int, *, record: bool = True, latency: int = 0) -> ChunkExecutor:
        """The family's executor; ``latency`` d > 0 simulates chunks arriving d control steps late."""
        executor = self.family.build(self.config, policy, num_envs=num_envs, record=record)
        if latency:
            executor.latency = latency
        return executor


class _ShapeOnly:
    """A chunk policy that only has a chunk size: enough to build an executor and check its settings."""

    def __init__(self, chunk_size: int, *, weak: bool = True) -> None:
        self.chunk_size = chunk_size
        if weak:  # strategies that contrast with a weak policy find one
            self.weak_policy = _ShapeOnly(chunk_size, weak=False)

    def predict_chunk(self, obs: Any) -> Any:
        raise RuntimeError("a shape-only policy is for checks, not for rollouts")


def parse_method(name: str) -> MethodSpec:
    """The :class:`MethodSpec` of a method name such as ``fixed-8``, ``dvac-alpha2`` or ``dvac-tau0.01``."""
    if not isinstance(name, str):
        raise ValueError(f"method must be a string such as 'fixed-8' or 'dvac-alpha2', got {name!r}")
    name = name.strip()
    for family in _FAMILIES.values():
        config = family.parse(name)
        if config is not None:
            return MethodSpec(kind=family.kind, config=config)
    syntaxes = "; ".join(f.syntax for f in _FAMILIES.values())
    raise ValueError(f"unknown method {name!r}: expected one of: {syntaxes}")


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


# ------------------------------------------------------------------------------------------- fixed-N
@dataclass(frozen=True)
class FixedConfig:
    """A fixed receding horizon."""

    n: int
    """Actions executed from every chunk (>= 1, <= H)."""

    def __post_init__(self) -> None:
        if not isinstance(self.n, int) or isinstance(self.n, bool) or self.n < 1:
            raise ValueError(f"a fixed method needs n >= 1, got n={self.n!r}")


class _FixedFamily:
    kind = "fixed"
    syntax = "'fixed-N' (e.g. fixed-8)"
    _pattern = re.compile(r"^fixed-(\d+)$")

    def parse(self, name: str) -> FixedConfig | None:
        m = self._pattern.match(name)
        return FixedConfig(n=int(m.group(1))) if m else None

    def name(self, config: FixedConfig) -> str:
        return f"fixed-{config.n}"

    def strategy(self, config: FixedConfig, chunk_size: int) -> dict[str, Any]:
        return {"kind": "fixed", "n": config.n}

    def check(self, config: FixedConfig, chunk_size: int) -> None:
        if config.n > chunk_size:
            raise ValueError(f"method {self.name(config)!r} executes n={config.n} > the policy's chunk size H={chunk_size}")

    def build(self, config: FixedConfig, policy: ChunkPolicy, *, num_envs: int, record: bool) -> ChunkExecutor:
        return FixedHorizon(policy, config.n, num_envs=num_envs, record=record)


# ---------------------------------------------------------------------------- dvac-alphaA / dvac-tauT
# Name suffix -> DVACConfig field, for the parameters that differ from the paper's defaults.
_DVAC_SUFFIXES = (("L", "tail"), ("m", "window"), ("nmin", "n_min"), ("nmax", "n_max"))


class _DVACFamily:
    kind = "dvac"
    syntax = ("'dvac-alphaA' (e.g. dvac-alpha2) or 'dvac-tauT' (e.g. dvac-tau0.01), "
              "optionally with -L<tail> -m<window> -nmin<n> -nmax<n>")
    _alpha = re.compile(r"^dvac-alpha(\d+(?:\.\d+)?)$")
    _tau = re.compile(r"^dvac-tau(\d+(?:\.\d+)?(?:e-?\d+)?)$")

    def parse(self, name: str) -> DVACConfig | None:
        if not name.startswith("dvac-"):
            return None
        options: dict[str, Any] = {}
        for key, attr in _DVAC_SUFFIXES:
            if match := re.search(rf"-{key}(\d+)(?=-|$)", name):
                options[attr] = int(match.group(1))
        head = re.sub(r"-(L|m|nmin|nmax)\d+(?=-|$)", "", name)
        if m := self._alpha.match(head):
            return DVACConfig(alpha=float(m.group(1)), **options)
        if m := self._tau.match(head):
            return DVACConfig(tau=float(m.group(1)), **options)
        return None

    def name(self, rule: DVACConfig) -> str:
        default = DVACConfig()
        base = f"dvac-alpha{format_number(rule.alpha)}" if rule.adaptive else f"dvac-tau{format_number(rule.tau)}"
        extras = [f"{key}{getattr(rule, attr)}" for key, attr in _DVAC_SUFFIXES
                  if getattr(rule, attr) != getattr(default, attr)]
        return "-".join([base, *extras])

    def strategy(self, rule: DVACConfig, chunk_size: int) -> dict[str, Any]:
        """alpha is null under a fixed tau; N_max is resolved to H when None."""
        d = rule.to_dict()
        if not rule.adaptive:
            d["alpha"] = None
        d["n_max"] = chunk_size if d["n_max"] is None else d["n_max"]
        return {"kind": "dvac", **d}

    def check(self, rule: DVACConfig, chunk_size: int) -> None:
        if rule.n_max is not None and rule.n_max > chunk_size:
            raise ValueError(f"method {self.name(rule)!r} has N_max={rule.n_max} > the policy's chunk size H={chunk_size}")

    def build(self, rule: DVACConfig, policy: ChunkPolicy, *, num_envs: int, record: bool) -> ChunkExecutor:
        return DVACExecutor(policy, rule, num_envs=num_envs, record=record)


register(_FixedFamily())
register(_DVACFamily())
for _family in PEER_FAMILIES:  # te-, random-, speed-, disagree-, DVAC variants (see peers.py)
    register(_family)
for _family in SAMPLING_FAMILIES:  # spread-, bid-, oracle-shadow-, oracle-hindsight (see sampling_peers.py)
    register(_family)
