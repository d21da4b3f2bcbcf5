"""Episodes of the benchmark's MetaWorld envs for the env tests: a plain rollout and a perturbed one."""

from __future__ import annotations

import numpy as np

from dvac.bench.envs import EnvConfig, make_env

ZERO_ACTION = np.zeros(4, dtype=np.float32)


def run_episode(env, policy, *, seed=None, actions=None):
    """One episode; returns (observations incl. the initial one, infos, commanded actions)."""
    obs, _ = env.reset(seed=seed)
    observations, infos, commanded = [obs], [], []
    while True:
        step = len(infos)
        if actions is not None:
            action = actions[step] if step < len(actions) else ZERO_ACTION
        else:
            action = policy(obs)
        commanded.append(np.asarray(action))
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            return np.array(observations), infos, commanded


def perturbed_episode(task, seed, policy=lambda obs: ZERO_ACTION, **config):
    """One episode under the perturbed condition; returns (env, observations, infos, the displaced steps)."""
    config = {"max_episode_steps": 60, "perturbation_step_range": (5, 15), **config}
    env = make_env(EnvConfig(task, condition="perturbed", **config), seed=seed)
    observations, infos, _ = run_episode(env, policy)
    flagged = [i for i, info in enumerate(infos) if info["perturbed"]]
    return env, observations, infos, flagged
