"""Diffusion (beyond the paper): x0-hat of diffusers DDIM / DDPM loops, and LeRobot's DiffusionPolicy."""

from __future__ import annotations

import importlib.util
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dvac  # noqa: E402
from dvac.integrations import (  # noqa: E402
    ConventionWarning,
    DVACLeRobotPolicy,
    SchedulerCapture,
    sample_with_scheduler,
)
from dvac.integrations.lerobot import LeRobotDiffusionCapture  # noqa: E402
from integrations._replicas import STATE_DIM, TinyDiffusionConfig, TinyDiffusionPolicy, TinyEpsilon  # noqa: E402

pytestmark = pytest.mark.skipif(importlib.util.find_spec("diffusers") is None,
                                reason="diffusers is not installed (pip install diffusers==0.42.1)")


def scheduler_class(name: str):
    """A diffusers scheduler class, imported when a test uses it: every xdist worker collects this file, and
    importing diffusers costs about 2.7 s of CPU."""
    import diffusers

    return getattr(diffusers, name)


def ddim(**kwargs):
    return scheduler_class("DDIMScheduler")(num_train_timesteps=50, beta_schedule="squaredcos_cap_v2",
                                            clip_sample=False, **kwargs)


def point_mass_epsilon(scheduler, target: torch.Tensor):
    """The exact epsilon predictor for data = a point mass a: eps = (x - sqrt(abar) a) / sqrt(1 - abar)."""

    def eps(x, t):
        abar = scheduler.alphas_cumprod[int(t)]
        return (x - abar.sqrt() * target) / (1 - abar).sqrt()

    return eps


def tiny_epsilon_fn(cond: torch.Tensor):
    net = TinyEpsilon(horizon=6, dim=2, cond_dim=STATE_DIM)
    return lambda x, t: net(x, torch.full((x.shape[0],), int(t)), cond).detach()


def test_point_mass_ddim_estimates_are_the_target_and_variance_vanishes():
    scheduler = ddim()
    target = torch.linspace(-0.8, 0.8, 2 * 6 * 2).reshape(2, 6, 2)
    noise = torch.randn(2, 6, 2, generator=torch.Generator().manual_seed(0))
    result = sample_with_scheduler(point_mass_epsilon(scheduler, target), scheduler, noise, 10, tail=4)
    torch.testing.assert_close(result.estimates, target[:, None].expand(2, 4, 6, 2), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(result.actions, target, atol=1e-4, rtol=1e-4)
    assert float(result.variance.abs().max()) < 1e-7
    assert result.nfe == 10 and result.times.tolist() == [15.0, 10.0, 5.0, 0.0]


@pytest.mark.parametrize("scheduler_name", ["DDIMScheduler", "DDPMScheduler"])
def test_last_x0_hat_is_the_returned_sample_and_capture_matches_the_loop(scheduler_name):
    scheduler_cls = scheduler_class(scheduler_name)
    scheduler = scheduler_cls(num_train_timesteps=50, beta_schedule="squaredcos_cap_v2", clip_sample=True)
    cond = torch.randn(3, STATE_DIM, generator=torch.Generator().manual_seed(1))
    eps = tiny_epsilon_fn(cond)
    noise = torch.randn(3, 6, 2, generator=torch.Generator().manual_seed(2))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConventionWarning)
        result = sample_with_scheduler(eps, scheduler, noise, 10, tail=5, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(result.estimates[:, -1], result.actions)
    assert float(result.variance.max()) > 1e-4  # (clipped x0-hat can sit at +-1: zero variance there)
    # an independent loop of our own, observed by SchedulerCapture: the same estimates and variance
    capture = SchedulerCapture(scheduler, tail=5)
    x0_hats = []
    with capture:
        scheduler.set_timesteps(10)
        x, generator = noise, torch.Generator().manual_seed(3)
        for t in scheduler.timesteps:
            out = scheduler.step(eps(x, t), t, x, generator=generator)
            x0_hats.append(out.pred_original_sample)
            x = out.prev_sample
    assert "step" not in vars(scheduler)  # unwrapped on exit
    out = capture.chunk_output(x)
    torch.testing.assert_close(x, result.actions)
    oracle = torch.stack(x0_hats[-5:], dim=1).double().numpy()
    np.testing.assert_allclose(out.variance.numpy(), oracle.var(axis=1).sum(-1), rtol=1e-4, atol=1e-9)


def test_return_dict_false_tuples_are_understood():
    scheduler = ddim()
    capture = SchedulerCapture(scheduler, tail=3)
    noise = torch.randn(1, 6, 2, generator=torch.Generator().manual_seed(0))
    eps = tiny_epsilon_fn(torch.zeros(1, STATE_DIM))
    with capture:
        scheduler.set_timesteps(4)
        x = noise
        for t in scheduler.timesteps:
            x = scheduler.step(eps(x, t), t, x, return_dict=False)[0]
    assert capture.chunk_output(x).variance.shape == (1, 6)


def test_a_scheduler_that_does_not_end_on_x0_hat_warns():
    scheduler = ddim(set_alpha_to_one=False)  # the last step lands on abar_0 < 1, not on x0-hat
    noise = torch.randn(2, 6, 2, generator=torch.Generator().manual_seed(0))
    with pytest.warns(ConventionWarning, match="set_alpha_to_one=True"):
        sample_with_scheduler(tiny_epsilon_fn(torch.zeros(2, STATE_DIM)), scheduler, noise, 5, tail=3)


def test_schedulers_without_x0_hat_or_step_are_refused():
    class NoX0:
        def set_timesteps(self, n):
            self.timesteps = torch.arange(n - 1, -1, -1)

        def step(self, model_output, timestep, sample):
            return (sample - 0.1 * model_output,)

    with pytest.raises(ValueError, match="pred_original_sample.*NoX0.step returned tuple"):
        sample_with_scheduler(lambda x, t: x, NoX0(), torch.zeros(1, 4, 2), 3, tail=2)
    with pytest.raises(ValueError, match="got object without step"):
        SchedulerCapture(object())
    with pytest.raises(ValueError, match="tail must be <= the 3 scheduler steps"):
        sample_with_scheduler(lambda x, t: x, ddim(), torch.zeros(1, 4, 2), 3, tail=4)


# ------------------------------------------------------------------------------- LeRobot DiffusionPolicy
def env_states(b: int, step: int) -> torch.Tensor:
    env = torch.arange(b, dtype=torch.float32)[:, None]
    return torch.cos(1.3 * env + 0.5 * step + torch.arange(STATE_DIM, dtype=torch.float32)[None])


def test_lerobot_diffusion_capture_keeps_the_returned_window():
    policy = TinyDiffusionPolicy()
    cfg = policy.config
    capture = LeRobotDiffusionCapture(policy, tail=4)
    batch = {"observation.state": torch.stack([env_states(2, 0), env_states(2, 1)], dim=1)}  # (B, n_obs, S)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConventionWarning)
        with capture:
            chunk = policy.predict_action_chunk(batch)
        out = capture.chunk_output(chunk)
    assert chunk.shape == (2, cfg.n_action_steps, cfg.action_dim)
    assert out.variance.shape == (2, cfg.n_action_steps) and out.nfe == cfg.num_inference_steps
    torch.testing.assert_close(capture.trace.last_estimate(), chunk)


def test_dvac_diffusion_policy_stacks_per_env_history_and_decides_per_env():
    b, steps, reset_at = 3, 18, 9
    policy = TinyDiffusionPolicy()
    wrapper = DVACLeRobotPolicy(policy, rule=dvac.DVAC(alpha=0.5, tail=4), record=True)
    for s in range(steps):
        if s == reset_at:
            wrapper.reset([2])  # environment 2 starts a new episode: its history refills
        action = wrapper.select_action({"observation.state": env_states(b, s)})
        assert action.shape == (b, 2)

    def global_step(r) -> int:  # the executor counts steps per episode
        return r.step + (reset_at if r.episode == 1 else 0)

    planned: dict[int, list[int]] = {}
    for r in wrapper.records:
        planned.setdefault(global_step(r), []).append(r.env_id)
    calls = policy.diffusion.seen_states  # (b, n_obs_steps, S) per policy call, in order
    assert len(calls) == len(planned)
    # every call saw exactly the replanning environments, each with its own previous and current state
    for s, stack in zip(sorted(planned), calls, strict=True):
        envs = sorted(planned[s])
        assert stack.shape == (len(envs), 2, STATE_DIM)
        for row, env in enumerate(envs):
            fresh = s == 0 or (env == 2 and s == reset_at)
            previous = s if fresh else s - 1  # a fresh history repeats the first observation
            torch.testing.assert_close(stack[row, 0], env_states(b, previous)[env])
            torch.testing.assert_close(stack[row, 1], env_states(b, s)[env])
    assert any(0 < len(envs) < b for envs in planned.values()), "decisions never diverged: vacuous test"
    assert planned[reset_at].count(2) == 1  # the reset environment replanned at once


def test_single_frame_diffusion_policy_gets_a_time_axis():
    policy = TinyDiffusionPolicy(TinyDiffusionConfig(n_obs_steps=1, n_action_steps=8))
    wrapper = DVACLeRobotPolicy(policy, rule=dvac.DVAC(tail=3))
    for s in range(4):
        assert wrapper.select_action({"observation.state": env_states(2, s)}).shape == (2, 2)
    assert policy.diffusion.seen_states[0].shape == (2, 1, STATE_DIM)
