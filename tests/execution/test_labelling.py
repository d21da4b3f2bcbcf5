"""oracle-label: the hindsight oracle's very decisions, plus each decision's features and an observer hook."""

from __future__ import annotations

import numpy as np
import pytest

import dvac
from dvac.execution import BuildContext, Simulator, parse_method
from dvac.execution.features import FEATURE_NAMES
from dvac.execution.labelling import LabellingOracle, labelling_registered
from dvac.execution.oracle import HindsightConfig, HindsightOracle
from execution.line_env import LineEnv


class Plan2D:
    """H = 16, A = 2 (motion, gripper): the step-0 plan moves +1 then -1 with a gripper flip at k = 6; later
    plans move +0.5; V(k) grows with k."""

    chunk_size, action_dim = 16, 2

    def predict_chunk(self, obs):
        o = np.asarray(obs["observation"], dtype=np.float64)
        b = len(o)
        first = np.stack([np.r_[[1.0] * 4, [-1.0] * 12], np.r_[[1.0] * 6, [-1.0] * 10]], axis=-1)
        later = np.stack([np.full(16, 0.5), np.ones(16)], axis=-1)
        actions = np.stack([first if t == 0 else later for t in o[:, 1]])
        variance = np.tile(np.linspace(0.01, 0.16, 16), (b, 1))
        return dvac.ChunkOutput(actions=actions, variance=variance, nfe=3)


def _drive(cls, steps=24, **kwargs):
    live = LineEnv(goal=6.0)
    ex = cls(Plan2D(), HindsightConfig(horizon=16, continuation=4), state_of=lambda env: live.get_state(),
             make_env=lambda: LineEnv(goal=6.0), noise_for=lambda seed, step: np.zeros((16, 2)), record=True, **kwargs)
    obs = np.array([[0.0, 0.0]])
    for _ in range(steps):
        batch = {"observation": obs, "prev_observation": obs, "noise": np.zeros((1, 16, 2))}
        o, _, terminated, truncated, _ = live.step(ex.act(batch)[0])
        obs = o[None]
        if terminated or truncated:
            break
    return ex, live


def test_labelling_decides_exactly_as_the_hindsight_oracle_and_records_features():
    seen = []
    label, live_l = _drive(LabellingOracle, observer=seen.append)
    plain, live_p = _drive(HindsightOracle)
    assert [(r.step, r.n_exec) for r in label.records] == [(r.step, r.n_exec) for r in plain.records]
    assert live_l.p == live_p.p and label.nfe.tolist() == plain.nfe.tolist()
    for a, b in zip(label.records, plain.records, strict=True):
        assert a.signals["lookahead_reward"] == b.signals["lookahead_reward"]
    first = dict(zip(FEATURE_NAMES, label.records[0].signals["features"], strict=True))
    assert first["gripper_flip"] == 6 and first["step"] == 0 and first["prev_n_exec"] == 0
    assert first["has_previous_plan"] == 0 and first["v_argmax"] == 15
    second = dict(zip(FEATURE_NAMES, label.records[1].signals["features"], strict=True))
    n0 = label.records[0].n_exec
    assert second["prev_n_exec"] == n0 and second["step"] == n0
    assert second["has_previous_plan"] == (1 if n0 < 16 else 0)
    # the observer sees each decision once, with the same numbers as the record
    assert len(seen) == len(label.records)
    assert seen[0]["candidates"] == [1, 2, 4, 8, 16] and seen[0]["n_exec"] == n0
    assert seen[0]["reward"] == label.records[0].signals["lookahead_reward"]
    assert list(seen[0]["features"].values()) == label.records[0].signals["features"]


def test_labelling_family_names_and_needs():
    with labelling_registered() as family, labelling_registered() as again:  # blocks nest
        assert again is family
        spec = parse_method("oracle-label-k10")
        assert spec.name == "oracle-label-k10" and spec.role == "oracle" and spec.needs.simulator
        assert spec.needs.max_seeds == 10
        strategy = spec.strategy(16)
        assert strategy["kind"] == "oracle-label" and strategy["features"] == list(FEATURE_NAMES)
        assert parse_method("oracle-label-h16-c2").config == parse_method("oracle-hindsight-h16-c2").config
        with pytest.raises(ValueError, match="simulator"):
            family.build(spec.config, Plan2D(), BuildContext(num_envs=1))
        sim = Simulator(state_of=lambda e: None, make_env=lambda: LineEnv(goal=6.0), noise_for=lambda s, t: np.zeros((16, 2)))
        assert isinstance(family.build(spec.config, Plan2D(), BuildContext(num_envs=1, simulator=sim)), LabellingOracle)
    with pytest.raises(ValueError, match="unknown method"):  # outside the block: the built-in families only
        parse_method("oracle-label")


def test_expected_outcome_labels_decide_as_the_expected_oracle_and_record_every_replicate():
    """oracle-label-e<R>: the expected-outcome oracle's very decisions, its (R, candidates) outcomes per decision."""
    replicate = {"replicate_noise_for": lambda seed, t, r, step: np.full((16, 2), 0.1 * r),
                 "reseed_lookahead": lambda env, t, r: None}
    seen = []
    config = HindsightConfig(horizon=16, continuation=4, replicates=2)

    def drive(cls, **kwargs):
        live = LineEnv(goal=6.0)
        ex = cls(Plan2D(), config, state_of=lambda env: live.get_state(), make_env=lambda: LineEnv(goal=6.0),
                 noise_for=lambda seed, step: np.zeros((16, 2)), record=True, **replicate, **kwargs)
        obs = np.array([[0.0, 0.0]])
        for _ in range(24):
            o, _, terminated, truncated, _ = live.step(ex.act({"observation": obs, "prev_observation": obs,
                                                                "noise": np.zeros((1, 16, 2))})[0])
            obs = o[None]
            if terminated or truncated:
                break
        return ex

    label, plain = drive(LabellingOracle, observer=seen.append), drive(HindsightOracle)
    assert [(r.step, r.n_exec) for r in label.records] == [(r.step, r.n_exec) for r in plain.records]
    for a, b in zip(label.records, plain.records, strict=True):
        assert a.signals["replicate_reward"] == b.signals["replicate_reward"]
        assert len(a.signals["replicate_reward"]) == 2 and len(a.signals["replicate_reward"][0]) == 5
        assert "lookahead_reward" not in a.signals and len(a.signals["features"]) == len(FEATURE_NAMES)
    assert len(seen) == len(label.records) and seen[0]["replicates"] == 2
    assert seen[0]["reward"] == label.records[0].signals["replicate_reward"]
    with labelling_registered():
        spec = parse_method("oracle-label-e2-k10")
        assert spec.config == parse_method("oracle-hindsight-e2-k10").config
        assert spec.strategy(16)["replicates"] == 2 and spec.strategy(16)["kind"] == "oracle-label"
