"""Demonstration collection and the Parquet dataset: contents, DART labels, reuse, atomicity,
corruption detection and multi-task concatenation."""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dvac.bench import data as D
from dvac.bench.envs import EVAL_SEED_BASE, EnvConfig, expert_policy, make_env
from dvac.bench.phases import smooth_phase_labels
from dvac.records import file_sha256


@pytest.fixture(scope="module")
def reach_dir(tmp_path_factory):
    """Three DART demonstrations of reach (the fastest task)."""
    out = tmp_path_factory.mktemp("data") / "reach"
    D.collect("reach", 3, seed=10, out_dir=out, action_noise_std=0.1)
    return out


@pytest.fixture(scope="module")
def button_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "button"
    D.collect("button-press-topdown", 2, seed=0, out_dir=out, action_noise_std=0.1)
    return out


def _expert_rollout(task, seed, *, env_config, action_noise_std=0.0):
    """The scripted expert on layout ``seed`` alone, up to its first success (a check independent of collect's loop)."""
    env = make_env(env_config, seed=seed)
    try:
        return D.rollout_expert(env, expert_policy(task), seed, action_noise_std=action_noise_std,
                                steps_after_success=None)
    finally:
        env.close()


def _files(directory):
    return sorted(p.name for p in directory.iterdir())


# -- what a collection holds -----------------------------------------------------------------------


def test_collect_writes_a_parquet_file_and_meta(reach_dir):
    assert _files(reach_dir) == ["data.parquet", "meta.json"]
    table = pq.read_table(reach_dir / "data.parquet")
    schema = table.schema
    assert schema.field("observation").type == pa.list_(pa.float32(), 39)
    assert schema.field("action").type == pa.list_(pa.float32(), 4)
    assert schema.field("executed_action").type == pa.list_(pa.float32(), 4)
    for name, kind in [
        ("episode_index", pa.int64()),
        ("frame_index", pa.int64()),
        ("task", pa.string()),
    ]:
        assert schema.field(name).type == kind
    for name in ("success", "operating_raw", "operating"):
        assert schema.field(name).type == pa.bool_()

    meta = json.loads((reach_dir / "meta.json").read_text())
    assert meta["format"] == D.DATASET_FORMAT and meta["tasks"] == ["reach-v3"]
    assert meta["counts"]["episodes_kept"] == 3
    assert meta["counts"]["attempts"] == 3 + meta["counts"]["episodes_dropped"]
    assert meta["counts"]["frames"] == table.num_rows
    assert meta["action_space"] == {"shape": [4], "dtype": "float32", "low": -1.0, "high": 1.0}
    assert meta["observation_space"]["shape"] == [39]
    assert meta["noise"]["action_noise_std"] == 0.1
    assert {"metaworld", "mujoco", "numpy", "pyarrow"} <= set(meta["versions"])
    assert meta["versions"]["metaworld"] == "3.1.1"
    assert len(meta["checksum"]["sha256"]) == 64
    assert "Parquet" in meta["storage"] and "LeRobot" in meta["storage"]


def test_loaded_dataset_arrays(reach_dir):
    dataset = D.load_dataset(reach_dir)
    n = dataset.num_frames
    assert dataset.observations.shape == (n, 39) and dataset.observations.dtype == np.float32
    assert dataset.actions.shape == (n, 4) and dataset.actions.dtype == np.float32
    for column in (dataset.episode_index, dataset.frame_index, dataset.task_index):
        assert column.shape == (n,) and column.dtype == np.int64
    assert dataset.tasks == ("reach-v3",) and np.all(dataset.task_index == 0)
    assert dataset.num_episodes == 3
    assert np.all(np.abs(dataset.actions) <= 1.0)
    bounds = dataset.episode_bounds()
    assert bounds.shape == (3, 2) and bounds[0, 0] == 0 and bounds[-1, 1] == n
    for episode, (start, stop) in enumerate(bounds):
        assert np.all(dataset.episode_index[start:stop] == episode)
        np.testing.assert_array_equal(dataset.frame_index[start:stop], np.arange(stop - start))
    assert dataset.metadata["path"] == str(reach_dir)


def test_episodes_are_cut_a_few_steps_after_the_first_success(reach_dir):
    table = pq.read_table(reach_dir / "data.parquet").to_pydict()
    meta = json.loads((reach_dir / "meta.json").read_text())
    episode = np.array(table["episode_index"])
    success = np.array(table["success"])
    for e, (first, length) in enumerate(
        zip(meta["first_success_steps"], meta["episode_lengths"], strict=True)
    ):
        rows = np.flatnonzero(episode == e)
        assert len(rows) == length == first + 5 + 1  # steps_after_success=5
        assert success[rows[first]] and not success[rows[:first]].any()


def test_labels_are_the_clean_expert_actions_and_execution_is_noisy(reach_dir):
    dataset = D.load_dataset(reach_dir)
    table = pq.read_table(reach_dir / "data.parquet")
    executed = np.asarray(table.column("executed_action").combine_chunks().flatten()).reshape(-1, 4)
    expert = expert_policy("reach")
    # The label of every frame is the expert's action on that frame's observation.
    np.testing.assert_allclose(expert(dataset.observations), dataset.actions, atol=1e-4)
    # The executed action is the label plus N(0, 0.1^2) noise, clipped to [-1, 1].
    inside = np.abs(executed) < 1.0
    noise = (executed - dataset.actions)[inside]
    assert noise.std() == pytest.approx(0.1, rel=0.25)
    assert abs(noise.mean()) < 0.03
    assert np.all(np.abs(executed) <= 1.0)


def test_replaying_the_executed_actions_reproduces_the_recorded_observations(reach_dir):
    dataset = D.load_dataset(reach_dir)
    table = pq.read_table(reach_dir / "data.parquet")
    executed = np.asarray(table.column("executed_action").combine_chunks().flatten()).reshape(-1, 4)
    seeds = table.column("layout_seed").to_numpy()
    start, stop = dataset.episode_bounds()[1]
    env = make_env(EnvConfig("reach", terminate_on_success=False), seed=int(seeds[start]))
    obs, _ = env.reset()
    for row in range(start, stop):
        np.testing.assert_allclose(obs, dataset.observations[row], atol=1e-6)
        obs, *_ = env.step(executed[row])


def test_phase_labels_are_stored_raw_and_smoothed(reach_dir, button_dir):
    for directory, expect_operating in ((reach_dir, False), (button_dir, True)):
        table = pq.read_table(directory / "data.parquet").to_pydict()
        raw = np.array(table["operating_raw"])
        smoothed = np.array(table["operating"])
        episode = np.array(table["episode_index"])
        for e in np.unique(episode):
            np.testing.assert_array_equal(
                smoothed[episode == e], smooth_phase_labels(raw[episode == e])
            )
        assert smoothed.any() == expect_operating


def test_collection_is_deterministic(reach_dir, tmp_path):
    again = D.collect("reach", 3, seed=10, out_dir=tmp_path / "again", action_noise_std=0.1)
    first = json.loads((reach_dir / "meta.json").read_text())
    second = json.loads((again / "meta.json").read_text())
    assert first["checksum"] == second["checksum"]
    assert first["seeds"] == second["seeds"]


# -- seeds, failures -----------------------------------------------------------------------------


def test_failed_demonstrations_are_dropped_and_counted(tmp_path):
    # 45 steps is about the median time the reach expert needs: roughly half the layouts fail.
    config = EnvConfig("reach", max_episode_steps=45)
    out = D.collect(
        "reach", 3, seed=0, out_dir=tmp_path / "short", env_config=config, action_noise_std=0.0
    )
    meta = json.loads((out / "meta.json").read_text())
    kept, dropped = meta["seeds"]["kept"], meta["seeds"]["dropped"]
    assert len(kept) == 3 and len(dropped) == meta["counts"]["episodes_dropped"] >= 1
    assert sorted(kept + dropped) == list(range(meta["counts"]["attempts"]))
    # Every dropped layout really fails within the limit, every kept one succeeds.
    outcomes = [_expert_rollout("reach", seed, env_config=config) for seed in range(meta["counts"]["attempts"])]
    assert [e.layout_seed for e in outcomes if e.success] == kept
    dataset = D.load_dataset(out)
    assert np.all(np.diff(dataset.frame_index) != 0)
    assert meta["request"]["env_config"]["max_episode_steps"] == 45


def test_too_many_failures_raise_and_leave_nothing_behind(tmp_path):
    config = EnvConfig("pick-place", max_episode_steps=5)  # nobody picks and places in 5 steps
    with pytest.raises(RuntimeError, match=r"succeeded on only 0 of 3"):
        D.collect(
            "pick-place", 1, seed=0, out_dir=tmp_path / "never", env_config=config, max_attempts=3
        )
    assert _files(tmp_path) == []


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"num_episodes": 0}, "num_episodes"),
        ({"seed": -1}, "seed"),
        ({"seed": EVAL_SEED_BASE - 5}, "reserved for evaluation"),
        ({"action_noise_std": -0.1}, "action_noise_std"),
        ({"steps_after_success": -1}, "steps_after_success"),
        ({"max_attempts": 1, "num_episodes": 2}, "max_attempts"),
        ({"env_config": EnvConfig("push")}, "does not match"),
        ({"task": "reacj"}, "did you mean 'reach-v3'"),
        ({"perturb_fraction": 1.5}, "perturb_fraction must be <= 1"),
        ({"perturb_fraction": -0.1}, "perturb_fraction must be >= 0"),
        (
            {"perturb_fraction": 0.5, "env_config": EnvConfig("reach", condition="perturbed")},
            "needs a clean env_config",
        ),
    ],
)
def test_collect_validates_arguments(tmp_path, kwargs, needle):
    arguments = {"task": "reach", "num_episodes": 1, "seed": 0, "out_dir": tmp_path / "x", **kwargs}
    with pytest.raises(ValueError, match=needle):
        D.collect(**arguments)
    assert not (tmp_path / "x").exists()


# -- recovery demonstrations ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def push_recovery_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "push-recovery"
    D.collect("push", 4, seed=0, out_dir=out, action_noise_std=0.1, perturb_fraction=0.5)
    return out


def test_a_recovery_demonstration_holds_the_displacement_and_the_recovery(push_recovery_dir):
    meta = json.loads((push_recovery_dir / "meta.json").read_text())
    section = meta["perturbation"]
    assert meta["request"]["perturb_fraction"] == 0.5 and section["fraction"] == 0.5
    assert section["env_config"]["condition"] == "perturbed"
    assert section["env_config"]["perturbation_step_range"] == [5, 15]
    perturbed = section["episodes"]
    assert len(perturbed) == 2 == section["counts"]["perturbed_kept"]  # floor(0.5 * 4), interleaved
    assert [e["episode_index"] for e in perturbed] == [1, 3]
    table = pq.read_table(push_recovery_dir / "data.parquet")
    episode_index = table.column("episode_index").to_numpy()
    observations = np.stack(table.column("observation").to_numpy(zero_copy_only=False))
    successes = table.column("success").to_numpy(zero_copy_only=False)
    for entry in perturbed:
        (event,) = entry["events"]
        assert 5 <= event["step"] <= 15 and event["body"] == "obj"
        assert np.linalg.norm(event["displacement"]) == pytest.approx(0.05)
        rows = episode_index == entry["episode_index"]
        obs, success = observations[rows], successes[rows]
        assert table.column("layout_seed").to_numpy()[rows][0] == entry["layout_seed"]
        # Frame t holds the observation the expert acted on at step t; the displacement at the start
        # of step s shows in frame s + 1: the puck jumps by it, far more than pushing moves it in a step.
        jumps = np.linalg.norm(np.diff(obs[:, 4:6], axis=0), axis=1)
        s = event["step"]
        np.testing.assert_allclose(obs[s + 1, 4:6] - obs[s, 4:6], event["displacement"][:2], atol=2e-3)
        assert int(np.argmax(jumps)) == s and np.sort(jumps)[-2] < 0.03
        assert success[-1] and not success[: s + 1].any()  # the expert recovered and finished
    clean = [i for i in range(4) if i not in (1, 3)]
    for i in clean:  # the clean demonstrations have no jump
        obs = observations[episode_index == i]
        assert np.linalg.norm(np.diff(obs[:, 4:6], axis=0), axis=1).max() < 0.03


def test_failed_recoveries_are_dropped_and_counted(tmp_path):
    # Late displacements: the pick-place expert recovers from only about half of them.
    config = EnvConfig("pick-place", perturbation_step_range=(15, 30))
    out = D.collect("pick-place", 3, seed=0, out_dir=tmp_path / "pp", env_config=config,
                    action_noise_std=0.1, perturb_fraction=1.0)
    meta = json.loads((out / "meta.json").read_text())
    section = meta["perturbation"]
    counts = section["counts"]
    assert counts["perturbed_kept"] == 3 and counts["perturbed_dropped"] >= 1
    assert counts["perturbed_attempts"] == counts["perturbed_kept"] + counts["perturbed_dropped"]
    assert set(section["dropped_seeds"]) <= set(meta["seeds"]["dropped"])
    assert section["expert_recovery_rate"] == pytest.approx(3 / counts["perturbed_attempts"])
    # Each dropped seed really fails under the perturbed condition with the same noise.
    perturbed = EnvConfig("pick-place", condition="perturbed", perturbation_step_range=(15, 30))
    for seed in section["dropped_seeds"]:
        episode = _expert_rollout("pick-place", seed, action_noise_std=0.1, env_config=perturbed)
        assert not episode.success and episode.perturbed


def test_perturb_fraction_zero_changes_nothing(reach_dir, tmp_path):
    """The default: same data file, same metadata (no perturbation fields), so old datasets still match."""
    again = D.collect("reach", 3, seed=10, out_dir=tmp_path / "zero", action_noise_std=0.1, perturb_fraction=0.0)
    assert file_sha256(again / "data.parquet") == file_sha256(reach_dir / "data.parquet")
    meta, old = (json.loads((d / "meta.json").read_text()) for d in (again, reach_dir))
    assert "perturbation" not in meta and "perturb_fraction" not in meta["request"]
    assert set(meta["request"]) == {"task", "num_episodes", "seed", "action_noise_std", "steps_after_success",
                                    "env_config"}
    assert "perturbation_count" not in meta["request"]["env_config"]  # fields added later stay out at defaults
    meta.pop("collection_time_s"), old.pop("collection_time_s")
    assert meta == old
    # A request with the option differs from one without: no silent reuse across them.
    with pytest.raises(ValueError, match="perturb_fraction"):
        D.collect("reach", 3, seed=10, out_dir=reach_dir, action_noise_std=0.1, perturb_fraction=0.5)


# -- reuse and atomic writes -------------------------------------------------------------------------


def test_a_finished_dataset_is_reused_a_different_request_is_refused(reach_dir):
    stamp = os.stat(reach_dir / "data.parquet").st_mtime_ns
    assert D.collect("reach", 3, seed=10, out_dir=reach_dir, action_noise_std=0.1) == reach_dir
    assert os.stat(reach_dir / "data.parquet").st_mtime_ns == stamp
    with pytest.raises(ValueError, match=r"other settings \(differing: \['num_episodes'\]\)"):
        D.collect("reach", 4, seed=10, out_dir=reach_dir, action_noise_std=0.1)


def test_overwrite_recollects(tmp_path):
    out = tmp_path / "d"
    D.collect("reach", 1, seed=0, out_dir=out)
    D.collect("reach", 2, seed=0, out_dir=out, overwrite=True)
    assert D.load_dataset(out).num_episodes == 2
    assert _files(tmp_path) == ["d"]  # no temporary or old directories left


def test_an_empty_existing_directory_is_filled(tmp_path):
    out = tmp_path / "made-by-user"
    out.mkdir()
    D.collect("reach", 1, seed=0, out_dir=out)
    assert _files(out) == ["data.parquet", "meta.json"]


def test_an_interrupted_collect_leaves_nothing_a_later_run_trusts(tmp_path, monkeypatch):
    out = tmp_path / "interrupted"
    real_write_table = pq.write_table

    def write_half_then_die(table, where, **kwargs):
        real_write_table(table.slice(0, table.num_rows // 2), where, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(pq, "write_table", write_half_then_die)
    with pytest.raises(KeyboardInterrupt):
        D.collect("reach", 1, seed=0, out_dir=out)
    assert _files(tmp_path) == []  # neither the dataset nor its temporary directory
    monkeypatch.undo()
    D.collect("reach", 1, seed=0, out_dir=out)
    assert D.load_dataset(out).num_episodes == 1


# -- broken datasets ----------------------------------------------------------------------------


@pytest.fixture
def broken(reach_dir, tmp_path):
    """A private copy of the reach dataset to damage."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(reach_dir, copy)
    return copy


def test_missing_dataset_meta_or_data_raise_file_not_found(broken, tmp_path):
    with pytest.raises(FileNotFoundError, match="no dataset directory"):
        D.load_dataset(tmp_path / "nowhere")
    (broken / "data.parquet").unlink()
    with pytest.raises(FileNotFoundError, match="data.parquet is missing"):
        D.load_dataset(broken)
    (broken / "meta.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"meta.json is missing.*not a finished dataset"):
        D.load_dataset(broken)


def test_truncated_parquet_is_detected(broken):
    path = broken / "data.parquet"
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(ValueError, match=r"data.parquet.*truncated or was modified"):
        D.load_dataset(broken)


def test_corrupt_meta_is_detected(broken):
    (broken / "meta.json").write_text('{"format": ')
    with pytest.raises(ValueError, match=r"meta.json is corrupt"):
        D.load_dataset(broken)
    (broken / "meta.json").write_text('{"format": "something-else"}')
    with pytest.raises(ValueError, match="expected format"):
        D.load_dataset(broken)


def test_garbage_parquet_with_a_matching_checksum_is_detected(broken):
    path = broken / "data.parquet"
    path.write_bytes(b"not parquet at all")
    meta = json.loads((broken / "meta.json").read_text())
    meta["checksum"]["sha256"] = file_sha256(path)
    (broken / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not a readable Parquet file"):
        D.load_dataset(broken)


def test_collect_refuses_to_reuse_a_broken_dataset(broken):
    (broken / "data.parquet").write_bytes(b"")
    with pytest.raises(ValueError, match="does not hold a valid dataset.*overwrite=True"):
        D.collect("reach", 3, seed=10, out_dir=broken, action_noise_std=0.1)


# -- Dataset and concatenation ---------------------------------------------------------------------


def test_concatenating_single_task_datasets(reach_dir, button_dir):
    reach, button = D.load_dataset(reach_dir), D.load_dataset(button_dir)
    both = D.load_dataset([reach_dir, button_dir])
    assert both.tasks == ("reach-v3", "button-press-topdown-v3")
    assert both.num_frames == reach.num_frames + button.num_frames
    assert both.num_episodes == 5
    np.testing.assert_array_equal(np.unique(both.episode_index), np.arange(5))
    n = reach.num_frames
    assert np.all(both.task_index[:n] == 0) and np.all(both.task_index[n:] == 1)
    np.testing.assert_array_equal(both.observations[n:], button.observations)
    np.testing.assert_array_equal(both.actions[:n], reach.actions)
    assert [m["tasks"] for m in both.metadata["sources"]] == [
        ["reach-v3"],
        ["button-press-topdown-v3"],
    ]
    # The same task twice keeps one task index.
    twice = D.concatenate_datasets([reach, reach])
    assert twice.tasks == ("reach-v3",) and twice.num_episodes == 6
    with pytest.raises(ValueError, match="at least one"):
        D.concatenate_datasets([])


def test_dataset_validates_its_arrays():
    def make(**overrides):
        fields = {
            "observations": np.zeros((4, 39), np.float32),
            "actions": np.zeros((4, 4), np.float32),
            "episode_index": np.array([0, 0, 1, 1]),
            "frame_index": np.array([0, 1, 0, 1]),
            "task_index": np.zeros(4, np.int64),
            "tasks": ("reach-v3",),
        }
        return D.Dataset(**{**fields, **overrides})

    assert make().num_episodes == 2
    with pytest.raises(ValueError, match="observations"):
        make(observations=np.zeros((4, 39)))  # float64
    with pytest.raises(ValueError, match="actions"):
        make(actions=np.zeros((3, 4), np.float32))
    with pytest.raises(ValueError, match="frame_index"):
        make(frame_index=np.array([0, 2, 0, 1]))
    with pytest.raises(ValueError, match="contiguous"):
        make(episode_index=np.array([0, 1, 0, 1]), frame_index=np.zeros(4, np.int64))
    with pytest.raises(ValueError, match="task_index"):
        make(task_index=np.array([0, 0, 1, 1]))
    with pytest.raises(ValueError, match="single task"):
        make(task_index=np.array([0, 1, 1, 1]), tasks=("a", "b"))
