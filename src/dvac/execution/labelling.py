"""The oracle-labelled decisions: the hindsight oracle, recording at every decision what a deployed rule sees.

``oracle-label[-h<horizon>][-c<continuation>][-rmean][-e<replicates>][-k<first K seeds>]`` (:class:`LabellingOracle`)
decides exactly as ``oracle-hindsight`` with the same settings (it is the same executor; it only records more).
Per decision its trace entry carries every candidate's look-ahead outcome (``lookahead_success_step``,
``lookahead_reward``, the oracle's own signals; with ``-e<R>``, the expected-outcome oracle's
``replicate_success_step`` and ``replicate_reward``, (R, candidates) each: labels judged over R fresh-noise
replicates, the fair target for a deployable rule; under ``-rmean`` also the ``*_mean_reward`` it judged by) and ``features``: the zero-extra-NFE features of the committed
chunk (:data:`dvac.execution.features.FEATURE_NAMES`, computed by the same
:class:`~dvac.execution.features.FeatureTracker` the learned gate deploys with). An ``observer`` callable, if
given, receives each decision as a dict as well (env id, step, candidates, outcomes, features): a hook that
needs no change to the oracle's look-ahead.

It is not one of the built-in :data:`~dvac.execution.FAMILIES` (it is no new strategy: its decisions are
oracle-hindsight's, so the peers preset need not measure it); :func:`labelling_registered` adds it for a
``with`` block, as :mod:`dvac.bench.labelling` does. Run it on training layouts (``dvac.bench.decisions.labelling_seeds``, disjoint from the evaluation seeds):
its episodes are written, resumed and fingerprinted like every other unit's.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from .._array import to_numpy
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, Plan
from .context import ORACLE, BuildContext, Needs
from .features import FEATURE_NAMES, FeatureConfig, FeatureTracker, previous_remainders
from .oracle import (
    HindsightConfig,
    HindsightFamily,
    HindsightOracle,
    build_with_simulator,
    outcome_keys,
)

__all__ = ["LabellingOracle", "LabellingFamily", "previous_remainders", "labelling_registered", "register_labelling",
           "is_labelling_method"]


class LabellingOracle(HindsightOracle):
    """:class:`~dvac.execution.oracle.HindsightOracle` that also records the decision's features.

    Args (beyond the oracle's): features: how they read a chunk. observer: called once per decision with
    ``{"env_id", "episode", "step", "candidates", "success_step", "reward", "n_exec", "features"}`` (with
    ``config.replicates`` = R, success_step and reward are (R, candidates) and ``"replicates": R`` is added;
    reward is the one the oracle judged by: the mean over the look-ahead under ``-rmean``).
    """

    def __init__(self, policy: ChunkPolicy, config: HindsightConfig, *, features: FeatureConfig | None = None,
                 observer: Callable[[dict[str, Any]], None] | None = None, **kwargs: Any) -> None:
        super().__init__(policy, config, **kwargs)
        self.tracker = FeatureTracker(self.num_envs, features or FeatureConfig())
        self.observer = observer

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        if variance is None:
            raise ValueError("oracle-label needs the policy's denoising variance (ChunkOutput.variance or "
                             "estimates): its features read the V(k) profile")
        remainders = previous_remainders(self, env_ids)
        plan = super()._plan(output, variance, env_ids)
        features = self.tracker.features(np.asarray(to_numpy(output.actions)), np.asarray(to_numpy(variance)),
                                         env_ids, remainders, self.steps[env_ids])
        self.tracker.commit(env_ids, plan.n_exec)
        signals = dict(plan.signals or {})
        signals["features"] = [row.tolist() for row in features]
        if self.observer is not None:
            realized = self.config.replicates is None
            steps, rewards = outcome_keys(self.config.replicates, self.config.criterion)  # what it judged by
            for j, env in enumerate(env_ids):
                seen = {"env_id": int(env), "episode": int(self.episode[env]), "step": int(self.steps[env]),
                        "candidates": list(self.config.candidates), "success_step": signals[steps][j],
                        "reward": signals[rewards][j], "n_exec": int(plan.n_exec[j]),
                        "features": dict(zip(FEATURE_NAMES, features[j].tolist(), strict=True))}
                self.observer(seen if realized else {**seen, "replicates": self.config.replicates})
        return dataclasses.replace(plan, signals=signals)

    def _reset_strategy(self, env_ids: np.ndarray) -> None:
        super()._reset_strategy(env_ids)
        self.tracker.reset(env_ids)

    def __repr__(self) -> str:
        return f"LabellingOracle({self.config}, num_envs={self.num_envs})"


class LabellingFamily:
    """``oracle-label[-h<horizon>][-c<continuation>][-rmean][-e<replicates>][-k<first K seeds>]``: oracle-hindsight
    plus features."""

    kind = "oracle-label"
    role = ORACLE
    examples = ("oracle-label", "oracle-label-k10", "oracle-label-e4")
    syntax = ("'oracle-label' with oracle-hindsight's options (e.g. oracle-label-k10, or oracle-label-e4 for the "
              "expected-outcome labels): its decisions plus their features")
    _pattern = re.compile(r"^oracle-label(?P<rest>(?:-h\d+)?(?:-c\d+)?(?:-rmean)?(?:-e\d+)?(?:-k\d+)?)$")
    _hindsight = HindsightFamily()

    def parse(self, name: str) -> HindsightConfig | None:
        m = self._pattern.match(name)
        return None if not m else self._hindsight.parse("oracle-hindsight" + m["rest"])

    def name(self, config: HindsightConfig) -> str:
        return "oracle-label" + self._hindsight.name(config)[len("oracle-hindsight"):]

    def strategy(self, config: HindsightConfig, chunk_size: int) -> dict[str, Any]:
        return {**self._hindsight.strategy(config, chunk_size), "kind": self.kind, "features": list(FEATURE_NAMES),
                "feature_config": FeatureConfig().to_dict()}

    def check(self, config: HindsightConfig, chunk_size: int) -> None:
        self._hindsight.check(config, chunk_size)

    def needs(self, config: HindsightConfig) -> Needs:
        return self._hindsight.needs(config)

    def build(self, config: HindsightConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return build_with_simulator(LabellingOracle, self.name(config), config, policy, context)


@contextmanager
def labelling_registered() -> Iterator[LabellingFamily]:
    """The ``oracle-label`` family registered for the ``with`` block (left as it is when it already was, so
    blocks nest); the rest of the process, other tests included, sees only the built-in families."""
    from .registry import families, register, unregister

    for family in families():
        if family.kind == LabellingFamily.kind:
            yield family
            return
    family = register(LabellingFamily())
    try:
        yield family
    finally:
        unregister(family.kind)


def is_labelling_method(name: str) -> bool:
    """Whether ``name`` is an ``oracle-label`` method (by its syntax; nothing is registered)."""
    return isinstance(name, str) and LabellingFamily._pattern.match(name) is not None


def register_labelling() -> LabellingFamily:
    """The ``oracle-label`` family, registered for the rest of the process when it is not yet: what a worker
    process (a pool's, a Ray task's) does before it runs a labelling unit, since the driver's
    :func:`labelling_registered` block does not reach it."""
    from .registry import families, register

    for family in families():
        if family.kind == LabellingFamily.kind:
            return family
    return register(LabellingFamily())
