"""Tests of the benchmark's flow-matching policy: maths, network, ChunkPolicy adapter, checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

import dvac  # noqa: E402
from dvac.bench.policy import (  # noqa: E402
    CHECKPOINT_CONFIG_FILE,
    CHECKPOINT_WEIGHTS_FILE,
    CheckpointError,
    FlowChunkPolicy,
    FlowPolicy,
    NormalizationStats,
    PolicyConfig,
    checkpoint_tasks,
    compute_normalization_stats,
    flow_interpolant,
    flow_matching_loss,
    flow_target_velocity,
    load_checkpoint,
    normalize_actions,
    normalize_observations,
    sample_flow_time,
    save_checkpoint,
    sinusoidal_time_embedding,
    unnormalize_actions,
)

OBS_DIM, ACTION_DIM, CHUNK = 5, 3, 6


def tiny_config(**overrides) -> PolicyConfig:
    values = dict(
        obs_dim=OBS_DIM, action_dim=ACTION_DIM, chunk_size=CHUNK, width=16, depth=2, num_heads=2
    )
    values.update(overrides)
    return PolicyConfig(**values)


def skewed_stats() -> NormalizationStats:
    """Deliberately non-trivial statistics, so that a missing (un)normalization shows."""
    return NormalizationStats(
        obs_mean=np.linspace(-1.0, 2.0, OBS_DIM),
        obs_std=np.linspace(0.5, 3.0, OBS_DIM),
        action_low=np.array([-2.0, 0.0, 10.0]),
        action_high=np.array([2.0, 0.5, 14.0]),
    )


def randomised_model(config: PolicyConfig | None = None, seed: int = 0) -> FlowPolicy:
    """A model whose every weight is non-zero (the zero-initialised adaLN-Zero gates included)."""
    torch.manual_seed(seed)
    model = FlowPolicy(config or tiny_config(), skewed_stats())
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.normal_(0.0, 0.3)
    return model.eval()


# ----------------------------------------------------------------------------------------------
# Config validation
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("obs_dim", 0),
        ("action_dim", -1),
        ("chunk_size", 0),
        ("chunk_size", 2.5),
        ("chunk_size", True),
        ("num_tasks", 0),
        ("use_prev_obs", 1),
        ("width", 0),
        ("depth", 0),
        ("num_heads", 0),
        ("num_heads", 3),  # does not divide width=16
        ("mlp_ratio", 0.0),
        ("num_steps", 0),
        ("time_beta_alpha", 0.0),
        ("time_beta_beta", float("nan")),
        ("time_min", 1.0),
        ("time_min", -0.1),
    ],
)
def test_bad_policy_config_raises_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        tiny_config(**{field: value})


def test_policy_config_dict_roundtrip_and_unknown_key():
    config = tiny_config(num_tasks=3, use_prev_obs=True)
    assert PolicyConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="widht"):
        PolicyConfig.from_dict({**config.to_dict(), "widht": 3})
    with pytest.raises(ValueError, match=r"data must be a mapping of PolicyConfig fields, got data=\[\('obs_dim', 5\)\]"):
        PolicyConfig.from_dict([("obs_dim", 5)])


def test_default_model_size_is_in_the_briefed_range():
    model = FlowPolicy(PolicyConfig(obs_dim=39))
    assert 1_000_000 <= model.num_parameters() <= 3_000_000


# ----------------------------------------------------------------------------------------------
# Stateless maths
# ----------------------------------------------------------------------------------------------


def test_interpolant_endpoints_and_target_is_its_time_derivative():
    generator = torch.Generator().manual_seed(0)
    actions = torch.randn(4, CHUNK, ACTION_DIM, generator=generator, dtype=torch.float64)
    noise = torch.randn(4, CHUNK, ACTION_DIM, generator=generator, dtype=torch.float64)
    ones, zeros = torch.ones(4, dtype=torch.float64), torch.zeros(4, dtype=torch.float64)
    # t = 1 is noise, t = 0 is data.
    torch.testing.assert_close(flow_interpolant(actions, noise, ones), noise)
    torch.testing.assert_close(flow_interpolant(actions, noise, zeros), actions)
    t = torch.tensor([0.1, 0.3, 0.6, 0.9], dtype=torch.float64)
    h = 1e-6
    finite_difference = (
        flow_interpolant(actions, noise, t + h) - flow_interpolant(actions, noise, t - h)
    ) / (2 * h)
    torch.testing.assert_close(finite_difference, flow_target_velocity(actions, noise))


def test_flow_matching_loss_is_the_mean_squared_error():
    v = torch.tensor([[[1.0, 2.0]], [[3.0, -1.0]]])
    u = torch.tensor([[[0.0, 2.0]], [[1.0, 1.0]]])
    assert flow_matching_loss(v, u).item() == pytest.approx((1 + 0 + 4 + 4) / 4)


def test_action_normalization_maps_the_data_range_to_minus_one_one_and_back():
    low = torch.tensor([-2.0, 0.0, 3.0])
    high = torch.tensor([2.0, 0.5, 3.0])  # the last dimension is constant in the data
    normalized = normalize_actions(torch.stack([low, high]), low, high)
    torch.testing.assert_close(normalized[:, :2], torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    torch.testing.assert_close(normalized[:, 2], torch.zeros(2))  # centred, not divided by 0
    raw = torch.randn(7, CHUNK, 3) * 5
    torch.testing.assert_close(
        unnormalize_actions(normalize_actions(raw, low, high), low, high), raw, atol=1e-5, rtol=0
    )


def test_normalization_stats_floor_constant_observation_dimensions():
    rng = np.random.default_rng(0)
    observations = np.c_[rng.normal(3.0, 2.0, size=(500, 2)), np.zeros(500)]
    actions = rng.uniform(-1, 1, size=(500, 2))
    stats = compute_normalization_stats(observations, actions, min_obs_std=0.05)
    np.testing.assert_allclose(stats.obs_mean[:2], observations[:, :2].mean(0), rtol=1e-5)
    assert stats.obs_std[2] == pytest.approx(0.05)  # padded zeros: floored, not 0
    np.testing.assert_allclose(stats.action_low, actions.min(0), rtol=1e-6)
    standardised = normalize_observations(
        torch.from_numpy(observations.astype(np.float32)),
        torch.from_numpy(stats.obs_mean),
        torch.from_numpy(stats.obs_std),
    )
    np.testing.assert_allclose(standardised[:, :2].std(0, correction=0).numpy(), 1.0, rtol=1e-4)
    with pytest.raises(ValueError, match="actions"):
        compute_normalization_stats(observations, actions[:10])


def test_flow_time_samples_follow_the_pi0_shifted_beta():
    t = sample_flow_time(200_000, np.random.default_rng(0), alpha=1.5, beta=1.0, time_min=0.001)
    assert t.dtype == np.float32 and t.shape == (200_000,)
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1): mean 1.5 / 2.5 = 0.6, CDF s**1.5.
    assert t.mean() == pytest.approx(0.001 + 0.999 * 0.6, abs=3e-3)
    s = (t - 0.001) / 0.999
    assert np.mean(s < 0.5) == pytest.approx(0.5**1.5, abs=3e-3)
    again = sample_flow_time(200_000, np.random.default_rng(0))
    np.testing.assert_array_equal(t, again)


def test_sinusoidal_time_embedding_shape_and_values():
    t = torch.tensor([0.0, 0.25, 1.0])
    embedding = sinusoidal_time_embedding(t, 8)
    assert embedding.shape == (3, 8)
    torch.testing.assert_close(embedding[0], torch.tensor([0.0] * 4 + [1.0] * 4))
    torch.testing.assert_close(embedding[:, :4] ** 2 + embedding[:, 4:] ** 2, torch.ones(3, 4))
    assert not torch.allclose(embedding[1], embedding[2])
    assert sinusoidal_time_embedding(t, 7).shape == (3, 7)


# ----------------------------------------------------------------------------------------------
# The network
# ----------------------------------------------------------------------------------------------


def test_velocity_shapes_and_zero_initial_output():
    model = FlowPolicy(tiny_config(), skewed_stats())
    obs = torch.randn(4, OBS_DIM)
    features = model.encode_observation(obs)
    assert features.shape == (4, 16)
    x = torch.randn(4, CHUNK, ACTION_DIM)
    velocity = model.velocity(x, torch.rand(4), features)
    assert velocity.shape == (4, CHUNK, ACTION_DIM)
    # adaLN-Zero: the output layer starts at zero, so the untrained field is v = 0.
    torch.testing.assert_close(velocity, torch.zeros_like(velocity))
    # a scalar time is broadcast to the batch
    assert model.velocity(x, 0.5, features).shape == (4, CHUNK, ACTION_DIM)


def test_velocity_depends_on_every_input():
    model = randomised_model(tiny_config(num_tasks=3, use_prev_obs=True))
    obs, prev = torch.randn(2, OBS_DIM), torch.randn(2, OBS_DIM)
    task = torch.tensor([0, 1])
    x, t = torch.randn(2, CHUNK, ACTION_DIM), torch.tensor([0.3, 0.7])
    base = model(x, t, obs, prev, task)
    for changed in (
        model(x + 0.1, t, obs, prev, task),
        model(x, t + 0.1, obs, prev, task),
        model(x, t, obs + 0.1, prev, task),
        model(x, t, obs, prev + 0.1, task),
        model(x, t, obs, prev, torch.tensor([2, 2])),
    ):
        assert not torch.allclose(changed, base)
    # the rows of a batch do not interact
    torch.testing.assert_close(model(x[:1], t[:1], obs[:1], prev[:1], task[:1]), base[:1])


def test_missing_or_bad_conditioning_inputs_raise():
    model = FlowPolicy(tiny_config(num_tasks=3, use_prev_obs=True))
    obs = torch.randn(2, OBS_DIM)
    with pytest.raises(ValueError, match="prev_obs"):
        model.encode_observation(obs, None, torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="task_index"):
        model.encode_observation(obs, obs, None)
    with pytest.raises(ValueError, match="task_index"):
        model.encode_observation(obs, obs, torch.tensor([0, 3]))
    with pytest.raises(ValueError, match="obs"):
        model.encode_observation(torch.randn(2, OBS_DIM + 1), obs, torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="x must have shape"):
        model.velocity(torch.randn(2, CHUNK + 1, ACTION_DIM), 0.5, torch.randn(2, 16))


# ----------------------------------------------------------------------------------------------
# The ChunkPolicy adapter
# ----------------------------------------------------------------------------------------------


class PointMassField(FlowPolicy):
    """A FlowPolicy whose velocity is the exact field of a point-mass target (no learning).

    For data concentrated at a* (normalized), x_t = t * noise + (1 - t) * a*, so the marginal
    velocity is v(x, t) = (x - a*) / t. Euler steps follow the straight path exactly
    (x_{i+1} - a* = (x_i - a*) * t_{i+1} / t_i), so x_M = a*, and every clean estimate
    z = x - t v equals a*: the denoising variance is 0.
    """

    def velocity(self, x, t, obs_features):
        target = self.target_normalized(obs_features)
        return (x - target) / t[:, None, None]

    def encode_observation(self, obs, prev_obs=None, task_index=None):
        return obs  # the "features" are the raw observation, so the target can depend on it

    def target_normalized(self, obs):
        # a* depends on the observation and on the chunk index k, in [-1, 1].
        k = torch.arange(self.config.chunk_size, dtype=obs.dtype)[None, :, None] / 10.0
        return torch.tanh(obs[:, None, :ACTION_DIM] + k)


def test_exact_point_mass_field_returns_the_target_in_raw_units():
    model = PointMassField(tiny_config(), skewed_stats())
    policy = FlowChunkPolicy(model, num_steps=7, tail=4, seed=3, return_estimates=True)
    obs = np.random.default_rng(0).normal(size=(5, OBS_DIM)).astype(np.float32)
    output = policy.predict_chunk(obs)
    expected = model.unnormalize_actions(model.target_normalized(torch.from_numpy(obs))).numpy()
    assert isinstance(output, dvac.ChunkOutput)
    assert output.actions.shape == (5, CHUNK, ACTION_DIM) and output.actions.dtype == np.float32
    np.testing.assert_allclose(output.actions, expected, atol=1e-4, rtol=1e-5)
    # the raw target spans the skewed action box, so this really checked the unnormalization
    assert output.actions[..., 2].min() > 9.0
    assert output.variance.shape == (5, CHUNK)
    np.testing.assert_allclose(output.variance, 0.0, atol=1e-9)
    assert output.nfe == 7
    assert output.estimates.shape == (5, 4, CHUNK, ACTION_DIM)


def test_chunk_output_shapes_and_last_estimate_is_the_normalized_chunk():
    model = randomised_model()
    policy = FlowChunkPolicy(model, tail=3, seed=0, return_estimates=True)
    assert (policy.chunk_size, policy.action_dim, policy.num_steps) == (CHUNK, ACTION_DIM, 10)
    assert isinstance(policy, dvac.ChunkPolicy)
    obs = np.random.default_rng(1).normal(size=(3, OBS_DIM))
    output = policy.predict_chunk(obs)
    assert output.actions.shape == (3, CHUNK, ACTION_DIM)
    assert output.variance.shape == (3, CHUNK) and output.variance.dtype == np.float64
    # float64 holding float32 values exactly (a JSON trace then replays bit for bit)
    np.testing.assert_array_equal(output.variance.astype(np.float32), output.variance)
    assert np.all(output.variance >= 0) and np.any(output.variance > 0)
    assert output.nfe == 10
    # With uniform Euler steps z_{M-1} = x_M: the last estimate is the chunk, in normalized space.
    renormalized = model.normalize_actions(torch.from_numpy(output.actions)).numpy()
    np.testing.assert_allclose(output.estimates[:, -1], renormalized, atol=1e-4)
    # the variance is the tail variance of those (normalized) estimates
    np.testing.assert_allclose(
        output.variance, dvac.tail_variance(output.estimates, 3), rtol=1e-5, atol=1e-8
    )
    assert FlowChunkPolicy(model).predict_chunk(obs).estimates is None


def test_adapter_takes_dict_observations_and_default_task():
    model = randomised_model(tiny_config(num_tasks=2, use_prev_obs=True))
    obs = np.random.default_rng(2).normal(size=(2, OBS_DIM)).astype(np.float32)
    prev = obs - 0.1
    from_kwargs = FlowChunkPolicy(model, seed=5).predict_chunk(
        obs, prev_obs=prev, task_index=np.array([1, 1])
    )
    from_dict = FlowChunkPolicy(model, seed=5).predict_chunk(
        {"observation": obs, "prev_observation": prev, "task_index": np.array([1, 1])}
    )
    from_default = FlowChunkPolicy(model, seed=5, task_index=1).predict_chunk(obs, prev_obs=prev)
    np.testing.assert_array_equal(from_kwargs.actions, from_dict.actions)
    np.testing.assert_array_equal(from_kwargs.actions, from_default.actions)
    with pytest.raises(ValueError, match="task_index"):
        FlowChunkPolicy(model).predict_chunk(obs, prev_obs=prev)
    with pytest.raises(ValueError, match="prev_obs"):
        FlowChunkPolicy(model, task_index=0).predict_chunk(obs)
    with pytest.raises(ValueError, match="obs"):
        FlowChunkPolicy(model, task_index=0).predict_chunk(obs[:, :2], prev_obs=prev)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"tail": 1}, "tail"),  # a variance needs two estimates
        ({"tail": 11}, "tail"),  # more than the M = 10 steps
        ({"num_steps": 0}, "num_steps"),
        ({"seed": -1}, "seed"),
        ({"task_index": 1}, "task_index"),  # a single-task model knows task 0 only
    ],
)
def test_bad_adapter_arguments_raise_naming_them(kwargs, name):
    model = FlowPolicy(tiny_config())
    with pytest.raises(ValueError, match=name):
        FlowChunkPolicy(model, **kwargs)


def test_caller_noise_is_used_as_is_and_leaves_the_generator_alone():
    model = randomised_model()
    obs = np.random.default_rng(6).normal(size=(2, OBS_DIM)).astype(np.float32)
    noise = np.random.default_rng(7).standard_normal((2, CHUNK, ACTION_DIM)).astype(np.float32)
    policy = FlowChunkPolicy(model, seed=0)
    with_noise = policy.predict_chunk({"observation": obs, "noise": noise})
    # the seed plays no part when the caller gives the noise
    same = FlowChunkPolicy(model, seed=99).predict_chunk(obs, noise=noise)
    np.testing.assert_array_equal(with_noise.actions, same.actions)
    # and the generator was not advanced: the next drawn chunk is the seed's first one
    np.testing.assert_array_equal(
        policy.predict_chunk(obs).actions, FlowChunkPolicy(model, seed=0).predict_chunk(obs).actions
    )
    # the noise is x_0: two Euler steps by hand, t = 1 then t = 0.5 (dt = -0.5)
    two_steps = FlowChunkPolicy(model, num_steps=2, tail=2).predict_chunk(obs, noise=noise)
    features = model.encode_observation(torch.from_numpy(obs))
    x0 = torch.from_numpy(noise)
    x1 = x0 - 0.5 * model.velocity(x0, 1.0, features)
    x2 = x1 - 0.5 * model.velocity(x1, 0.5, features)
    np.testing.assert_allclose(
        two_steps.actions, model.unnormalize_actions(x2).detach().numpy(), rtol=1e-5, atol=1e-5
    )
    with pytest.raises(ValueError, match="noise"):
        policy.predict_chunk(obs, noise=noise[:, :2])


def test_sampling_is_seeded_and_reseedable():
    model = randomised_model()
    obs = np.random.default_rng(3).normal(size=(2, OBS_DIM))
    first = FlowChunkPolicy(model, seed=11)
    second = FlowChunkPolicy(model, seed=11)
    a, b = first.predict_chunk(obs), second.predict_chunk(obs)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.variance, b.variance)
    following = first.predict_chunk(obs)  # the stream advances
    assert not np.allclose(following.actions, a.actions)
    first.reseed(11)
    np.testing.assert_array_equal(first.predict_chunk(obs).actions, a.actions)
    other = FlowChunkPolicy(model, seed=12).predict_chunk(obs)
    assert not np.allclose(other.actions, a.actions)


def test_adapter_drives_the_dvac_executors():
    model = randomised_model()
    obs = np.random.default_rng(4).normal(size=(3, OBS_DIM))
    for executor in (
        dvac.FixedHorizon(FlowChunkPolicy(model), 4, num_envs=3),
        dvac.DVACExecutor(FlowChunkPolicy(model), num_envs=3, record=True),
    ):
        for _ in range(8):
            action = executor.act(obs)
            assert action.shape == (3, ACTION_DIM) and np.all(np.isfinite(action))
        assert np.all(executor.policy_calls >= 1)


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------


def test_save_load_roundtrip_gives_identical_outputs(tmp_path):
    config = tiny_config(num_tasks=2, use_prev_obs=True)
    model = randomised_model(config)
    directory = save_checkpoint(model, config, tmp_path / "ckpt")
    assert (directory / CHECKPOINT_WEIGHTS_FILE).is_file()
    assert json.loads((directory / CHECKPOINT_CONFIG_FILE).read_text())["policy_config"] == (
        config.to_dict()
    )
    assert not list(directory.glob("*.tmp"))
    loaded = load_checkpoint(directory)
    assert loaded.config == config
    np.testing.assert_array_equal(loaded.stats.action_high, model.stats.action_high)
    for name, tensor in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], tensor, rtol=0, atol=0)
    obs = np.random.default_rng(5).normal(size=(4, OBS_DIM))
    kwargs = dict(prev_obs=obs * 0.9, task_index=np.array([0, 1, 0, 1]))
    original = FlowChunkPolicy(model, seed=2).predict_chunk(obs, **kwargs)
    restored = FlowChunkPolicy(loaded, seed=2).predict_chunk(obs, **kwargs)
    np.testing.assert_array_equal(original.actions, restored.actions)
    np.testing.assert_array_equal(original.variance, restored.variance)
    # the weights file path is accepted too
    assert load_checkpoint(directory / CHECKPOINT_WEIGHTS_FILE).config == config
    assert checkpoint_tasks(directory) is None


def test_task_names_are_stored_with_the_checkpoint(tmp_path):
    config = tiny_config(num_tasks=2)
    model = FlowPolicy(config)
    save_checkpoint(model, config, tmp_path, tasks=("reach-v3", "push-v3"))
    assert checkpoint_tasks(tmp_path) == ("reach-v3", "push-v3")
    stored = json.loads((tmp_path / CHECKPOINT_CONFIG_FILE).read_text())
    assert stored["tasks"] == ["reach-v3", "push-v3"]
    with pytest.raises(ValueError, match="tasks"):
        save_checkpoint(model, config, tmp_path, tasks=("reach-v3",))


def test_save_rejects_a_config_that_is_not_the_models(tmp_path):
    model = FlowPolicy(tiny_config())
    with pytest.raises(ValueError, match="config"):
        save_checkpoint(model, tiny_config(depth=3), tmp_path)


def test_missing_checkpoint_raises_naming_the_path(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_checkpoint(missing)
    save_checkpoint(FlowPolicy(tiny_config()), tiny_config(), tmp_path / "half")
    (tmp_path / "half" / CHECKPOINT_CONFIG_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=CHECKPOINT_CONFIG_FILE):
        load_checkpoint(tmp_path / "half")


@pytest.mark.parametrize(
    "corruption",
    ["garbage", "truncated", "bad_json", "unknown_field", "wrong_shape"],
)
def test_corrupt_checkpoint_raises_a_clear_error(tmp_path, corruption):
    config = tiny_config()
    directory = save_checkpoint(FlowPolicy(config), config, tmp_path / "ckpt")
    weights, config_file = directory / CHECKPOINT_WEIGHTS_FILE, directory / CHECKPOINT_CONFIG_FILE
    if corruption == "garbage":
        weights.write_bytes(b"\x00\x01 definitely not safetensors" * 10)
        culprit = weights
    elif corruption == "truncated":
        weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
        culprit = weights
    elif corruption == "bad_json":
        config_file.write_text("{ not json")
        culprit = config_file
    elif corruption == "unknown_field":
        document = json.loads(config_file.read_text())
        document["policy_config"]["colour"] = "blue"
        config_file.write_text(json.dumps(document))
        culprit = config_file
    else:  # a config that does not describe the stored weights
        document = json.loads(config_file.read_text())
        document["policy_config"]["width"] = 32
        config_file.write_text(json.dumps(document))
        culprit = weights
    with pytest.raises(CheckpointError, match=str(culprit)):
        load_checkpoint(directory)
    assert issubclass(CheckpointError, ValueError)
