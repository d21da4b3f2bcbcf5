"""The MetaWorld wrapper (dvac.bench.envs.metaworld_env): seeding, the gymnasium API, truncation, conditions."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest

from bench.env_episodes import ZERO_ACTION, perturbed_episode, run_episode
from dvac.bench.envs import (
    CONDITIONS,
    MAX_PATH_LENGTH,
    TASKS,
    EnvConfig,
    MetaWorldEnv,
    expert_policy,
    make_env,
)
from dvac.bench.envs.metaworld_env import _make_metaworld_env


def test_make_env_validates_its_arguments():
    with pytest.raises(ValueError, match="config"):
        make_env("reach", seed=0)
    with pytest.raises(ValueError, match="seed"):
        make_env(EnvConfig("reach"), seed=-1)


# -- seeding -------------------------------------------------------------------------------------


def test_raw_metaworld_ignores_reset_seed_and_freezes_the_layout():
    """The traps the wrapper exists for (if MetaWorld fixes them, this test says so)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    raw = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["pick-place-v3-goal-observable"]()
    first, _ = raw.reset(seed=1)
    second, _ = raw.reset(seed=2)
    np.testing.assert_array_equal(first, second)  # reset(seed=) is ignored
    raw.seed(1)
    third, _ = raw.reset()
    raw.seed(2)
    fourth, _ = raw.reset()
    np.testing.assert_array_equal(third, fourth)  # and the layout is frozen


def test_same_seed_gives_the_same_layout_different_seeds_differ():
    config = EnvConfig("pick-place")
    env_a, env_b = make_env(config, seed=7), make_env(config, seed=123)
    obs_a, _ = env_a.reset()
    obs_b, _ = env_b.reset(seed=7)  # reset(seed=) overrides make_env's seed
    np.testing.assert_array_equal(obs_a, obs_b)
    again, _ = env_a.reset(seed=7)
    np.testing.assert_array_equal(again, obs_a)

    layouts = [env_a.reset(seed=s)[0] for s in range(6)]
    objects_and_goals = np.array([np.r_[obs[4:7], obs[-3:]] for obs in layouts])
    pairwise = np.linalg.norm(objects_and_goals[:, None] - objects_and_goals[None], axis=-1)
    assert np.all(pairwise[~np.eye(6, dtype=bool)] > 1e-3)  # six distinct layouts


def test_reset_without_seed_continues_the_stream_reproducibly():
    config = EnvConfig("reach")
    env_a, env_b = make_env(config, seed=0), make_env(config, seed=0)
    first_a, first_b = env_a.reset()[0], env_b.reset()[0]
    second_a, second_b = env_a.reset()[0], env_b.reset()[0]
    np.testing.assert_array_equal(first_a, first_b)
    np.testing.assert_array_equal(second_a, second_b)
    assert not np.allclose(first_a[-3:], second_a[-3:])  # a new goal
    assert env_a.episode_seed is None


def test_layout_is_the_same_under_every_condition():
    initial = [make_env(EnvConfig("push", condition=c), seed=5).reset()[1] for c in CONDITIONS]
    for info in initial[1:]:
        np.testing.assert_array_equal(info["observation_clean"], initial[0]["observation_clean"])


def test_env_follows_the_gymnasium_api():
    env = make_env(EnvConfig("reach", max_episode_steps=5), seed=0)
    assert isinstance(env, gymnasium.Env) and isinstance(env, MetaWorldEnv)
    assert env.observation_space.shape == (39,)
    assert env.action_space.shape == (4,)
    obs, info = env.reset(seed=1)
    assert obs.shape == (39,) and obs.dtype == np.float64 and isinstance(info, dict)
    out = env.step(env.action_space.sample())
    assert len(out) == 5
    obs, reward, terminated, truncated, info = out
    assert obs.shape == (39,) and isinstance(reward, float)
    assert isinstance(terminated, bool) and isinstance(truncated, bool)
    for key in ("success", "operating_raw", "perturbed"):
        assert isinstance(info[key], bool), key
    assert info["step"] == 0
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0, 0, 0]))


def test_substep_labelling_leaves_the_physics_unchanged():
    """The wrapper steps MuJoCo one substep at a time (for the phase labels): bit-identical."""
    wrapped = make_env(EnvConfig("drawer-open", max_episode_steps=60), seed=3)
    raw = _make_metaworld_env("drawer-open-v3")
    expert = expert_policy("drawer-open")
    obs_wrapped, _ = wrapped.reset(seed=3)
    raw.seed(3)
    obs_raw, _ = raw.reset()
    np.testing.assert_array_equal(obs_wrapped, obs_raw)
    for _ in range(60):
        action = expert(obs_raw)
        obs_wrapped, *_ = wrapped.step(action)
        obs_raw, *_ = raw.step(action)
        np.testing.assert_array_equal(obs_wrapped, obs_raw)


# -- truncation and termination -----------------------------------------------------------------------


def test_truncates_at_max_episode_steps_and_refuses_to_step_after():
    env = make_env(EnvConfig("reach", max_episode_steps=20), seed=0)
    observations, infos, _ = run_episode(env, lambda obs: ZERO_ACTION)
    assert len(infos) == 20
    summary = infos[-1]["episode_summary"]
    assert summary.truncated and not summary.terminated and summary.length == 20
    with pytest.raises(RuntimeError, match="reset"):
        env.step(ZERO_ACTION)
    env.reset()
    env.step(ZERO_ACTION)  # fine again after a reset


def test_metaworlds_own_500_step_limit_is_handled():
    raw = _make_metaworld_env("reach-v3")
    raw.seed(0)
    raw.reset()
    for _ in range(MAX_PATH_LENGTH - 1):
        raw.step(ZERO_ACTION)
    *_, raw_truncated, _ = raw.step(ZERO_ACTION)
    assert raw_truncated
    with pytest.raises(ValueError):  # MetaWorld's trap: stepping past 500 raises
        raw.step(ZERO_ACTION)

    env = make_env(EnvConfig("reach", max_episode_steps=MAX_PATH_LENGTH), seed=0)
    _, infos, _ = run_episode(env, lambda obs: ZERO_ACTION)
    assert len(infos) == MAX_PATH_LENGTH and infos[-1]["episode_summary"].truncated
    with pytest.raises(RuntimeError, match="truncated at max_episode_steps=500"):
        env.step(ZERO_ACTION)


def test_terminates_on_success_by_default():
    expert = expert_policy("reach")
    env = make_env(EnvConfig("reach", max_episode_steps=200), seed=0)
    _, infos, _ = run_episode(env, expert)
    summary = infos[-1]["episode_summary"]
    assert summary.terminated and summary.success
    assert infos[-1]["success"] and not any(i["success"] for i in infos[:-1])
    assert summary.first_success_step == len(infos) - 1 == summary.length - 1

    env = make_env(EnvConfig("reach", max_episode_steps=200, terminate_on_success=False), seed=0)
    _, infos, _ = run_episode(env, expert)
    assert (
        len(infos) == 200
        and infos[-1]["episode_summary"].first_success_step == summary.first_success_step
    )


# -- conditions -----------------------------------------------------------------------------------


def test_clean_condition_executes_the_clipped_action_and_returns_the_true_state():
    env = make_env(EnvConfig("reach", max_episode_steps=30), seed=2)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-2, 2, size=(30, 4)).astype(np.float32)
    observations, infos, _ = run_episode(env, None, actions=actions)
    for action, obs, info in zip(actions, observations[1:], infos, strict=True):
        np.testing.assert_array_equal(info["executed_action"], np.clip(action, -1, 1))
        np.testing.assert_array_equal(obs, info["observation_clean"])
        assert not info["perturbed"] and info["perturbation"] is None


def test_actuation_noise_is_seeded_gaussian_and_clipped():
    config = EnvConfig(
        "reach", condition="actuation_noise", actuation_noise_std=0.2, max_episode_steps=300
    )
    env = make_env(config, seed=4)
    _, infos, _ = run_episode(env, lambda obs: ZERO_ACTION)
    noise = np.array([i["executed_action"] for i in infos])  # commanded 0: executed = noise
    assert noise.shape == (300, 4)
    assert abs(noise.mean()) < 0.03
    assert noise.std() == pytest.approx(0.2, rel=0.1)
    # Reproducible from the seed, different for another seed.
    _, again, _ = run_episode(env, lambda obs: ZERO_ACTION, seed=4)
    np.testing.assert_array_equal(noise, [i["executed_action"] for i in again])
    _, other, _ = run_episode(env, lambda obs: ZERO_ACTION, seed=5)
    assert not np.allclose(noise, [i["executed_action"] for i in other])
    # Clipped to the action space.
    _, saturated, _ = run_episode(env, lambda obs: np.ones(4, dtype=np.float32))
    executed = np.array([i["executed_action"] for i in saturated])
    assert executed.max() <= 1.0 and executed.min() >= -1.0
    assert np.mean(executed == 1.0) > 0.4  # about half the noise draws are clipped


def test_obs_noise_is_seeded_gaussian_on_top_of_the_true_state():
    config = EnvConfig("reach", condition="obs_noise", obs_noise_std=0.01, max_episode_steps=100)
    env = make_env(config, seed=1)
    observations, infos, _ = run_episode(env, lambda obs: ZERO_ACTION)
    noise = observations[1:] - np.array([i["observation_clean"] for i in infos])
    assert noise.std() == pytest.approx(0.01, rel=0.1)
    assert abs(noise.mean()) < 0.002
    # The true state is the clean env's.
    clean = make_env(EnvConfig("reach", max_episode_steps=100), seed=1)
    clean_observations, _, _ = run_episode(clean, lambda obs: ZERO_ACTION)
    np.testing.assert_array_equal(clean_observations[1:], [i["observation_clean"] for i in infos])


@pytest.mark.slow
def test_every_task_runs_its_expert_under_every_condition():
    """All 50 tasks: the expert runs under every condition, and the perturbation target resolves
    and moves what its kind says (with zero actions nothing touches the object)."""
    perturbed_tasks = 0
    for task in TASKS:
        expert = expert_policy(task)
        for condition in CONDITIONS:
            env = make_env(EnvConfig(task, condition=condition, max_episode_steps=150), seed=0)
            _, infos, _ = run_episode(env, expert)
            summary = infos[-1]["episode_summary"]
            assert summary.operating.shape == summary.operating_raw.shape == (summary.length,)
            env.close()
        env, observations, infos, flagged = perturbed_episode(task, 0, max_episode_steps=30)
        if not flagged:  # e.g. disassemble: the nut cannot leave its peg sideways
            continue
        perturbed_tasks += 1
        (step,) = flagged
        record = infos[step]["perturbation"]
        before, after = observations[step], observations[step + 1]
        moved = after[4:7] - before[4:7] if record["kind"] != "goal" else after[-3:] - before[-3:]
        np.testing.assert_allclose(moved[:2], record["displacement"][:2], atol=5e-3, err_msg=task)
        if record["goal_displaced"]:
            np.testing.assert_allclose(after[-3:] - before[-3:], record["displacement"], atol=1e-9)
    assert perturbed_tasks >= 45


@pytest.mark.parametrize("condition", CONDITIONS)
def test_gymnasium_env_checker_passes(condition):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(
            make_env(EnvConfig("pick-place", condition=condition), seed=0), skip_render_check=True
        )
    # Only the remark that the observation box is unbounded (the noise makes it so).
    assert all("infinity" in str(w.message) for w in caught), [str(w.message) for w in caught]


@pytest.mark.parametrize("task", ["push-v3", "assembly-v3"])
def test_a_copied_compiled_model_steps_exactly_like_a_fresh_compile(task):
    """Envs copy a model compiled once per process instead of compiling the XML each time: the expert's
    trajectory is the same bits as with MetaWorld's own class, and every env owns its model."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    from metaworld.policies import ENV_POLICY_MAP

    def trajectory(env):
        env._freeze_rand_vec, env.seeded_rand_vec = False, True
        env.seed(3)
        obs, _ = env.reset()
        expert, rows = ENV_POLICY_MAP[task](), [obs]
        for _ in range(40):
            obs, reward, *_ = env.step(np.clip(expert.get_action(obs), -1.0, 1.0))
            rows.append(np.append(obs, reward))
        return np.concatenate([np.ravel(r) for r in rows])

    fresh = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"]()
    a, b = _make_metaworld_env(task), _make_metaworld_env(task)
    assert type(a) is not type(fresh) and type(a).__name__ == type(fresh).__name__
    assert np.array_equal(trajectory(a), trajectory(fresh))
    assert a.model is not b.model
    before = b.model.body_pos.copy()
    a.model.body_pos[:] += 1.0
    np.testing.assert_array_equal(b.model.body_pos, before)


def test_an_unexpected_metaworld_class_layout_falls_back_to_compiling():
    from dvac.bench.envs.metaworld_env import _with_model_cache

    class Odd:
        extra = 1

        def __init__(self):
            pass

    class OddGoal(Odd):
        def __init__(self):
            pass

        def other(self):
            pass

    assert _with_model_cache(OddGoal) is OddGoal
