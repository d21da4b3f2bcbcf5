"""Execution strategies: policy wrappers that turn a chunk policy into a per-step policy for B environments.

Every strategy is a :class:`ChunkExecutor` with the same two-method interface, ``act(obs, env_ids=None)``
and ``reset(env_ids=None, seeds=None)``, so fixed horizons, DVAC and its peers swap in one evaluation loop:

    protocol.py       ChunkOutput / ChunkPolicy / Plan / DecisionRecord, the data crossing the boundary
    base.py           the shared queue machinery, latency, cost counters and the strategy hooks
    fixed.py          FixedHorizon: n actions per chunk
    adaptive.py       DVACExecutor: the prefix before the first high-variance index (the paper's rule)
    dvac_variants.py  DVAC with hysteresis, smoothing, quantile / z-score thresholds, gripper trigger, weights
    ensemble.py       TemporalEnsemble: ACT's temporal ensembling
    random_length.py  RandomLength: uniform random N_exec, the null model
    speed.py          SpeedCut: cut at the plan's first low-speed point
    disagreement.py   Disagreement: replan by agreement with the old plan's remainder
    multi_sample.py   SpreadExecutor: S samples per call, cut where their spread rises (AutoHorizon / AAC)
    bid.py            BIDExecutor: bidirectional decoding, the sample most coherent with the old plan
    oracle.py         ShadowOracle (a shadow call every step) and HindsightOracle (simulated look-aheads):
                      headroom, not deployable
    gate.py           GateExecutor: the learned gate, a fitted artifact (gate_store.py: found by content)
    context.py        what a family declares it needs (Needs) and what its build gets (BuildContext, Simulator)
    registry.py       the one list of families: method names (``fixed-8``, ``dvac-alpha2``, ``te-m0.01``)
                      <-> strategies, their roles and needs
"""

from .adaptive import DVACExecutor
from .base import (
    ChunkExecutor,
    ChunkOutput,
    ChunkPolicy,
    DecisionRecord,
    Plan,
    batch_size,
    take_rows,
)
from .bid import BIDExecutor
from .context import DEPLOYABLE, FIXED, NULL_MODEL, ORACLE, ROLES, BuildContext, Needs, Simulator
from .disagreement import Disagreement
from .dvac_variants import DVACVariant, DVACVariantConfig
from .ensemble import TemporalEnsemble
from .fixed import FixedHorizon
from .multi_sample import SpreadExecutor
from .oracle import HindsightOracle, ShadowOracle
from .random_length import RandomLength
from .registry import (
    ARTIFACT_FAMILIES,
    FAMILIES,
    FixedConfig,
    MethodSpec,
    StrategyFamily,
    default_methods,
    families,
    kind_role,
    method_syntaxes,
    parse_method,
    register,
    registered,
    unregister,
)
from .speed import SpeedCut

__all__ = [
    "ARTIFACT_FAMILIES",
    "DEPLOYABLE",
    "FAMILIES",
    "FIXED",
    "NULL_MODEL",
    "ORACLE",
    "ROLES",
    "BuildContext",
    "ChunkExecutor",
    "ChunkOutput",
    "ChunkPolicy",
    "BIDExecutor",
    "DVACExecutor",
    "DVACVariant",
    "DVACVariantConfig",
    "DecisionRecord",
    "Disagreement",
    "FixedConfig",
    "FixedHorizon",
    "HindsightOracle",
    "MethodSpec",
    "Needs",
    "Plan",
    "RandomLength",
    "ShadowOracle",
    "Simulator",
    "SpeedCut",
    "SpreadExecutor",
    "StrategyFamily",
    "TemporalEnsemble",
    "batch_size",
    "default_methods",
    "families",
    "kind_role",
    "method_syntaxes",
    "parse_method",
    "register",
    "registered",
    "take_rows",
    "unregister",
]
