"""Multimodal scripted experts (dvac.bench.envs.modes): the mode draw, the detours, and collect(..., modes=K)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dvac.bench import data as D
from dvac.bench.envs import EnvConfig, make_env
from dvac.bench.envs.modes import DETOUR_OFFSET_M, MODE_TASKS, ModalExpert, mode_names, mode_of_seed
from dvac.bench.pipeline import prepare_data
from dvac.bench.presets import BenchPreset
from dvac.cli import main


@pytest.fixture(scope="module")
def reach_k2(tmp_path_factory):
    """Four two-mode DART demonstrations of reach (the fastest task with modes)."""
    out = tmp_path_factory.mktemp("data") / "reach-k2"
    D.collect("reach", 4, seed=10, out_dir=out, action_noise_std=0.1, modes=2)
    return out


def test_the_mode_is_a_deterministic_equal_chance_draw_from_the_seed():
    draws = np.array([mode_of_seed(s, 2) for s in range(4000)])
    assert set(draws.tolist()) == {0, 1}
    assert abs(draws.mean() - 0.5) < 0.03  # 4000 fair draws: sd 0.008
    three = np.bincount([mode_of_seed(s, 3) for s in range(3000)], minlength=3) / 3000
    assert np.all(np.abs(three - 1 / 3) < 0.03)
    assert [mode_of_seed(s, 2) for s in range(50)] == [mode_of_seed(s, 2) for s in range(50)]
    assert all(mode_of_seed(s, 1) == 0 for s in range(20))
    assert mode_names(1) == ("expert",) and mode_names(2) == ("left", "right")


def _clean_rollout(task, seed, mode, num_modes=3):
    env = make_env(EnvConfig(task, terminate_on_success=False), seed=seed)
    expert = ModalExpert(task, num_modes)
    obs, _ = env.reset(seed=seed)
    expert.begin_episode(seed, mode)
    hands, success = [], False
    for _ in range(200):
        hands.append(obs[:3].copy())
        obs, _, _, _, info = env.step(expert(obs))
        if info["success"]:
            success = True
            break
    env.close()
    return np.asarray(hands), expert.choice_window, success


def test_left_and_right_detours_part_by_twice_the_offset_and_both_succeed():
    left, window_l, ok_l = _clean_rollout("reach", 3, 0)
    right, window_r, ok_r = _clean_rollout("reach", 3, 1)
    above, _, ok_a = _clean_rollout("reach", 3, 2)
    assert ok_l and ok_r and ok_a
    assert window_l[0] == window_r[0]  # the same trigger: the modes part at the same step
    assert np.allclose(left[: window_l[0]], right[: window_l[0]])  # identical before it
    via = (window_l[0] + window_l[1]) // 2  # the step the left detour reached its via-point
    gap = np.linalg.norm(left[via, :2] - right[via, :2])
    assert 1.5 * DETOUR_OFFSET_M < gap < 2.5 * DETOUR_OFFSET_M
    assert above[via, 2] > left[via, 2] + 0.5 * DETOUR_OFFSET_M


def test_a_two_mode_dataset_records_each_demonstrations_mode_and_window(reach_k2):
    meta = json.loads((reach_k2 / D.META_FILE).read_text())
    assert meta["request"]["modes"] == 2
    modes = meta["modes"]
    assert modes["num_modes"] == 2 and modes["names"] == ["left", "right"]
    assert modes["episode_modes"] == [mode_of_seed(s, 2) for s in meta["seeds"]["kept"]]
    for window, length in zip(modes["choice_windows"], meta["episode_lengths"], strict=True):
        assert window is not None and 0 < window[0] < window[1] <= length


def test_a_two_mode_dataset_is_not_taken_for_a_unimodal_one(reach_k2):
    with pytest.raises(ValueError, match=r"differing: \['modes'\]"):
        D.collect("reach", 4, seed=10, out_dir=reach_k2, action_noise_std=0.1)


def test_one_mode_writes_no_mode_fields(tmp_path):
    out = D.collect("reach", 1, seed=10, out_dir=tmp_path / "k1", modes=1)
    meta = json.loads((out / D.META_FILE).read_text())
    assert "modes" not in meta and "modes" not in meta["request"]


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"modes": 0}, r"modes must be an integer >= 1, got modes=0"),
    ({"modes": 4}, r"modes must be .*<= 3, got modes=4"),
    ({"modes": 2, "task": "button-press-topdown"}, "needs a task with modes"),
])
def test_collect_refuses_bad_modes(tmp_path, kwargs, needle):
    arguments = {"task": "reach", "num_episodes": 1, "seed": 0, "out_dir": tmp_path / "x", **kwargs}
    with pytest.raises(ValueError, match=needle):
        D.collect(**arguments)
    assert not (tmp_path / "x").exists()


def test_the_cli_refuses_bad_modes_with_a_nonzero_exit(tmp_path, capsys):
    assert main(["collect", "reach", "--episodes", "1", "--modes", "5", "--out", str(tmp_path / "x")]) != 0
    assert "modes" in capsys.readouterr().err


def test_the_preset_field_is_checked_and_reaches_collection(tmp_path):
    with pytest.raises(ValueError, match="demo_modes"):
        BenchPreset(name="x", cases=(("button-press-topdown-v3", "clean"),), demos_per_task=1, demo_modes=2)
    with pytest.raises(ValueError, match="demo_modes"):
        BenchPreset(name="x", cases=(("reach-v3", "clean"),), demos_per_task=1, demo_modes=9)
    preset = BenchPreset(name="x", cases=(("reach-v3", "clean"),), demos_per_task=1, demo_modes=2)
    assert preset.to_dict()["demo_modes"] == 2
    assert "demo_modes" not in BenchPreset(name="x", cases=(("reach-v3", "clean"),), demos_per_task=1).to_dict()
    paths = prepare_data(preset, tmp_path, progress=False)
    meta = json.loads((paths["reach-v3"] / D.META_FILE).read_text())
    assert meta["request"]["modes"] == 2 and len(meta["modes"]["episode_modes"]) == 1


def test_every_mode_task_is_a_metaworld_task():
    from dvac.bench.envs import TASKS

    assert set(MODE_TASKS) <= set(TASKS)


def test_a_carry_detour_starts_only_once_the_hand_holds_the_moving_object():
    """The object settling after the reset must not start the detour: it starts after the hand reached the
    object, when the object has moved 2 cm from where it lay then."""
    env = make_env(EnvConfig("push", terminate_on_success=False), seed=4)
    expert = ModalExpert("push", 2)
    obs, _ = env.reset(seed=4)
    expert.begin_episode(4, 0)
    observations = []
    for _ in range(150):
        observations.append(obs.copy())
        obs, _, _, _, info = env.step(expert(obs))
        if expert.choice_window is not None:
            break
    env.close()
    observations = np.asarray(observations)
    start = expert.choice_window[0]
    near = np.linalg.norm(observations[:, :3] - observations[:, 4:7], axis=1) < 0.06
    reached = int(np.argmax(near))
    assert near.any() and reached < start
    assert np.linalg.norm(observations[start, 4:7] - observations[reached, 4:7]) > 0.02
    assert np.linalg.norm(observations[start - 1, 4:7] - observations[reached, 4:7]) <= 0.02


def test_only_the_multimodal_presets_record_the_hand_path(tmp_path):
    """The multimodal presets and their control record the end-effector path; every other preset's run.json
    and units read as before the option (no key), so their episode fingerprints are unchanged."""
    from dvac.bench.pipeline import evaluation_units
    from dvac.bench.presets import get_preset

    for name, expected in (("quick", None), ("multimodal", True), ("multimodal-k3", True), ("multimodal-control", True)):
        preset = get_preset(name)
        checkpoints = {(task, seed): tmp_path / task for task in preset.tasks for seed in preset.train_seeds}
        units = evaluation_units(preset, tmp_path / name, checkpoints)
        assert {unit.eval.get("record_hand_path") for unit in units} == {expected}
        assert preset.to_dict().get("record_hand_path") == expected
    with pytest.raises(ValueError, match="record_hand_path"):
        get_preset("quick").with_overrides(record_hand_path=1)
