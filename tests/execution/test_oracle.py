"""Shadow oracle: adopts exactly when the scripted plan changes, never on a plan that does not; exact costs.
Hindsight oracle's registry family (its executor is tested in tests/bench/test_hindsight.py)."""

from __future__ import annotations

import numpy as np
import pytest

from dvac.execution import BuildContext, Needs, Simulator, parse_method
from dvac.execution.oracle import HindsightConfig, HindsightFamily, HindsightOracle, ShadowOracle
from execution.scripted import ScriptedPlan, step_obs


def world_plan(change_at=(), horizon=8, shift=1.0):
    """The chunk planned at step s targets s + k at index k (a plan that stays valid as it is executed);
    from each step in ``change_at`` on, every new plan is shifted by a further ``shift`` (the world changed)."""

    def plan(obs):
        s = obs[:, 1:2]
        offset = sum(np.where(s >= c, shift, 0.0) for c in change_at) if change_at else 0.0
        return (s + np.arange(horizon)[None, :] + offset)[..., None]

    return plan


def run(ex, steps):
    return [float(ex.act(step_obs(1, t))[0, 0]) for t in range(steps)]


def test_shadow_oracle_never_replans_a_plan_that_does_not_change():
    ex = ShadowOracle(ScriptedPlan(world_plan(), horizon=8, action_dim=1), eps=0.05, record=True)
    out = run(ex, 20)
    assert out == [float(t) for t in range(20)]
    # adoptions only when the committed chunk runs out (every H = 8 steps); a shadow query every step
    assert [r.step for r in ex.records if r.adopted] == [0, 8, 16]
    assert all(r.signals["shadow_divergence"] == 0.0 for r in ex.records if not r.adopted)
    assert ex.policy_calls.tolist() == [3] and ex.queries.tolist() == [20] and ex.nfe.tolist() == [200]
    assert ex.exec_lengths[0] == [8, 8, 8]  # the last chunk counts what it was queued for (the episode goes on)


def test_shadow_oracle_adopts_exactly_when_the_plan_changes():
    ex = ShadowOracle(ScriptedPlan(world_plan(change_at=(3, 5)), horizon=8, action_dim=1), eps=0.5, record=True)
    out = run(ex, 14)
    assert [r.step for r in ex.records if r.adopted] == [0, 3, 5, 13]
    assert out == [0, 1, 2, 4, 5, 7, 8, 9, 10, 11, 12, 13, 14, 15]
    assert ex.exec_lengths[0] == [3, 2, 8, 8]  # cut by each adoption; the last one still runs
    divergence = [r.signals["shadow_divergence"] for r in ex.records]
    assert divergence[0] is None and divergence[3] == 1.0 and divergence[5] == 1.0 and divergence[4] == 0.0
    assert ex.policy_calls.tolist() == [4] and ex.queries.tolist() == [14] and ex.nfe.tolist() == [140]
    # the threshold is strict: a change of exactly eps is not adopted
    strict = ShadowOracle(ScriptedPlan(world_plan(change_at=(3,), shift=0.5), horizon=8, action_dim=1), eps=0.5)
    run(strict, 8)
    assert strict.policy_calls.tolist() == [1]


def test_shadow_oracle_with_eps_zero_is_fixed_1_and_names():
    ex = parse_method("oracle-shadow-eps0").build_executor(
        ScriptedPlan(world_plan(change_at=tuple(range(1, 10))), horizon=8, action_dim=1), 1)
    run(ex, 10)
    assert ex.policy_calls.tolist() == [10] and ex.exec_lengths[0] == [1] * 9 + [8]
    spec = parse_method("oracle-shadow-eps0.05")
    assert spec.name == "oracle-shadow-eps0.05" and spec.kind == "oracle-shadow"
    assert spec.strategy(16)["deployable"] is False
    with pytest.raises(ValueError, match="unknown method"):
        parse_method("oracle-shadow-eps-1")


def test_shadow_oracle_batches_its_queries_and_keeps_environments_apart():
    def plan(obs):  # environment 1's plan changes at step 4, environment 0's never does
        s, env = obs[:, 1:2], obs[:, 0:1]
        return (s + np.arange(8)[None, :] + np.where((env == 1) & (s >= 4), 2.0, 0.0))[..., None]

    policy = ScriptedPlan(plan, horizon=8, action_dim=1)
    ex = ShadowOracle(policy, eps=0.1, num_envs=2, record=True)
    for t in range(6):
        ex.act(step_obs(2, t))
    assert all(len(c) == 2 for c in policy.calls)  # one batched shadow query per step
    assert [r.step for r in ex.records if r.adopted and r.env_id == 0] == [0]
    assert [r.step for r in ex.records if r.adopted and r.env_id == 1] == [0, 4]


def test_hindsight_family_names_checks_and_needs_the_benchmark():
    spec = parse_method("oracle-hindsight")
    assert spec.name == "oracle-hindsight" and spec.config == HindsightConfig()
    assert parse_method("oracle-hindsight-h24-c2-k10").name == "oracle-hindsight-h24-c2-k10"
    assert parse_method("oracle-hindsight-k10").config.max_seeds == 10
    assert spec.strategy(16)["candidates"] == [1, 2, 4, 8, 16]
    with pytest.raises(ValueError, match="chunk size H=8"):
        spec.check_chunk_size(8)
    with pytest.raises(ValueError, match=r"'oracle-hindsight' needs BuildContext.simulator \(snapshots"):
        spec.build_executor(ScriptedPlan(world_plan(), horizon=16, action_dim=1), 1)
    with pytest.raises(ValueError, match="horizon"):
        HindsightConfig(horizon=8)  # shorter than the longest candidate
    with pytest.raises(ValueError, match="distinct"):
        HindsightConfig(candidates=(1, 1))


def test_hindsight_family_declares_the_simulator_and_builds_with_it():
    assert parse_method("oracle-hindsight").needs == Needs(simulator=True)
    assert parse_method("oracle-hindsight-h16-k3").needs == Needs(simulator=True, max_seeds=3)
    policy, lookahead = ScriptedPlan(world_plan(), horizon=16, action_dim=1), ScriptedPlan(world_plan(), horizon=16, action_dim=1)
    made = []
    sim = Simulator(state_of=lambda env: ("state", env), make_env=lambda: made.append(1), noise_for=lambda seed, step: None,
                    lookahead_policy=lookahead, task_index=3)
    ex = parse_method("oracle-hindsight-h16").build_executor(policy, 2, simulator=sim)
    assert isinstance(ex, HindsightOracle) and ex.num_envs == 2 and ex.config == HindsightConfig(horizon=16)
    assert ex.policy is policy and ex.lookahead_policy is lookahead and ex.task_index == 3
    assert ex.state_of(1) == ("state", 1) and made == []  # look-ahead envs are made at the first decision
    with pytest.raises(ValueError, match="does not simulate inference delay, got latency=2"):
        parse_method("oracle-hindsight-h16").build_executor(policy, 2, simulator=sim, latency=2)
    with pytest.raises(ValueError, match=r"'oracle-hindsight' needs BuildContext.simulator"):  # past the registry too
        HindsightFamily().build(HindsightConfig(), policy, BuildContext(num_envs=1))
