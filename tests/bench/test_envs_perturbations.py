"""The perturbed condition (dvac.bench.envs.perturbations): displacements, their schedule and their checks."""

from __future__ import annotations

import numpy as np
import pytest

from bench.env_episodes import ZERO_ACTION, perturbed_episode, run_episode
from dvac.bench.envs import (
    EnvConfig,
    displace,
    expert_policy,
    make_env,
    penetrates,
    try_perturbation,
)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_perturbation_moves_a_free_object_horizontally_by_the_magnitude(seed):
    env, observations, infos, flagged = perturbed_episode("pick-place", seed)
    assert len(flagged) == 1  # exactly once per episode
    step = flagged[0]
    record = infos[step]["perturbation"]
    assert (
        record == env.perturbation.to_dict() == infos[-1]["episode_summary"].perturbation.to_dict()
    )
    # The gripper stays far away (zero actions), so nothing defers the scheduled step.
    assert record["step"] == record["scheduled_step"] == step and 5 <= step <= 15
    assert record["kind"] == "free_object" and record["body"] == "obj"
    assert not record["goal_displaced"]
    displacement = np.array(record["displacement"])
    assert np.linalg.norm(displacement) == pytest.approx(0.05) and displacement[2] == 0
    before, after = observations[step], observations[step + 1]  # obs before / after that step
    np.testing.assert_allclose(after[4:7] - before[4:7], displacement, atol=1e-3)
    np.testing.assert_array_equal(after[-3:], before[-3:])  # the goal stays
    # At rest before and after: nothing else moves the puck.
    np.testing.assert_allclose(observations[-1][4:7], after[4:7], atol=1e-3)


def test_perturbation_moves_a_fixture_together_with_its_goal():
    env, observations, infos, flagged = perturbed_episode("drawer-open", 3)
    (step,) = flagged
    record = infos[step]["perturbation"]
    assert record["kind"] == "fixture" and record["body"] == "drawer" and record["goal_displaced"]
    displacement = np.array(record["displacement"])
    before, after = observations[step], observations[step + 1]
    np.testing.assert_allclose(after[4:7] - before[4:7], displacement, atol=1e-6)  # the handle
    np.testing.assert_allclose(after[-3:] - before[-3:], displacement, atol=1e-9)  # the goal
    # The next episode with the same seed starts from the unperturbed layout again.
    fresh, _ = make_env(EnvConfig("drawer-open"), seed=3).reset()
    np.testing.assert_array_equal(env.reset(seed=3)[0], fresh)


def test_perturbation_moves_reachs_goal_and_keeps_it_observable():
    for seed in range(4):
        env, observations, infos, flagged = perturbed_episode("reach", seed)
        (step,) = flagged
        record = infos[step]["perturbation"]
        assert record["kind"] == "goal" and record["goal_displaced"]
        before, after = observations[step], observations[step + 1]
        shift = after[-3:] - before[-3:]
        # Exactly the displacement: the goal stayed inside MetaWorld's goal space (not clipped).
        np.testing.assert_allclose(shift, record["displacement"], atol=1e-9)
        goal_space = env.metaworld_env.goal_space
        assert np.all(after[-3:] >= goal_space.low) and np.all(after[-3:] <= goal_space.high)
        np.testing.assert_allclose(after[4:7], before[4:7], atol=1e-4)  # the puck stays


def test_perturbation_is_reproducible_from_the_seed():
    records = [perturbed_episode("push", 11)[2] for _ in range(2)]
    first, second = ([i["perturbation"] for i in r if i["perturbed"]] for r in records)
    assert first == second
    other = [i["perturbation"] for i in perturbed_episode("push", 12)[2] if i["perturbed"]]
    assert other != first


def test_perturbation_waits_while_the_gripper_touches_the_object():
    # Window late in the episode: the expert is holding the puck by then, so the
    # displacement never happens (it would teleport the puck out of the fingers).
    env, _, infos, flagged = perturbed_episode(
        "pick-place",
        0,
        policy=expert_policy("pick-place"),
        perturbation_step_range=(40, 45),
        max_episode_steps=100,
        terminate_on_success=False,
    )
    assert flagged == [] and env.perturbation is None
    assert infos[-1]["episode_summary"].success


def test_open_loop_replay_misses_after_a_perturbation_closed_loop_recovers():
    """What the condition is for: the expert's clean action sequence, replayed open loop,
    succeeds in the clean env (simulation is deterministic) and fails once the puck moved;
    the closed-loop expert still succeeds."""
    expert = expert_policy("pick-place")
    for seed in range(3):
        clean = make_env(EnvConfig("pick-place", max_episode_steps=120), seed=seed)
        _, clean_infos, actions = run_episode(clean, expert)
        assert clean_infos[-1]["success"]
        _, replay_clean, _ = run_episode(clean, None, seed=seed, actions=actions)
        assert replay_clean[-1]["episode_summary"].success

        perturbed = make_env(
            EnvConfig(
                "pick-place",
                condition="perturbed",
                perturbation_step_range=(5, 15),
                max_episode_steps=120,
            ),
            seed=seed,
        )
        _, replay_perturbed, _ = run_episode(perturbed, None, seed=seed, actions=actions)
        assert replay_perturbed[-1]["episode_summary"].perturbation is not None
        assert not replay_perturbed[-1]["episode_summary"].success
        _, closed_loop, _ = run_episode(perturbed, expert, seed=seed)
        assert closed_loop[-1]["episode_summary"].success


# -- the perturbation schedule ----------------------------------------------------------------------


def test_one_event_schedule_makes_the_draws_of_the_single_displacement_condition():
    """draw_schedule(count=1) draws exactly what the condition drew before the schedule was explicit: the
    step, then one direction search (offset, order); the stream continues identically afterwards."""
    from dvac.bench.envs.perturbations import draw_schedule

    for seed in range(20):
        new, old = np.random.default_rng(seed), np.random.default_rng(seed)
        (event,) = draw_schedule(new, 1, (5, 15))
        assert event.index == 0 and event.step == int(old.integers(5, 16))
        assert event.offset == float(old.uniform(0.0, 2.0 * np.pi))
        assert event.order == tuple(int(k) for k in old.permutation(16))
        assert new.uniform() == old.uniform()


def test_several_displacements_happen_at_their_distinct_scheduled_steps():
    env, observations, infos, flagged = perturbed_episode(
        "push", 4, perturbation_count=3, perturbation_step_range=(5, 12)
    )
    schedule = env.perturbation_schedule
    assert [e.index for e in schedule] == [0, 1, 2]
    steps = [e.step for e in schedule]
    assert steps == sorted(set(steps)) and all(5 <= t <= 12 for t in steps)
    assert flagged == steps  # zero actions: nothing defers them
    summary = infos[-1]["episode_summary"]
    assert len(summary.perturbations) == 3 and summary.perturbation == summary.perturbations[0]
    for event, record in zip(schedule, summary.perturbations, strict=True):
        assert record.index == event.index and record.as_scheduled and record.step == event.step
        assert infos[record.step]["perturbation"] == record.to_dict()
        expected = 0.05 * np.array([np.cos(event.angle), np.sin(event.angle)])
        np.testing.assert_allclose(record.displacement[:2], expected, atol=1e-12)
        before, after = observations[record.step], observations[record.step + 1]
        np.testing.assert_allclose(after[4:6] - before[4:6], expected, atol=1e-3)
    assert len({r.displacement for r in summary.perturbations}) == 3


def test_the_schedule_depends_on_the_seed_not_on_the_actions():
    """Zero actions, random actions and the expert on one seed: the same drawn schedule; the displacements
    applied are the same wherever they happened as scheduled (the gripper never touched the puck then)."""
    config = {"perturbation_count": 2, "perturbation_step_range": (5, 20)}
    rng = np.random.default_rng(0)
    policies = {
        "zero": lambda obs: ZERO_ACTION,
        "random": lambda obs: rng.uniform(-1, 1, 4).astype(np.float32),
        "expert": expert_policy("push"),
    }
    for seed in (0, 7):
        runs = {name: perturbed_episode("push", seed, policy=policy, **config) for name, policy in policies.items()}
        schedules = {name: run[0].perturbation_schedule for name, run in runs.items()}
        assert schedules["zero"] == schedules["random"] == schedules["expert"]
        records = {name: run[2][-1]["episode_summary"].perturbations for name, run in runs.items()}
        assert all(r.as_scheduled for r in records["zero"]) and len(records["zero"]) == 2
        for name in ("random", "expert"):
            for record, reference in zip(records[name], records["zero"], strict=True):
                if record.as_scheduled:
                    assert record == reference
    other = perturbed_episode("push", 8, **config)[0].perturbation_schedule
    assert other != schedules["zero"]


def test_while_operating_waits_for_an_operating_step():
    """The displacement fires at the first step from its scheduled one whose previous step was OPERATING and at
    whose start the gripper does not touch the drawer (the physical check still holds)."""
    expert = expert_policy("drawer-open")
    config = EnvConfig("drawer-open", condition="perturbed", perturbation_step_range=(5, 40), max_episode_steps=150,
                       perturbation_while_operating=True)
    env = make_env(config, seed=0)
    obs, _ = env.reset(seed=0)
    (event,) = env.perturbation_schedule
    labels, touching, fired = [], [], []
    for t in range(150):
        touching.append(env.labeler.gripper_touches(env.metaworld_env.data, env._target.geom_mask))
        obs, _, terminated, truncated, info = env.step(expert(obs))
        labels.append(info["operating_raw"])
        if info["perturbed"]:
            fired.append(t)
        if terminated or truncated:
            break
    eligible = [t for t in range(event.step, len(labels)) if labels[t - 1] and not touching[t]]
    assert fired == eligible[:1] and fired[0] > event.step  # the approach is MOVING: it waited
    assert env.perturbation.scheduled_step == event.step
    # Zero actions never operate: no displacement at all.
    env, _, _, flagged = perturbed_episode("drawer-open", 0, perturbation_while_operating=True)
    assert flagged == [] and env.perturbations == ()


def test_perturbation_rejects_directions_that_would_penetrate_the_gripper():
    env = make_env(EnvConfig("pick-place", condition="perturbed"), seed=0)
    env.reset()
    mw = env.metaworld_env
    target = env._target
    pad = mw.data.geom("rightpad_geom").xpos.copy()
    qpos, qvel = mw.data.qpos.copy(), mw.data.qvel.copy()
    qpos[target.qpos_address : target.qpos_address + 3] = pad - [0.05, 0.0, 0.0]
    mw.set_state(qpos, qvel)  # the puck floats 5 cm from a finger pad, along -x
    assert not env.labeler.gripper_touches(mw.data, target.geom_mask)
    # Control: the +x displacement puts the puck into the pad, and the check sees it.
    undo = displace(mw, target, np.array([0.05, 0.0, 0.0]))
    assert penetrates(mw, env.labeler, target)
    undo()
    assert not penetrates(mw, env.labeler, target)
    for trial in range(20):
        rng = np.random.default_rng(trial)
        record = try_perturbation(
            mw, env.labeler, target, rng, magnitude=0.05, step=0, scheduled_step=0
        )
        assert record is not None and not penetrates(mw, env.labeler, target)
        direction = np.array(record.displacement[:2]) / 0.05
        assert direction[0] < np.cos(np.radians(20))  # never (close to) straight into the pad
        mw.set_state(qpos, qvel)
