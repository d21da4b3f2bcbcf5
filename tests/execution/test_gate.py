"""The learned gate: its artifact (plain numbers, hashed), its decisions and cost knob, and that it reads only
what a deployed policy has (no simulator, no future)."""

from __future__ import annotations

import inspect
import json

import numpy as np
import pytest

import dvac
from dvac.execution import BuildContext, Needs, parse_method, unregister
from dvac.execution.features import FEATURE_NAMES
from dvac.execution.gate import (
    GATE_FORMAT,
    GateConfig,
    GateExecutor,
    GateFamily,
    GateModel,
    artifact_sha256,
    register_gate,
)


def _model(coef=4.0, short=2, long=8) -> GateModel:
    """Fires on a high v_max: p = sigmoid(-2 + coef * (v_max - 0.5) / 0.25)."""
    return GateModel(feature_names=("v_max",), mean=[0.5], scale=[0.25], coef=[coef], intercept=-2.0, short_n=short,
                     long_n=long, provenance={"training_decisions_fingerprint_sha256": "ab" * 32})


def test_probability_by_hand_and_the_artifact_round_trip(tmp_path) -> None:
    m = _model()
    features = np.zeros((2, len(FEATURE_NAMES)))
    features[:, FEATURE_NAMES.index("v_max")] = [0.75, 0.25]
    assert m.probability(features) == pytest.approx(1 / (1 + np.exp(-np.array([-2 + 4.0, -2 - 4.0]))))
    doc = m.to_document()
    assert doc["format"] == GATE_FORMAT and json.loads(json.dumps(doc)) == doc  # plain JSON numbers, no pickle
    path = tmp_path / "gate.json"
    path.write_text(json.dumps(doc))
    again = GateModel.load(path)
    assert again.sha256 == m.sha256 == artifact_sha256(doc)
    assert GateModel.load(path).probability(features) == pytest.approx(m.probability(features))
    assert _model(coef=4.5).sha256 != m.sha256  # the hash follows the numbers


def test_bad_artifacts_are_refused_naming_what(tmp_path) -> None:
    with pytest.raises(ValueError, match="feature_names"):
        GateModel(feature_names=("oracle_reward",), mean=[0], scale=[1], coef=[1], intercept=0, short_n=2, long_n=8)
    with pytest.raises(ValueError, match="scale"):
        GateModel(feature_names=("v_max",), mean=[0], scale=[0], coef=[1], intercept=0, short_n=2, long_n=8)
    with pytest.raises(ValueError, match="long_n"):
        GateModel(feature_names=("v_max",), mean=[0], scale=[1], coef=[1], intercept=0, short_n=8, long_n=8)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**_model().to_document(), "format": "pickle"}))
    with pytest.raises(ValueError, match="format"):
        GateModel.load(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        GateModel.load(bad)


class StepVariance:
    """H = 8, A = 2: actions depend on the planning step only; V(k) is 1 for chunks planned at a step where
    ``high(step)``, else 0. It never reads the observation's state column."""

    chunk_size, action_dim = 8, 2

    def __init__(self, high):
        self.high = high

    def predict_chunk(self, obs):
        o = np.asarray(obs, dtype=np.float64)
        steps = o[:, 1]
        actions = np.stack([np.stack([np.full(8, 0.1 * (s % 3)), np.ones(8)], axis=-1) for s in steps])
        variance = np.stack([np.full(8, 1.0 if self.high(int(s)) else 0.0) for s in steps])
        return dvac.ChunkOutput(actions=actions, variance=variance, nfe=2)


def _run(ex, states, steps=24):
    """Step the executor; ``states`` (T,) is what a simulator would put into the observation's first column."""
    for t in range(steps):
        ex.act(np.array([[states[t], float(t)]]))
    return ex


def test_gate_runs_short_when_it_fires_and_the_cost_knob_trades_calls() -> None:
    policy = StepVariance(high=lambda s: s < 8)  # high variance early in the episode only
    ex = _run(GateExecutor(policy, _model(), 0.5, record=True), np.zeros(24))
    # v_max 1.0 -> p = sigmoid(6) > 0.5: short (2) while s < 8; v_max 0 -> p = sigmoid(-10): long (8)
    assert [(r.step, r.n_exec) for r in ex.records] == [(0, 2), (2, 2), (4, 2), (6, 2), (8, 8), (16, 8)]
    assert ex.records[0].signals["gate_p"] == pytest.approx(1 / (1 + np.exp(-6.0)))
    never = _run(GateExecutor(policy, _model(), 1.0), np.zeros(24))
    always = _run(GateExecutor(policy, _model(), 0.0), np.zeros(24))
    assert never.policy_calls.tolist() == [3] and always.policy_calls.tolist() == [12]
    with pytest.raises(ValueError, match="cost"):
        GateExecutor(policy, _model(), 1.5)
    with pytest.raises(ValueError, match="latency"):
        GateExecutor(policy, _model(), 0.5).latency = 1


def test_the_gate_reads_only_what_a_deployed_policy_has() -> None:
    # Nothing in its construction can reach a simulator: no snapshot, env or noise handle, and it needs none.
    params = set(inspect.signature(GateExecutor.__init__).parameters)
    assert params == {"self", "policy", "model", "cost", "num_envs", "record", "on_decision"}
    family = GateFamily(_model())
    config = family.parse(_model().method_name(0.5))
    assert family.needs(config) == Needs()
    ex = family.build(config, StepVariance(lambda s: s % 4 == 0), BuildContext(num_envs=1))
    assert not any(hasattr(ex, name) for name in ("state_of", "make_env", "noise_for", "simulator"))
    # Two worlds whose states differ at every step but whose policy outputs are the same: the same decisions.
    policy = StepVariance(high=lambda s: s % 4 == 0)
    a = _run(GateExecutor(policy, _model(), 0.5, record=True), np.zeros(24))
    b = _run(GateExecutor(policy, _model(), 0.5, record=True), np.random.default_rng(0).normal(size=24) * 100)
    assert [(r.step, r.n_exec, r.signals["gate_p"]) for r in a.records] == \
        [(r.step, r.n_exec, r.signals["gate_p"]) for r in b.records]
    # ... while other policy outputs in the same world change them (the test can fail).
    c = _run(GateExecutor(StepVariance(high=lambda s: True), _model(), 0.5, record=True), np.zeros(24))
    assert [r.n_exec for r in c.records] != [r.n_exec for r in a.records]


def test_register_gate_names_the_artifact_and_puts_it_in_the_strategy(tmp_path) -> None:
    m = _model(coef=3.0)
    path = tmp_path / "gate.json"
    path.write_text(json.dumps(m.to_document()))
    name = f"gate-{m.sha256[:8]}-c0.25"
    assert m.method_name(0.25) == name
    spec = parse_method(name)  # the name parses by its syntax, before any artifact is loaded
    assert spec.name == name and spec.role == "deployable" and spec.needs == Needs()
    unloaded = parse_method("gate-00000000-c0.5")
    with pytest.raises(ValueError, match="gate artifact 00000000 is not loaded"):
        unloaded.strategy(16)
    assert register_gate(path).sha256 == m.sha256
    strategy = spec.strategy(16)
    assert strategy["artifact_sha256"] == m.sha256 and strategy["artifact"] == m.to_document()
    with pytest.raises(ValueError, match="long_n"):
        spec.check_chunk_size(4)
    assert isinstance(spec.family.build(spec.config, StepVariance(lambda s: False), BuildContext(num_envs=2)),
                      GateExecutor)
    with pytest.raises(ValueError, match="gate artifact 00000000 is not loaded"):
        unloaded.check_chunk_size(16)
    with pytest.raises(ValueError, match="sha8"):
        GateConfig(sha8="ABCDEF12", cost=0.5)
    with pytest.raises(ValueError, match="cost"):
        parse_method(f"gate-{m.sha256[:8]}-c1.5")
    with pytest.raises(ValueError, match="cannot be unregistered"):
        unregister("gate")
