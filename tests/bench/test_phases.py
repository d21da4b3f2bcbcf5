"""Phase labels: the pure smoothing function against a brute-force oracle, and the simulator-state
labeler on scripted-expert rollouts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dvac.bench.phases import (
    ROLE_CONSTRAINED_OBJECT,
    ROLE_FREE_OBJECT,
    ROLE_GRIPPER,
    ROLE_ROBOT,
    ROLE_STATIC,
    PhaseLabeler,
    classify_bodies,
    phase_segments,
    smooth_phase_labels,
)

# -- smooth_phase_labels on hand-made arrays ----------------------------------------------------


def _labels(text: str) -> np.ndarray:
    """'..##.' -> [F, F, T, T, F]."""
    return np.array([c == "#" for c in text], dtype=bool)


@pytest.mark.parametrize(
    ("raw", "gap", "widen", "expected"),
    [
        # An interior gap of exactly `gap` MOVING steps is filled; one step longer is not.
        ("#.....#", 5, 0, "#######"),
        ("#......#", 5, 0, "#......#"),
        # Leading and trailing MOVING runs are not gaps (no OPERATING on both sides).
        ("..#.#..", 5, 0, "..###.."),
        # Widening by 2 on both sides, clipped at the episode's ends.
        ("#......", 0, 2, "###...."),
        ("...#...", 0, 2, ".#####."),
        ("......#", 0, 2, "....###"),
        # Fill first, then widen: the filled run is widened as a whole.
        ("....#..#....", 2, 1, "...######..."),
        # Nothing to do.
        ("......", 5, 2, "......"),
        ("", 5, 2, ""),
        ("#.#", 0, 0, "#.#"),
    ],
)
def test_smooth_phase_labels_examples(raw, gap, widen, expected):
    out = smooth_phase_labels(_labels(raw), gap=gap, widen=widen)
    assert out.dtype == np.bool_
    np.testing.assert_array_equal(out, _labels(expected))


def test_smooth_phase_labels_defaults_are_gap5_widen2():
    raw = _labels("..#.....#..........#......#..")
    np.testing.assert_array_equal(
        smooth_phase_labels(raw), smooth_phase_labels(raw, gap=5, widen=2)
    )
    # gap 5 joins the first pair, but the second pair is 6 apart.
    assert phase_segments(smooth_phase_labels(raw)) == [(0, 11), (17, 22), (24, 29)]


def test_smooth_phase_labels_does_not_mutate_and_accepts_01_ints():
    raw = _labels("#...#")
    copy = raw.copy()
    smooth_phase_labels(raw)
    np.testing.assert_array_equal(raw, copy)
    np.testing.assert_array_equal(
        smooth_phase_labels(np.array([1, 0, 0, 0, 1])), smooth_phase_labels(raw)
    )


@pytest.mark.parametrize(
    ("raw", "kwargs", "needle"),
    [
        (np.zeros((2, 3), dtype=bool), {}, "1-D"),
        (np.array([0.0, 0.5]), {}, "boolean"),
        (np.zeros(3, dtype=bool), {"gap": -1}, "gap"),
        (np.zeros(3, dtype=bool), {"widen": 1.5}, "widen"),
        (np.zeros(3, dtype=bool), {"gap": True}, "gap"),
    ],
)
def test_smooth_phase_labels_rejects_bad_input(raw, kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        smooth_phase_labels(raw, **kwargs)


def _smooth_oracle(raw: np.ndarray, gap: int, widen: int) -> np.ndarray:
    """Brute force: a MOVING step is filled when the nearest OPERATING steps on *both* sides exist
    and the MOVING run between them is at most `gap` long; then step i is OPERATING when any step
    within `widen` of it is."""
    n = len(raw)
    filled = raw.copy()
    for i in range(n):
        if raw[i]:
            continue
        left = [j for j in range(i) if raw[j]]
        right = [j for j in range(i + 1, n) if raw[j]]
        if left and right and (right[0] - left[-1] - 1) <= gap:
            filled[i] = True
    return np.array([filled[max(0, i - widen) : i + widen + 1].any() for i in range(n)], dtype=bool)


@settings(max_examples=200, deadline=None)
@given(
    raw=st.lists(st.booleans(), max_size=40),
    gap=st.integers(min_value=0, max_value=7),
    widen=st.integers(min_value=0, max_value=4),
)
def test_smooth_phase_labels_matches_brute_force(raw, gap, widen):
    raw = np.array(raw, dtype=bool)
    out = smooth_phase_labels(raw, gap=gap, widen=widen)
    np.testing.assert_array_equal(out, _smooth_oracle(raw, gap, widen))
    assert np.all(out[raw])  # smoothing never removes an OPERATING step


def test_phase_segments():
    assert phase_segments(_labels("")) == []
    assert phase_segments(_labels("....")) == []
    assert phase_segments(_labels("##..#.###")) == [(0, 2), (4, 5), (6, 9)]
    with pytest.raises(ValueError, match="1-D"):
        phase_segments(np.zeros((2, 2)))


# -- body classification ------------------------------------------------------------------------


def _metaworld(task: str):
    from dvac.bench.envs import EnvConfig, make_env

    return make_env(EnvConfig(task), seed=0).metaworld_env


def test_classify_bodies_pick_place():
    mw = _metaworld("pick-place")
    model = mw.model
    role, free_owner = classify_bodies(model)

    def of(name):
        return role[model.body(name).id]

    for gripper in ("right_hand", "hand", "rightclaw", "rightpad", "leftclaw", "leftpad"):
        assert of(gripper) == ROLE_GRIPPER, gripper
    assert of("right_l3") == ROLE_ROBOT
    assert of("mocap") == ROLE_ROBOT
    assert of("tablelink") == ROLE_STATIC
    assert role[0] == ROLE_STATIC  # the world body (floor)
    obj = model.body("obj").id
    assert role[obj] == ROLE_FREE_OBJECT and free_owner[obj] == obj
    assert np.all(free_owner[role != ROLE_FREE_OBJECT] == -1)


def test_classify_bodies_drawer_is_constrained():
    model = _metaworld("drawer-open").model
    role, _ = classify_bodies(model)
    drawer_bodies = np.asarray(model.body_rootid) == model.body("drawer").id
    assert drawer_bodies.sum() >= 2
    assert np.all(role[drawer_bodies] == ROLE_CONSTRAINED_OBJECT)


def test_phase_labeler_validates_arguments():
    model = _metaworld("reach").model
    with pytest.raises(ValueError, match="opening_change_threshold"):
        PhaseLabeler(model, opening_change_threshold=0.0)
    with pytest.raises(ValueError, match="near_object_distance"):
        PhaseLabeler(model, near_object_distance=-1.0)


def test_gripper_opening_matches_metaworld_observation():
    from dvac.bench.envs import EnvConfig, expert_policy, make_env

    env = make_env(EnvConfig("pick-place", max_episode_steps=40), seed=3)
    expert = expert_policy("pick-place")
    obs, _ = env.reset()
    for _ in range(40):
        obs, _, terminated, truncated, info = env.step(expert(obs))
        # obs[3] is MetaWorld's gripper feature: the same quantity as the labeler's opening.
        assert env.labeler.gripper_opening(env.metaworld_env.data) == pytest.approx(
            info["observation_clean"][3], abs=1e-9
        )
        if terminated or truncated:
            break


# -- the labeler on scripted-expert rollouts -----------------------------------------------------


def _expert_rollout(task: str, seed: int, max_steps: int, probe=None):
    """Expert episode that runs on after success.

    Returns the env, the per-step infos, ``probe(env)`` after every step (when given) and the
    episode summary.
    """
    from dvac.bench.envs import EnvConfig, expert_policy, make_env

    env = make_env(
        EnvConfig(task, max_episode_steps=max_steps, terminate_on_success=False), seed=seed
    )
    expert = expert_policy(task)
    obs, _ = env.reset()
    infos, probes = [], []
    while True:
        obs, _, terminated, truncated, info = env.step(expert(obs))
        infos.append(info)
        if probe is not None:
            probes.append(probe(env))
        if terminated or truncated:
            return env, infos, probes, info["episode_summary"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reach_has_no_operating_steps(seed):
    _, _, _, summary = _expert_rollout("reach", seed, 80)
    assert summary.success
    assert not summary.operating_raw.any()
    assert not summary.operating.any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pick_place_has_one_operating_segment_around_the_grasp(seed):
    _, infos, _, summary = _expert_rollout("pick-place", seed, 90)
    assert summary.success
    segments = phase_segments(summary.operating)
    assert len(segments) == 1, segments
    start, stop = segments[0]
    # The grasp: the first step at which the fingers close by more than 1 mm.
    opening = np.array([i["observation_clean"][3] for i in infos])
    closing = np.flatnonzero(np.diff(np.r_[opening[0], opening]) < -0.01)
    assert closing.size > 0
    assert start <= closing[0] < stop
    # Carrying the lifted puck to the goal is MOVING: the segment ends well before the success.
    assert summary.first_success_step >= stop + 3
    assert not summary.operating[summary.first_success_step :].any()


@pytest.mark.parametrize("seed", [0, 1])
def test_drawer_motion_is_operating(seed):
    def drawer_speed(env):
        model, data = env.metaworld_env.model, env.metaworld_env.data
        return abs(data.qvel[model.joint("goal_slidey").dofadr[0]])

    _, _, speeds, summary = _expert_rollout("drawer-open", seed, 110, probe=drawer_speed)
    assert summary.success
    # The drawer only moves because the gripper pulls it: every step at which its slide joint
    # moves must be OPERATING after smoothing (the contacts flicker while pulling).
    moving = np.array(speeds) > 1e-2
    assert moving.sum() >= 10
    assert np.all(summary.operating[moving])
    # ...and the long approach before it is MOVING.
    assert not summary.operating[: np.flatnonzero(moving)[0] - 10].any()


@pytest.mark.parametrize(
    ("task", "rule1", "rule2", "rule3"),
    [("pick-place", False, True, True), ("drawer-open", True, False, False)],
)
def test_labeler_rules_fire_for_the_expected_contacts(task, rule1, rule2, rule3):
    """Pick-place has no constrained object, so rule 1 never fires; grasping on the table fires
    rule 2 (the puck touches gripper and table) and closing fires rule 3. Drawer-open touches
    only a constrained object (rule 1) and its expert keeps the gripper still near the handle."""

    labeler = None

    def label(env):
        nonlocal labeler
        mw = env.metaworld_env
        if labeler is None:  # first call: after step 0; a labeler that saw no reset
            labeler = PhaseLabeler(mw.model)
        return labeler.label(mw.data, mw._get_pos_objects())

    _, _, phases, summary = _expert_rollout(task, 0, 100, probe=label)
    assert any(p.touching_constrained for p in phases) == rule1
    assert any(p.engaging_free_object for p in phases) == rule2
    assert any(p.actuating_near_object for p in phases) == rule3
    for p in phases:
        assert p.operating == (
            p.touching_constrained or p.engaging_free_object or p.actuating_near_object
        )
    # This labeler saw only the end of each control step, the env's labeler every physics
    # substep too: it can only find more contacts (step 0 aside: no previous opening here).
    end_of_step = np.array([p.operating for p in phases])
    assert np.all(summary.operating_raw[1:] >= end_of_step[1:])
    if task == "drawer-open":  # the handle is hit between control steps (see observe_substep)
        assert np.any(summary.operating_raw & ~end_of_step)


def test_object_in_mid_air_away_from_everything_is_not_operating():
    from dvac.bench.envs import EnvConfig, make_env

    env = make_env(EnvConfig("pick-place"), seed=0)
    env.reset()
    mw = env.metaworld_env
    qpos, qvel = mw.data.qpos.copy(), mw.data.qvel.copy()
    adr = mw.model.jnt_qposadr[mw.model.body("obj").jntadr[0]]
    qpos[adr : adr + 3] = [0.3, 0.8, 0.4]  # far from the gripper, the table and everything
    mw.set_state(qpos, qvel)
    labeler = PhaseLabeler(mw.model)
    labeler.reset(mw.data)
    phase = labeler.label(mw.data, mw._get_pos_objects())
    assert not phase.operating
    assert not (phase.touching_constrained or phase.engaging_free_object)
    assert mw.data.ncon == 0
