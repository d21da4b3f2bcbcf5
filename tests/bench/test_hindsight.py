"""Simulator snapshots (restored envs continue bit-identically) and the hindsight oracle's choice and costs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import dvac
from dvac.bench.envs import EnvConfig, expert_policy, make_env
from dvac.execution.oracle import HindsightConfig, HindsightOracle, best_candidate
from execution.line_env import LineEnv


def _same(a, b) -> bool:
    """Exact equality of step results (arrays, dicts, dataclass summaries, floats)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if dataclasses.is_dataclass(a):
        return _same(dataclasses.asdict(a), dataclasses.asdict(b))
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


def _rollout(env, obs, policy, steps):
    out = []
    for _ in range(steps):
        result = env.step(policy(obs[None])[0])
        obs = result[0]
        out.append(result)
        if result[2] or result[3]:
            break
    return out


@pytest.mark.parametrize(("task", "condition"), [
    ("push-v3", "clean"),
    ("pick-place-v3", "actuation_noise"),  # its reward reads a live view of MuJoCo memory (init_left_pad)
    ("peg-insert-side-v3", "perturbed"),  # the displacement happens after the snapshot
    ("door-lock-v3", "obs_noise"),  # obj_init_pos is a view of MuJoCo memory too
])
def test_a_restored_env_continues_bit_identically(task, condition):
    extra = {"perturbation_step_range": (20, 40)} if condition == "perturbed" else {}
    config = EnvConfig(task, condition=condition, max_episode_steps=90, **extra)
    expert = expert_policy(task)
    env = make_env(config, seed=0)
    obs, _ = env.reset(seed=7)
    for _ in range(12):
        obs = env.step(expert(obs[None])[0])[0]
    snapshot = env.get_state()
    reference = _rollout(env, obs, expert, 80)
    assert len(reference) > 20
    env.set_state(snapshot)
    again = _rollout(env, obs, expert, 80)
    env.set_state(snapshot)  # a snapshot stays usable
    third = _rollout(env, obs, expert, 80)
    other = make_env(config, seed=0)
    other.reset(seed=123)  # another layout, another episode: all of it must be overwritten
    other.step(np.zeros(4))
    other.set_state(snapshot)
    elsewhere = _rollout(other, obs, expert, 80)
    for run in (again, third, elsewhere):
        assert _same(run, reference)
    if condition == "perturbed":
        assert reference[-1][4]["episode_summary"].perturbation is not None  # the restored schedule fired
    env.close()
    other.close()


def test_a_snapshot_refuses_another_task_and_survives_the_live_episode():
    env = make_env(EnvConfig("reach-v3", max_episode_steps=30), seed=0)
    env.reset(seed=1)
    snapshot = env.get_state()
    physics = snapshot.physics.copy()
    for _ in range(5):
        env.step(np.ones(4))
    np.testing.assert_array_equal(snapshot.physics, physics)  # nothing shared with the live env
    env.set_state(snapshot)
    assert env.elapsed_steps == 0
    other = make_env(EnvConfig("push-v3"), seed=0)
    other.reset(seed=1)
    with pytest.raises(ValueError, match="task"):
        other.set_state(snapshot)
    with pytest.raises(ValueError, match="EnvSnapshot"):
        other.set_state({"qpos": 0})
    env.close()
    other.close()


# --------------------------------------------------------------------------------------- the oracle
class StepPlan:
    """The chunk planned at step 0 is ``first`` (H = 16); every later plan is ``later``; records its noise."""

    chunk_size, action_dim = 16, 1

    def __init__(self, first, later, nfe=3):
        self.first, self.later, self.nfe = np.asarray(first, float), np.asarray(later, float), nfe
        self.noise_steps: list[list[float]] = []

    def predict_chunk(self, obs):
        o = np.asarray(obs["observation"], dtype=np.float64)
        self.noise_steps.append(np.asarray(obs["noise"])[:, 0, 0].tolist())
        plans = np.stack([self.first if t == 0 else self.later for t in o[:, 1]])
        return dvac.ChunkOutput(actions=plans[..., None], nfe=self.nfe)


def drive(first, later, *, goal=np.inf, steps=32, config=None):
    """Run the oracle for ``steps`` steps of a 64-step LineEnv episode."""
    live = LineEnv(goal=goal)
    policy = StepPlan(first, later)
    ex = HindsightOracle(policy, config or HindsightConfig(horizon=16, continuation=4),
                         state_of=lambda env: live.get_state(), make_env=lambda: LineEnv(goal=goal),
                         noise_for=lambda seed, step: np.full((16, 1), 1000.0 * seed + step), num_envs=1, record=True)
    obs = np.array([[0.0, 0.0]])
    for _ in range(steps):
        batch = {"observation": obs, "prev_observation": obs, "noise": np.full((1, 16, 1), float(live.t))}
        o, _, terminated, truncated, _ = live.step(ex.act(batch)[0])
        obs = o[None]
        if terminated or truncated:
            break
    return ex, policy, live


def test_best_candidate_orders_success_then_time_then_reward_then_length():
    assert best_candidate([1, 2, 4], [None, None, None], [3.0, 5.0, 4.0]) == 1
    assert best_candidate([1, 2, 4], [None, 9, None], [3.0, 0.0, 4.0]) == 1  # success beats any reward
    assert best_candidate([1, 2, 4], [7, 3, 3], [0.0, 0.0, 0.0]) == 2  # earlier success, then the larger N
    assert best_candidate([1, 2, 4, 8], [None] * 4, [2.0, 2.0, 2.0, 1.0]) == 2


def test_hindsight_commits_to_the_known_best_candidate_and_charges_only_it():
    # plan 0: +1 for 4 steps, then -1; every later plan: +0.5 each step. Look-ahead of 16 steps, fixed-4 after:
    # N=1: 1 + 7.5, N=2: 2 + 7, N=4: 4 + 6 = 10 (best), N=8: 4 - 4 + 4, N=16: 4 - 12
    ex, policy, live = drive([1.0] * 4 + [-1.0] * 12, [0.5] * 16, steps=12)
    first = ex.records[0]
    assert first.step == 0 and first.n_exec == 4
    assert first.signals["lookahead_reward"] == [8.5, 9.0, 10.0, 4.0, -8.0]
    assert first.signals["lookahead_success_step"] == [None] * 5
    # afterwards every plan is +0.5: all candidates tie, the larger N (16) wins; the live run follows N = 4 then 16
    assert [r.step for r in ex.records] == [0, 4] and ex.exec_lengths[0][0] == 4
    assert live.p == 4.0 + 0.5 * 8
    # costs: 2 committed calls; look-ahead queries at decision 0 (grid of 4 from step 0): N=1 at 1,4,8,12;
    # N=2 at 2,4,8,12; N=4 at 4,8,12; N=8 at 8,12; N=16 none -> 13 rows in 5 calls (steps 1, 2, 4, 8, 12);
    # at decision 4 (grid 8, 12, 16): 13 rows in 5 calls again
    assert ex.policy_calls.tolist() == [2]
    assert ex.queries.tolist() == [2 + 26] and ex.nfe.tolist() == [3 * (2 + 26)]
    assert len(policy.noise_steps) == 2 + 10
    # look-ahead queries use the rollout's noise of (seed, absolute step), shared by the candidates
    lookahead = [n for n in policy.noise_steps if len(n) > 1 or n[0] >= 1000]
    assert all(len(set(n)) == 1 for n in lookahead) and lookahead[0][0] == 5001.0


def test_hindsight_prefers_the_whole_chunk_when_replanning_hurts_and_the_earliest_success():
    ex, _, _ = drive([1.0] * 4 + [0.0] * 12, [-1.0] * 16, steps=16)
    assert ex.records[0].n_exec == 16  # N=16 ends at +4, every replan loses ground
    ex, _, live = drive([1.0] * 2 + [-1.0] * 14, [1.0] * 16, goal=6.0, steps=30)
    # goal 6: N=1 and N=2 reach it first (step 5: 2 + 4 steps of +1), N=2 is the larger of the two
    steps = ex.records[0].signals["lookahead_success_step"]
    assert steps[:2] == [5, 5] and ex.records[0].n_exec == 2
    assert live.p >= 6.0


def test_hindsight_refuses_latency_and_short_chunks():
    ex = HindsightOracle(StepPlan([0.0] * 16, [0.0] * 16), HindsightConfig(horizon=16), state_of=lambda e: None,
                         make_env=LineEnv, noise_for=lambda s, t: np.zeros((16, 1)))
    with pytest.raises(ValueError, match="latency"):
        ex.latency = 2
    with pytest.raises(ValueError, match="HindsightConfig"):
        HindsightOracle(StepPlan([0.0], [0.0]), {"horizon": 16}, state_of=None, make_env=None, noise_for=None)


# ------------------------------------------------------------------------------- in the benchmark
@pytest.fixture(scope="module")
def checkpoint_with_weak(tmp_path_factory):
    """A tiny untrained H = 16 policy of the MetaWorld shapes, with a (different) weak checkpoint beside it."""
    pytest.importorskip("torch")
    from bench.policies import LOOKAHEAD_POLICY, save_shaped_policy
    from dvac.bench.policy import PolicyConfig
    from dvac.bench.train import WEAK_CHECKPOINT_DIR

    config = PolicyConfig(**LOOKAHEAD_POLICY)
    path = tmp_path_factory.mktemp("ckpt") / "policy"
    for seed, where in ((0, path), (1, path / WEAK_CHECKPOINT_DIR)):
        save_shaped_policy(where, config, seed=seed)
    return path


def _records(run_dir, checkpoint, method, seeds, steps=40, condition="clean"):
    from dvac.bench.evaluate import WorkUnit, run_unit
    from dvac.records import read_jsonl
    from dvac.rundir import UnitKey, episodes_path

    unit = WorkUnit(run_dir=str(run_dir), checkpoint=str(checkpoint), task="reach-v3", condition=condition,
                    method=method, seeds=tuple(seeds), env={"max_episode_steps": steps},
                    eval={"num_envs": 2, "num_steps": 3, "tail": 2})
    run_unit(unit)
    return sorted(read_jsonl(episodes_path(run_dir, UnitKey("reach-v3", condition, method))), key=lambda r: r["seed"])


def _trajectory(record):
    return (record["steps"], record["success"], record["exec_lengths"], [t["variance"] for t in record["trace"]
                                                                           if t.get("adopted", True)])


def test_run_unit_runs_the_sampling_methods_with_exact_costs(tmp_path, checkpoint_with_weak):
    seeds = [1_000_000, 1_000_001, 1_000_002]
    fixed = _records(tmp_path, checkpoint_with_weak, "fixed-16", seeds)
    # sample 0 is the single-sample chunk, and a threshold no spread reaches never cuts: fixed-16 exactly
    never_cut = _records(tmp_path, checkpoint_with_weak, "spread-S4-tau1000", seeds)
    assert [_trajectory(r) for r in never_cut] == [_trajectory(r) for r in fixed]
    # the shadow oracle that never finds a divergence above eps adopts only when the chunk runs out: fixed-16
    shadow_never = _records(tmp_path, checkpoint_with_weak, "oracle-shadow-eps1000", seeds)
    assert [_trajectory(r) for r in shadow_never] == [_trajectory(r) for r in fixed]
    for r in shadow_never:
        assert r["nfe"] == 3 * r["steps"] and len(r["trace"]) == r["steps"]

    for method, samples, weak in (("spread-S4-tau0.01", 4, 0), ("spread-S4-elbow", 4, 0), ("bid-N4-n4", 4, 0),
                                  ("bid-N4-n4-fwd", 4, 4)):
        for r in _records(tmp_path, checkpoint_with_weak, method, seeds):
            assert r["nfe"] == 3 * (samples + weak) * r["policy_calls"], method
            assert r["policy_calls"] == len(r["exec_lengths"]) == len(r["trace"])
            key = "spread" if method.startswith("spread") else "coherence"
            assert all(len(t[key]) == (16 if key == "spread" else 4) for t in r["trace"])
    shadow = _records(tmp_path, checkpoint_with_weak, "oracle-shadow-eps0.05", seeds)
    assert all(r["nfe"] == 3 * r["steps"] and r["policy_calls"] <= r["steps"] for r in shadow)


def test_run_unit_runs_the_hindsight_oracle_on_the_first_k_seeds(tmp_path, checkpoint_with_weak):
    seeds = [1_000_000, 1_000_001, 1_000_002]
    records = _records(tmp_path, checkpoint_with_weak, "oracle-hindsight-h16-k2", seeds, steps=24)
    assert [r["seed"] for r in records] == seeds[:2]
    for r in records:
        assert r["policy_calls"] == len(r["exec_lengths"]) == len(r["trace"])
        assert set(r["exec_lengths"][:-1]) <= {1, 2, 4, 8, 16}
        assert r["nfe"] > 3 * r["policy_calls"]  # the look-ahead queries are paid for
        assert all(len(t["lookahead_reward"]) == 5 for t in r["trace"])
        # the committed N of every decision is the best look-ahead candidate
        for t in r["trace"]:
            best = best_candidate([1, 2, 4, 8, 16], t["lookahead_success_step"], t["lookahead_reward"])
            assert [1, 2, 4, 8, 16][best] == t["n_exec"]
    assert len({n for r in records for n in r["exec_lengths"]}) > 1  # it did choose among the candidates


def test_run_unit_runs_the_expected_outcome_oracle_over_fresh_replicates(tmp_path, checkpoint_with_weak):
    from dvac.execution.oracle import expected_candidate

    seeds = [1_000_000, 1_000_001]
    records = _records(tmp_path, checkpoint_with_weak, "oracle-hindsight-h16-e2-k1", seeds, steps=24,
                       condition="actuation_noise")
    assert [r["seed"] for r in records] == seeds[:1]
    (r,) = records
    assert r["strategy"]["replicates"] == 2
    assert r["policy_calls"] == len(r["exec_lengths"]) == len(r["trace"])
    assert r["nfe"] == 3 * r["queries"] and r["queries"] == r["samples"] > r["policy_calls"]
    differ = 0
    for t in r["trace"]:
        assert "lookahead_reward" not in t
        assert np.asarray(t["replicate_reward"]).shape == (2, 5) and len(t["replicate_success_step"]) == 2
        best = expected_candidate([1, 2, 4, 8, 16], t["replicate_success_step"], t["replicate_reward"])
        assert [1, 2, 4, 8, 16][best] == t["n_exec"]
        differ += t["replicate_reward"][0] != t["replicate_reward"][1]
    assert differ == len(r["trace"])  # the two replicates draw their own noise


def test_lookahead_noise_is_fresh_and_keyed():
    from dvac.bench.noise import flow_noise, lookahead_noise

    shape = (16, 4)
    for seed, t, s in ((7, 0, 0), (7, 12, 12), (1_000_000, 12, 20)):
        fresh = lookahead_noise(seed, t, 0, s, shape)
        assert fresh.shape == shape and fresh.dtype == np.float32
        np.testing.assert_array_equal(fresh, lookahead_noise(seed, t, 0, s, shape))  # a function of its key
        for sample in range(4):  # never the rollout's noise of (seed, step), whatever its sample
            assert not np.allclose(fresh, flow_noise(seed, s, shape, sample))
        assert not np.allclose(fresh, lookahead_noise(seed, t, 1, s, shape))  # nor another replicate's
        assert not np.allclose(fresh, lookahead_noise(seed, t + 1, 0, s, shape))  # nor another decision's


def test_reseed_condition_draws_fresh_actuation_noise_from_a_snapshot():
    config = EnvConfig("reach-v3", condition="actuation_noise", max_episode_steps=30)
    env, other = make_env(config, seed=0), make_env(config, seed=0)
    env.reset(seed=3)
    for _ in range(3):
        env.step(np.zeros(4))
    snapshot = env.get_state()
    live = [env.step(np.zeros(4))[4]["executed_action"] for _ in range(3)]

    def continued(key):
        other.set_state(snapshot)
        if key is not None:
            other.reseed_condition(*key)
        return [other.step(np.zeros(4))[4]["executed_action"] for _ in range(3)]

    assert _same(continued(None), live)  # restored: the episode's own noise
    fresh = continued((3, 0))
    assert not any(np.array_equal(a, b) for a, b in zip(fresh, live, strict=True))
    assert _same(continued((3, 0)), fresh)  # reproducible
    assert not _same(continued((3, 1)), fresh)  # another replicate, other noise
    with pytest.raises(ValueError, match="key must be an integer >= 0"):
        other.reseed_condition(-1)
    env.close()
    other.close()


def test_the_weak_weights_enter_the_fingerprint_of_the_forward_bid_only(tmp_path, checkpoint_with_weak):
    from dvac.bench.evaluate import WorkUnit, unit_fingerprint

    def fingerprint(method, checkpoint=checkpoint_with_weak):
        return unit_fingerprint(WorkUnit(run_dir=str(tmp_path), checkpoint=str(checkpoint), task="reach-v3",
                                         condition="clean", method=method, seeds=(1,)))

    assert "weak_weights_sha256" in fingerprint("bid-N4-n4-fwd")["chunk_policy"]  # final weights do not tell
    assert "weak_weights_sha256" not in fingerprint("bid-N4-n4")["chunk_policy"]
    import shutil

    lonely = tmp_path / "no-weak"
    shutil.copytree(checkpoint_with_weak, lonely, ignore=shutil.ignore_patterns("weak"))
    with pytest.raises(ValueError, match="weak checkpoint"):
        fingerprint("bid-N4-n4-fwd", lonely)
