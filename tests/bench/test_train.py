"""Tests of the benchmark's training loop: chunk construction, schedules, training, reuse, seeds."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from dvac.bench.data import Dataset  # noqa: E402
from dvac.bench.policy import (  # noqa: E402
    CHECKPOINT_WEIGHTS_FILE,
    FlowChunkPolicy,
    PolicyConfig,
    load_checkpoint,
)
from dvac.bench.train import (  # noqa: E402
    TRAIN_PRESETS,
    TRAIN_RESULT_FILE,
    TrainConfig,
    chunk_indices,
    dataset_fingerprint,
    ema_decay_at,
    learning_rate_at,
    previous_frame_indices,
    train,
)


def toy_dataset(num_episodes: int = 16, length: int = 40, seed: int = 0) -> Dataset:
    """Episodes whose whole action chunk is a smooth function of the observation.

    Each episode has a heading theta; the observation is (cos theta, sin theta, phase) with
    phase = frame / length, and the action is (0.8 cos(theta + pi phase), 0.8 sin(theta + pi phase),
    phase - 0.5): the future actions are determined by the current observation.
    """
    rng = np.random.default_rng(seed)
    observations, actions = [], []
    for _ in range(num_episodes):
        theta = rng.uniform(0.0, 2.0 * np.pi)
        phase = np.arange(length) / length
        observations.append(np.stack([np.full(length, np.cos(theta)),
                                      np.full(length, np.sin(theta)), phase], axis=1))
        angle = theta + np.pi * phase
        actions.append(np.stack([0.8 * np.cos(angle), 0.8 * np.sin(angle), phase - 0.5], axis=1))
    n = num_episodes * length
    return Dataset(
        observations=np.concatenate(observations).astype(np.float32),
        actions=np.concatenate(actions).astype(np.float32),
        episode_index=np.repeat(np.arange(num_episodes), length).astype(np.int64),
        frame_index=np.tile(np.arange(length), num_episodes).astype(np.int64),
        task_index=np.zeros(n, dtype=np.int64),
        tasks=("toy",),
    )


def toy_policy_config(**overrides) -> PolicyConfig:
    values = dict(obs_dim=3, action_dim=3, chunk_size=8, width=32, depth=2, num_heads=2,
                  mlp_ratio=2.0)
    values.update(overrides)
    return PolicyConfig(**values)


def quick_train_config(**overrides) -> TrainConfig:
    """A tiny model learns fast with a high learning rate; warmup is 10% of the steps."""
    values = dict(steps=200, batch_size=64, learning_rate=3e-3, log_every=20, num_threads=1)
    values.update(overrides)
    values.setdefault("warmup_steps", values["steps"] // 10)
    return TrainConfig(**values)


# ----------------------------------------------------------------------------------------------
# Chunk construction
# ----------------------------------------------------------------------------------------------


def test_chunk_indices_stay_in_the_episode_and_pad_with_the_last_frame():
    # two episodes (lengths 4 and 2), rows shuffled
    episode = np.array([1, 0, 0, 1, 0, 0])
    frame = np.array([1, 2, 0, 0, 3, 1])
    # rows by (episode, frame): (0,0)=2, (0,1)=5, (0,2)=1, (0,3)=4, (1,0)=3, (1,1)=0
    expected = {
        2: [2, 5, 1],
        5: [5, 1, 4],
        1: [1, 4, 4],
        4: [4, 4, 4],
        3: [3, 0, 0],
        0: [0, 0, 0],
    }
    indices = chunk_indices(episode, frame, 3)
    assert indices.shape == (6, 3) and indices.dtype == np.int64
    for row, chunk in expected.items():
        assert indices[row].tolist() == chunk
    previous = previous_frame_indices(episode, frame)
    assert previous.tolist() == [3, 5, 2, 3, 1, 2]


def test_chunk_of_a_dataset_are_the_next_actions():
    dataset = toy_dataset(num_episodes=3, length=10)
    indices = chunk_indices(dataset.episode_index, dataset.frame_index, 4)
    chunks = dataset.actions[indices]
    np.testing.assert_array_equal(chunks[0], dataset.actions[0:4])
    np.testing.assert_array_equal(chunks[8], dataset.actions[[8, 9, 9, 9]])  # padded at the end
    np.testing.assert_array_equal(chunks[10], dataset.actions[10:14])  # next episode


def test_duplicate_frames_raise():
    with pytest.raises(ValueError, match="frame_index"):
        chunk_indices(np.array([0, 0, 0]), np.array([0, 1, 1]), 2)


# ----------------------------------------------------------------------------------------------
# Config and schedules
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("steps", 0),
        ("batch_size", 0),
        ("learning_rate", 0.0),
        ("weight_decay", -1.0),
        ("adam_beta1", 1.0),
        ("adam_beta2", -0.1),
        ("warmup_steps", 10_000),  # more than steps
        ("final_lr_fraction", 1.5),
        ("ema_decay", 1.0),
        ("grad_clip_norm", 0.0),
        ("seed", -1),
        ("num_threads", 0),
        ("log_every", 0),
        ("steps", 2.0),
    ],
)
def test_bad_train_config_raises_naming_the_field(name, value):
    with pytest.raises(ValueError, match=name):
        TrainConfig(**{name: value})


def test_presets_and_their_overrides():
    assert set(TRAIN_PRESETS) >= {"smoke", "default"}
    assert TrainConfig.preset("default") == TrainConfig()
    assert TrainConfig.preset("smoke").steps < 100
    assert TrainConfig.preset("smoke", seed=3).seed == 3
    with pytest.raises(ValueError, match="name"):
        TrainConfig.preset("huge")
    config = TrainConfig.preset("long")
    assert TrainConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match=r"unknown TrainConfig field\(s\): \['stpes'\]"):
        TrainConfig.from_dict({**config.to_dict(), "stpes": 3})
    with pytest.raises(ValueError, match="data must be a mapping of TrainConfig fields"):
        TrainConfig.from_dict(None)


def test_learning_rate_warms_up_linearly_then_decays_by_cosine():
    config = TrainConfig(steps=1000, learning_rate=1e-3, warmup_steps=100, final_lr_fraction=0.1)
    assert learning_rate_at(0, config) == pytest.approx(1e-5)
    assert learning_rate_at(49, config) == pytest.approx(5e-4)
    assert learning_rate_at(100, config) == pytest.approx(1e-3)  # peak right after the warmup
    # half-way through the decay: the mean of peak and floor
    assert learning_rate_at(550, config) == pytest.approx(0.5 * (1e-3 + 1e-4))
    assert learning_rate_at(999, config) == pytest.approx(1e-4, rel=1e-3)
    decay = [learning_rate_at(s, config) for s in range(100, 1000)]
    assert all(a >= b for a, b in zip(decay, decay[1:], strict=False))
    no_warmup = TrainConfig(steps=10, warmup_steps=0, learning_rate=1e-3)
    assert learning_rate_at(0, no_warmup) == pytest.approx(1e-3)


def test_ema_decay_warms_up_to_its_nominal_value():
    assert ema_decay_at(0, 0.999) == pytest.approx(0.1)
    assert ema_decay_at(10, 0.999) == pytest.approx(11 / 20)
    assert ema_decay_at(100_000, 0.999) == 0.999


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def test_training_lowers_the_loss_and_samples_approach_the_data(tmp_path):
    dataset = toy_dataset()
    policy_config = toy_policy_config()
    result = train(dataset, policy_config, quick_train_config(), tmp_path / "run", progress=False)
    assert result.steps == 200 and not result.reused
    assert len(result.loss_curve) == 10 and result.loss_curve[-1][0] == 199
    assert result.final_loss < 0.1 * result.initial_loss  # measured: 0.026-0.038 over 5 seeds
    assert result.num_parameters > 0 and result.samples_per_s > 0 and result.wall_time_s > 0
    for name in (CHECKPOINT_WEIGHTS_FILE, "config.json", TRAIN_RESULT_FILE):
        assert (tmp_path / "run" / name).is_file()

    model = load_checkpoint(result.checkpoint_dir)
    rows = np.arange(0, len(dataset.actions), 7)
    sampled = FlowChunkPolicy(model, seed=1).predict_chunk(dataset.observations[rows]).actions
    target = dataset.actions[chunk_indices(dataset.episode_index, dataset.frame_index, 8)[rows]]
    error = np.abs(sampled - target).mean()
    # the best observation-blind guess (the mean action) as the yardstick
    blind_error = np.abs(dataset.actions.mean(axis=0) - target).mean()
    assert error < 0.25 * blind_error  # measured: 0.087-0.106 over 5 seeds


def test_a_finished_run_is_reused_and_a_different_one_refused(tmp_path):
    dataset = toy_dataset(num_episodes=4, length=12)
    policy_config = toy_policy_config()
    config = quick_train_config(steps=12, log_every=4)
    first = train(dataset, policy_config, config, tmp_path, progress=False)
    weights_before = (tmp_path / CHECKPOINT_WEIGHTS_FILE).read_bytes()

    again = train(dataset, policy_config, config, tmp_path, progress=False)
    assert again.reused
    assert again.final_loss == first.final_loss and again.loss_curve == first.loss_curve
    assert (tmp_path / CHECKPOINT_WEIGHTS_FILE).read_bytes() == weights_before

    with pytest.raises(ValueError, match="train_config"):
        train(dataset, policy_config, quick_train_config(steps=13, log_every=4), tmp_path,
              progress=False)
    other_data = toy_dataset(num_episodes=4, length=12, seed=1)
    with pytest.raises(ValueError, match="dataset"):
        train(other_data, policy_config, config, tmp_path, progress=False)

    redone = train(dataset, policy_config, replace(config, seed=1), tmp_path, progress=False,
                   overwrite=True)
    assert not redone.reused
    assert (tmp_path / CHECKPOINT_WEIGHTS_FILE).read_bytes() != weights_before
    stored = json.loads((tmp_path / TRAIN_RESULT_FILE).read_text())
    assert stored["train_config"]["seed"] == 1
    assert stored["dataset_fingerprint"] == dataset_fingerprint(dataset)


def test_an_unfinished_run_is_redone(tmp_path):
    dataset = toy_dataset(num_episodes=4, length=12)
    config = quick_train_config(steps=8, log_every=4)
    train(dataset, toy_policy_config(), config, tmp_path, progress=False)
    (tmp_path / TRAIN_RESULT_FILE).unlink()  # as if the process died before the marker
    assert not train(dataset, toy_policy_config(), config, tmp_path, progress=False).reused


def test_training_is_deterministic_given_the_seed(tmp_path):
    dataset = toy_dataset(num_episodes=4, length=12)
    policy_config = toy_policy_config()
    config = quick_train_config(steps=15, log_every=5)
    runs = [train(dataset, policy_config, config, tmp_path / name, progress=False)
            for name in ("a", "b")]
    train(dataset, policy_config, quick_train_config(steps=15, log_every=5, seed=7),
          tmp_path / "c", progress=False)
    assert runs[0].loss_curve == runs[1].loss_curve
    models = [load_checkpoint(tmp_path / name) for name in ("a", "b", "c")]
    for name, tensor in models[0].state_dict().items():
        torch.testing.assert_close(models[1].state_dict()[name], tensor, rtol=0, atol=0)
    assert not torch.equal(models[0].output.weight, models[2].output.weight)
    obs = dataset.observations[:5]
    chunks = [FlowChunkPolicy(m, seed=4).predict_chunk(obs).actions for m in models[:2]]
    np.testing.assert_array_equal(chunks[0], chunks[1])


def test_multi_task_and_previous_observation_options_train(tmp_path):
    base = toy_dataset(num_episodes=6, length=10)
    dataset = Dataset(
        observations=base.observations,
        actions=base.actions,
        episode_index=base.episode_index,
        frame_index=base.frame_index,
        task_index=(base.episode_index % 2).astype(np.int64),
        tasks=("even", "odd"),
    )
    policy_config = toy_policy_config(num_tasks=2, use_prev_obs=True)
    result = train(dataset, policy_config, quick_train_config(steps=10, log_every=5), tmp_path,
                   progress=False)
    model = load_checkpoint(result.checkpoint_dir)
    assert model.config == policy_config and model.task_embedding is not None
    output = FlowChunkPolicy(model, task_index=1).predict_chunk(
        dataset.observations[:2], prev_obs=dataset.observations[:2]
    )
    assert output.actions.shape == (2, 8, 3)
    # Task ids 1 and 2 of a valid 3-task dataset: id 2 does not exist in a num_tasks=2 policy.
    out_of_range = replace(dataset, task_index=dataset.task_index + 1, tasks=("even", "odd", "third"))
    with pytest.raises(ValueError, match="num_tasks"):
        train(out_of_range, policy_config, quick_train_config(steps=2),
              tmp_path / "bad", progress=False)


def test_dataset_that_does_not_fit_the_policy_raises(tmp_path):
    dataset = toy_dataset(num_episodes=2, length=5)
    with pytest.raises(ValueError, match="obs_dim"):
        train(dataset, toy_policy_config(obs_dim=4), quick_train_config(steps=2), tmp_path,
              progress=False)
    with pytest.raises(ValueError, match="action_dim"):
        train(dataset, toy_policy_config(action_dim=2), quick_train_config(steps=2), tmp_path,
              progress=False)


def test_thread_count_is_restored(tmp_path):
    outer = torch.get_num_threads()
    torch.set_num_threads(2)  # not the 1 the training asks for (the suite runs with 1 thread a process)
    try:
        train(toy_dataset(num_episodes=2, length=5), toy_policy_config(),
              quick_train_config(steps=2, num_threads=1), tmp_path, progress=False)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(outer)
