"""The expected-outcome hindsight oracle (``oracle-hindsight-e<R>``): each candidate judged over R replicates of
fresh flow noise and a fresh condition RNG. Its name, its refusals, its reproducibility, its criterion (checked
against an independent computation on the recorded per-replicate outcomes), its agreement with the realized
oracle where nothing is random, and that its noise is not the rollout's."""

from __future__ import annotations

import numpy as np
import pytest

import dvac
from dvac.execution import Needs, Simulator, parse_method
from dvac.execution.oracle import (
    HindsightConfig,
    HindsightOracle,
    best_candidate,
    expected_candidate,
    expected_scores,
)
from execution.line_env import LineEnv

CANDIDATES = [1, 2, 4, 8, 16]


class NoisyLineEnv(LineEnv):
    """LineEnv with actuation noise: p += a[0] + sigma * e, e from the env's own condition RNG; the snapshot is
    (p, t, layout seed, RNG state), so a restored copy replays the episode's noise unless it is reseeded."""

    def __init__(self, goal=np.inf, sigma=0.0, seed=5):
        super().__init__(goal=goal)
        self.sigma, self.episode_seed = sigma, seed
        self.rng = np.random.default_rng([seed, 11])

    def get_state(self):
        return (self.p, self.t, self.episode_seed, self.rng.bit_generator.state)

    def set_state(self, state):
        self.p, self.t, self.episode_seed, rng_state = state
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = rng_state

    def step(self, action):
        return super().step([float(action[0]) + self.sigma * float(self.rng.standard_normal())])


def reseed(env, decision_step, replicate):
    env.rng = np.random.default_rng([env.episode_seed, decision_step, replicate, 99])


def rollout_noise(seed, step):
    return np.full((16, 1), 1000.0 * seed + step)


def realized_noise(seed, step):
    """The rollout's noise of (seed, step) in the driven episodes: standard normal, as the benchmark's."""
    return np.random.default_rng([seed, step, 3]).standard_normal((16, 1))


def fresh_noise(seed, decision_step, replicate, step):
    """Fresh noise of a replicate: a standard normal stream of the whole key (as the benchmark's)."""
    return np.random.default_rng([seed, decision_step, replicate, step, 7]).standard_normal((16, 1))


class NoisePlan:
    """Plan = ``base`` + ``scale`` * noise (H = 16; ``base`` by default +0.5 for 4 steps, then -0.5: replanning
    often pays, and the noise decides by how much); records the noise rows of every call."""

    chunk_size, action_dim = 16, 1

    def __init__(self, base=None, scale=1.0, nfe=3):
        self.base = np.r_[np.full(4, 0.5), np.full(12, -0.5)][:, None] if base is None else base
        self.scale, self.nfe = scale, nfe
        self.noise: list[np.ndarray] = []

    def predict_chunk(self, obs):
        noise = np.asarray(obs["noise"], dtype=np.float64)
        self.noise.append(noise[:, :, 0].copy())
        return dvac.ChunkOutput(actions=self.base + self.scale * noise, nfe=self.nfe)


class StepPlan:
    """Noise-free: the chunk planned at step 0 is ``first``, every later one ``later`` (H = 16)."""

    chunk_size, action_dim = 16, 1

    def __init__(self, first, later, nfe=3):
        self.first, self.later, self.nfe = np.asarray(first, float), np.asarray(later, float), nfe

    def predict_chunk(self, obs):
        o = np.asarray(obs["observation"], dtype=np.float64)
        plans = np.stack([self.first if t == 0 else self.later for t in o[:, 1]])
        return dvac.ChunkOutput(actions=plans[..., None], nfe=self.nfe)


def drive(policy, config, *, seeds=(5,), goal=np.inf, sigma=0.0, steps=24):
    """Run the oracle on len(seeds) NoisyLineEnv episodes side by side; (executor, live envs)."""
    live = [NoisyLineEnv(goal=goal, sigma=sigma, seed=s) for s in seeds]
    ex = HindsightOracle(policy, config, state_of=lambda env: live[env].get_state(),
                         make_env=lambda: NoisyLineEnv(goal=goal, sigma=sigma), noise_for=realized_noise,
                         replicate_noise_for=fresh_noise, reseed_lookahead=reseed, num_envs=len(seeds), record=True)
    ex.reset(seeds=list(seeds))
    obs = np.zeros((len(seeds), 2))
    running = list(range(len(seeds)))
    for _ in range(steps):
        if not running:
            break
        ids = np.asarray(running)
        batch = {"observation": obs[ids], "prev_observation": obs[ids],
                 "noise": np.stack([realized_noise(seeds[e], live[e].t) for e in ids])}
        actions = ex.act(batch, env_ids=ids)
        for j, e in enumerate(ids):
            o, _, terminated, truncated, _ = live[e].step(actions[j])
            obs[e] = o
            if terminated or truncated:
                running.remove(int(e))
    return ex, live


def decisions(ex, env=None):
    return [(r.env_id, r.step, r.n_exec, r.signals) for r in ex.records if env is None or r.env_id == env]


# ----------------------------------------------------------------------------------------- the name
def test_the_family_names_the_expected_oracle_and_keeps_the_realized_strategy_as_it_was():
    spec = parse_method("oracle-hindsight-e8-k10")
    assert spec.kind == "oracle-hindsight" and spec.config == HindsightConfig(replicates=8, max_seeds=10)
    assert spec.name == "oracle-hindsight-e8-k10"
    assert parse_method("oracle-hindsight-h16-c2-e1-k1").name == "oracle-hindsight-h16-c2-e1-k1"
    assert spec.needs == Needs(simulator=True, max_seeds=10)
    strategy = spec.strategy(16)
    assert strategy["replicates"] == 8 and "fresh" in strategy["noise"]
    assert "replicates" not in parse_method("oracle-hindsight-k10").strategy(16)  # the realized fingerprint
    assert parse_method("oracle-hindsight-k10").config.replicates is None
    with pytest.raises(ValueError, match="replicates must be an integer >= 1, got replicates=0"):
        parse_method("oracle-hindsight-e0")
    with pytest.raises(ValueError, match="unknown method"):
        parse_method("oracle-hindsight-k10-e8")  # one order of options, as for -h, -c and -k


def test_the_expected_oracle_refuses_a_simulator_without_fresh_noise():
    policy = NoisePlan()
    plain = Simulator(state_of=lambda env: None, make_env=LineEnv, noise_for=rollout_noise)
    with pytest.raises(ValueError, match=r"'oracle-hindsight-h16-e2' needs Simulator.replicate_noise_for"):
        parse_method("oracle-hindsight-h16-e2").build_executor(policy, 1, simulator=plain)
    with pytest.raises(ValueError, match="replicates=2 needs replicate_noise_for and reseed_lookahead"):
        HindsightOracle(policy, HindsightConfig(horizon=16, replicates=2), state_of=lambda env: None,
                        make_env=LineEnv, noise_for=rollout_noise, replicate_noise_for=fresh_noise)
    full = Simulator(state_of=lambda env: None, make_env=LineEnv, noise_for=rollout_noise,
                     replicate_noise_for=fresh_noise, reseed_lookahead=reseed)
    ex = parse_method("oracle-hindsight-h16-e2").build_executor(policy, 1, simulator=full)
    assert ex.replicate_noise_for is fresh_noise and ex.reseed_lookahead is reseed
    with pytest.raises(ValueError, match="does not simulate inference delay, got latency=1"):
        parse_method("oracle-hindsight-h16-e2").check_latency(16, 1)


def test_expected_scores_and_candidate():
    # 2 replicates x 3 candidates: N=1 succeeds in one replicate, N=2 in both (steps 4 and 6), N=4 never
    steps = [[3, 4, None], [None, 6, None]]
    rate, mean_step, mean_reward = expected_scores(steps, [[1.0, 2.0, 9.0], [0.0, 2.0, 9.0]])
    assert rate.tolist() == [0.5, 1.0, 0.0] and mean_step.tolist() == [3.0, 5.0, 0.0]
    assert mean_reward.tolist() == [0.5, 2.0, 9.0]
    assert expected_candidate([1, 2, 4], steps, [[1.0, 2.0, 9.0], [0.0, 2.0, 9.0]]) == 1
    # one replicate: exactly the realized criterion
    for s, r in (([None, 9, None], [3.0, 0.0, 4.0]), ([7, 3, 3], [0.0, 0.0, 0.0]), ([None] * 3, [2.0, 2.0, 1.0])):
        assert expected_candidate([1, 2, 4], [s], [r]) == best_candidate([1, 2, 4], s, r)
    with pytest.raises(ValueError, match="success_step must be"):
        expected_scores([[None, 1]], [[0.0, 0.0, 0.0]])


# ----------------------------------------------------------------------------------------- the oracle
def test_the_expected_oracle_is_reproducible_and_independent_of_its_batch():
    config = HindsightConfig(horizon=16, continuation=4, replicates=3)
    first, _ = drive(NoisePlan(), config, seeds=(5, 6), sigma=0.3)
    again, _ = drive(NoisePlan(), config, seeds=(5, 6), sigma=0.3)
    alone, _ = drive(NoisePlan(), config, seeds=(6,), sigma=0.3)
    assert len(first.records) > 4 and decisions(first) == decisions(again)
    assert [d[1:] for d in decisions(first, env=1)] == [d[1:] for d in decisions(alone)]  # env 1 alone: the same
    for r in first.records:
        assert np.asarray(r.signals["replicate_reward"]).shape == (3, 5)
        assert len(r.signals["replicate_success_step"]) == 3
        assert "lookahead_reward" not in r.signals


def test_the_choice_is_the_argmax_of_the_mean_score_over_replicates():
    ex, _ = drive(NoisePlan(scale=1.0), HindsightConfig(horizon=16, continuation=4, replicates=4),
                  goal=3.0, sigma=0.5, steps=40)
    disagree = 0
    for r in ex.records:
        succeeded = np.array([[s is not None for s in row] for row in r.signals["replicate_success_step"]])
        step = np.array([[np.nan if s is None else s for s in row] for row in r.signals["replicate_success_step"]],
                        dtype=float)
        reward = np.asarray(r.signals["replicate_reward"], dtype=float)
        rate = succeeded.mean(axis=0)
        mean_step = np.array([step[succeeded[:, c], c].mean() if succeeded[:, c].any() else 0.0 for c in range(5)])
        order = np.lexsort((np.asarray(CANDIDATES), reward.mean(axis=0), -mean_step, rate))  # last key first
        assert r.n_exec == CANDIDATES[order[-1]]
        per_replicate = {CANDIDATES[best_candidate(CANDIDATES, s, w)]
                         for s, w in zip(r.signals["replicate_success_step"], reward.tolist(), strict=True)}
        disagree += len(per_replicate) > 1
    assert disagree > 0  # the replicates really differ: the mean is not one replicate's choice
    assert any(s is not None for r in ex.records for row in r.signals["replicate_success_step"] for s in row)
    # costs: every look-ahead row of every replicate is a query of 3 NFE; only committed calls count as calls
    assert ex.policy_calls.tolist() == [len(ex.records)]
    assert ex.nfe.tolist() == [3 * int(ex.queries[0])] and ex.samples.tolist() == ex.queries.tolist()


@pytest.mark.parametrize(("first", "later", "goal"), [
    ([1.0] * 4 + [-1.0] * 12, [0.5] * 16, np.inf),
    ([1.0] * 2 + [-1.0] * 14, [1.0] * 16, 6.0),
])
def test_without_randomness_the_expected_oracle_chooses_what_the_realized_one_chooses(first, later, goal):
    realized, live_r = drive(StepPlan(first, later), HindsightConfig(horizon=16, continuation=4), goal=goal)
    expected, live_e = drive(StepPlan(first, later), HindsightConfig(horizon=16, continuation=4, replicates=3),
                             goal=goal)
    assert [(r.step, r.n_exec) for r in expected.records] == [(r.step, r.n_exec) for r in realized.records]
    assert (live_e[0].p, live_e[0].t) == (live_r[0].p, live_r[0].t)
    for a, b in zip(realized.records, expected.records, strict=True):
        assert b.signals["replicate_reward"] == [a.signals["lookahead_reward"]] * 3
        assert b.signals["replicate_success_step"] == [a.signals["lookahead_success_step"]] * 3
    # R times the realized look-ahead's queries, plus the same committed calls
    calls = int(realized.policy_calls[0])
    assert int(expected.queries[0]) - calls == 3 * (int(realized.queries[0]) - calls)


def test_replicate_noise_is_fresh_not_the_rollouts():
    reseeded: list[tuple[int, int]] = []
    policy = NoisePlan(scale=0.0)  # the plan ignores its noise; the recorded noise tells which stream fed it
    live = NoisyLineEnv(sigma=0.2, seed=5)

    def reseed_and_log(env, decision_step, replicate):
        reseeded.append((decision_step, replicate))
        reseed(env, decision_step, replicate)

    ex = HindsightOracle(policy, HindsightConfig(horizon=16, continuation=4, replicates=2),
                         state_of=lambda env: live.get_state(), make_env=lambda: NoisyLineEnv(sigma=0.2),
                         noise_for=rollout_noise, replicate_noise_for=fresh_noise, reseed_lookahead=reseed_and_log)
    ex.reset(seeds=[5])
    batch = {"observation": np.zeros((1, 2)), "prev_observation": np.zeros((1, 2)), "noise": rollout_noise(5, 0)[None]}
    ex.act(batch)
    assert reseeded == [(0, 0)] * 5 + [(0, 1)] * 5  # every look-ahead env, before its replicate runs
    committed, lookahead = policy.noise[0], policy.noise[1:]
    assert np.array_equal(committed, rollout_noise(5, 0)[None, :, 0])
    rollout_values = {1000.0 * 5 + s for s in range(64)}
    assert lookahead and not any(set(rows.ravel()) & rollout_values for rows in lookahead)
    # each look-ahead row got its replicate's fresh noise of (seed, decision step, replicate, step)
    first_query = lookahead[0]  # at step 1: the N=1 candidate of each replicate
    assert first_query.shape == (2, 16)
    for replicate, row in enumerate(first_query):
        np.testing.assert_array_equal(row, fresh_noise(5, 0, replicate, 1)[:, 0].astype(np.float32))
    assert not np.array_equal(first_query[0], first_query[1])
