"""The benchmark's environment settings (dvac.bench.envs.config): task names, seeds, EnvConfig validation."""

from __future__ import annotations

import pytest

from dvac.bench.envs import (
    CONDITIONS,
    EVAL_SEED_BASE,
    MAX_PATH_LENGTH,
    TASKS,
    EnvConfig,
    evaluation_seeds,
    resolve_task,
)

# -- task names -----------------------------------------------------------------------------------


def test_tasks_are_metaworlds_fifty_v3_tasks_and_each_has_an_expert():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP

    assert len(TASKS) == 50
    assert TASKS == tuple(ALL_V3_ENVIRONMENTS)
    assert set(TASKS) <= set(ENV_POLICY_MAP)


@pytest.mark.parametrize(
    ("name", "canonical"),
    [
        ("peg-insert-side", "peg-insert-side-v3"),
        ("peg-insert-side-v3", "peg-insert-side-v3"),
        (" Pick_Place ", "pick-place-v3"),
        ("BUTTON-PRESS-TOPDOWN-V3", "button-press-topdown-v3"),
    ],
)
def test_resolve_task_normalizes(name, canonical):
    assert resolve_task(name) == canonical


def test_resolve_task_suggests_close_names():
    with pytest.raises(ValueError, match=r"did you mean 'peg-insert-side-v3'"):
        resolve_task("peg-insert-sde")
    with pytest.raises(ValueError, match="unknown MetaWorld task 'zzz'"):
        resolve_task("zzz")
    with pytest.raises(ValueError, match="task must be a string"):
        resolve_task(3)


def test_evaluation_seeds_are_disjoint_from_training_seeds():
    seeds = evaluation_seeds(5)
    assert seeds == [EVAL_SEED_BASE + i for i in range(5)]
    assert evaluation_seeds(2, offset=10) == [EVAL_SEED_BASE + 10, EVAL_SEED_BASE + 11]
    assert min(seeds) >= EVAL_SEED_BASE
    with pytest.raises(ValueError, match="num_episodes must be an integer >= 0"):
        evaluation_seeds(-1)
    with pytest.raises(ValueError, match="num_episodes must be an integer"):
        evaluation_seeds(True)
    with pytest.raises(ValueError, match="offset must be an integer >= 0"):
        evaluation_seeds(2, offset=-1)


# -- EnvConfig --------------------------------------------------------------------------------


def test_env_config_defaults_and_normalization():
    config = EnvConfig("pick-place")
    assert config.task == "pick-place-v3"
    assert config.condition == "clean"
    assert 200 <= config.max_episode_steps <= MAX_PATH_LENGTH
    assert 0.04 <= config.perturbation_magnitude <= 0.06
    first, last = config.perturbation_step_range
    assert 0 <= first <= last < config.max_episode_steps
    assert EnvConfig("pick-place", perturbation_step_range=[3, 9]).perturbation_step_range == (3, 9)
    assert set(CONDITIONS) == {"clean", "perturbed", "actuation_noise", "obs_noise"}
    assert config.to_dict()["perturbation_step_range"] == list(config.perturbation_step_range)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"task": "no-such-task"}, "unknown MetaWorld task"),
        ({"condition": "noisy"}, "condition"),
        ({"max_episode_steps": MAX_PATH_LENGTH + 1}, "max_episode_steps"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"max_episode_steps": 10.0}, "max_episode_steps"),
        ({"perturbation_magnitude": 0.0}, "perturbation_magnitude"),
        ({"perturbation_magnitude": 1.0}, "perturbation_magnitude"),
        ({"perturbation_magnitude": float("nan")}, "perturbation_magnitude"),
        ({"perturbation_step_range": (20, 10)}, "perturbation_step_range"),
        (
            {
                "perturbation_step_range": (5, 300),
                "max_episode_steps": 300,
                "condition": "perturbed",
            },
            "perturbation_step_range",
        ),
        ({"perturbation_step_range": (1, 2, 3)}, "perturbation_step_range"),
        ({"perturbation_step_range": (-1, 2)}, "perturbation_step_range"),
        ({"actuation_noise_std": -0.1}, "actuation_noise_std"),
        ({"obs_noise_std": float("inf")}, "obs_noise_std"),
        ({"terminate_on_success": 1}, "terminate_on_success"),
    ],
)
def test_env_config_rejects_bad_values(kwargs, needle):
    kwargs = {"task": "reach", **kwargs}
    with pytest.raises(ValueError, match=needle):
        EnvConfig(**kwargs)


def test_schedule_options_are_validated_and_left_out_of_to_dict_at_defaults():
    import dataclasses

    from dvac.bench.envs.config import _OPTIONAL_FIELDS

    defaults = {f.name: f.default for f in dataclasses.fields(EnvConfig)}
    assert all(defaults[name] == value for name, value in _OPTIONAL_FIELDS.items())
    assert not set(_OPTIONAL_FIELDS) & set(EnvConfig("push").to_dict())
    config = EnvConfig("push", condition="perturbed", perturbation_count=2, perturbation_while_operating=True)
    assert config.to_dict()["perturbation_count"] == 2 and config.to_dict()["perturbation_while_operating"]
    with pytest.raises(ValueError, match="perturbation_count must be at most the 3 steps"):
        EnvConfig("push", condition="perturbed", perturbation_step_range=(5, 7), perturbation_count=4)
    with pytest.raises(ValueError, match="perturbation_count must be an integer >= 1"):
        EnvConfig("push", perturbation_count=0)
    with pytest.raises(ValueError, match="perturbation_while_operating must be True or False"):
        EnvConfig("push", perturbation_while_operating=1)


def test_clean_config_accepts_a_window_longer_than_a_short_episode():
    # The window is only used (and checked against the episode length) under "perturbed".
    assert (
        EnvConfig("reach", max_episode_steps=10, perturbation_step_range=(5, 40)).max_episode_steps
        == 10
    )
    with pytest.raises(ValueError, match="perturbation_step_range"):
        EnvConfig(
            "reach", condition="perturbed", max_episode_steps=10, perturbation_step_range=(5, 40)
        )
