"""The hindsight oracle's reward criterion (``-rmean``): a candidate that does not succeed is judged by its mean
reward over the look-ahead instead of the reward at its last step. Names, the default's records left as they
were, and a look-ahead where the two criteria choose differently, checked against hand-computed rewards."""

from __future__ import annotations

import numpy as np
import pytest

import dvac
from dvac.execution import parse_method
from dvac.execution.oracle import HindsightConfig, HindsightOracle
from execution.line_env import LineEnv


class ReachTen:
    """H = 16, A = 1. The step-0 plan holds still for 12 steps, then climbs +3 per step (to p = 12); every later
    plan jumps to p = 10 in one step and holds there."""

    chunk_size, action_dim = 16, 1

    def predict_chunk(self, obs):
        o = np.asarray(obs["observation"], dtype=np.float64)
        first = np.r_[np.zeros(12), np.full(4, 3.0)]
        plans = [first if t == 0 else np.r_[10.0 - p, np.zeros(15)] for p, t in o]
        return dvac.ChunkOutput(actions=np.stack(plans)[..., None], nfe=2)


def _first_decision(config):
    live = LineEnv()
    ex = HindsightOracle(ReachTen(), config, state_of=lambda env: live.get_state(), make_env=LineEnv,
                         noise_for=lambda seed, step: np.zeros((16, 1)), record=True)
    ex.act({"observation": np.array([[0.0, 0.0]]), "prev_observation": np.array([[0.0, 0.0]]),
            "noise": np.zeros((1, 16, 1))})
    return ex.records[0]


def test_the_mean_criterion_prefers_the_early_reach_the_final_one_the_late_overshoot():
    # reward = p. N=16: 0 x 12, then 3, 6, 9, 12 (final 12, mean 30/16); a replan at N jumps to 10 at step N+1
    # and holds (final 10, mean 10 * (15 - N) / 16 for N < 16).
    final = _first_decision(HindsightConfig(horizon=16, continuation=4))
    mean = _first_decision(HindsightConfig(horizon=16, continuation=4, criterion="mean"))
    assert final.signals["lookahead_reward"] == [10.0, 10.0, 10.0, 10.0, 12.0]
    assert "lookahead_mean_reward" not in final.signals  # the default records what it always did
    assert final.n_exec == 16
    assert mean.signals["lookahead_reward"] == final.signals["lookahead_reward"]
    assert mean.signals["lookahead_mean_reward"] == pytest.approx([150 / 16, 140 / 16, 120 / 16, 80 / 16, 30 / 16])
    assert mean.n_exec == 1


def test_criterion_names_and_strategies():
    spec = parse_method("oracle-hindsight-h64-rmean-k10")
    assert spec.config == HindsightConfig(horizon=64, criterion="mean", max_seeds=10)
    assert spec.name == "oracle-hindsight-h64-rmean-k10"
    assert spec.strategy(16)["criterion"] == "mean" and "mean" in spec.strategy(16)["score"]
    assert "criterion" not in parse_method("oracle-hindsight").strategy(16)
    assert parse_method("oracle-hindsight-rmean-e2").config == HindsightConfig(criterion="mean", replicates=2)
    with pytest.raises(ValueError, match="criterion must be one of"):
        HindsightConfig(criterion="max")
    with pytest.raises(ValueError, match="unknown method"):
        parse_method("oracle-hindsight-rmax")
