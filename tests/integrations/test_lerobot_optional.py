"""The LeRobot adapter against the real lerobot package (optional: skipped when lerobot is not importable).

lerobot needs Python >= 3.12 and pins its own torch, so it is never installed into the project's venv.
docs/integrations.md ("Running the optional LeRobot test") shows how to run this file in a separate venv.
Nothing here downloads weights: the policies are built from tiny configs.
"""

from __future__ import annotations

import inspect
import warnings

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip(
    "lerobot",
    reason="lerobot is not importable (it needs Python >= 3.12 and its own torch pin); run this test in a "
    "separate venv as docs/integrations.md describes",
)

import dvac  # noqa: E402
from dvac.integrations import ConventionWarning, DVACLeRobotPolicy, LeRobotFlowCapture  # noqa: E402
from integrations._replicas import STATE_DIM, TinyFlowConfig, TinyFlowModel, TinyFlowPolicy  # noqa: E402


def test_real_flow_models_expose_denoise_step_with_x_t_and_timestep():
    """The contract the capture relies on, read from the installed lerobot's classes (nothing is built)."""
    checked = 0
    for module, name in [
        ("lerobot.policies.pi0.modeling_pi0", "PI0Pytorch"),
        ("lerobot.policies.pi05.modeling_pi05", "PI05Pytorch"),
        ("lerobot.policies.smolvla.modeling_smolvla", "VLAFlowMatching"),
    ]:
        try:
            cls = getattr(__import__(module, fromlist=[name]), name)
        except ImportError as error:  # e.g. transformers missing from this venv
            warnings.warn(f"skipped {module}: {error}", stacklevel=1)
            continue
        params = inspect.signature(cls.denoise_step).parameters
        assert "x_t" in params and "timestep" in params, f"{name}.denoise_step{inspect.signature(cls.denoise_step)}"
        checked += 1
    if checked == 0:
        pytest.skip("none of lerobot's flow models could be imported here")


def test_capture_on_lerobots_own_euler_loop():
    from lerobot.policies.common.flow_matching import euler_integrate

    class RealLoopModel(TinyFlowModel):
        @torch.no_grad()
        def sample_actions(self, state, noise=None):
            self.calls.append(state.shape[0])
            noise = self.sample_noise(state) if noise is None else noise
            return euler_integrate(
                lambda input_x_t, current_timestep: self.denoise_step(state=state, x_t=input_x_t, timestep=current_timestep),
                noise,
                self.config.num_inference_steps,
            )

    policy = TinyFlowPolicy(TinyFlowConfig(), model_cls=RealLoopModel)
    state = torch.sin(torch.arange(3 * STATE_DIM, dtype=torch.float32).reshape(3, STATE_DIM))
    capture = LeRobotFlowCapture(policy, tail=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConventionWarning)
        with capture:
            chunk = policy.predict_action_chunk({"observation.state": state})
        out = capture.chunk_output(chunk)
    torch.testing.assert_close(capture.trace.last_estimate(), chunk, atol=1e-5, rtol=1e-5)
    assert out.variance.shape == (3, 8) and out.nfe == policy.config.num_inference_steps


def test_real_diffusion_policy_under_dvac():
    pytest.importorskip("diffusers", reason="lerobot's DiffusionPolicy needs diffusers (pip install 'lerobot[diffusion]')")
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    config = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(4,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        horizon=16, n_obs_steps=2, n_action_steps=8, down_dims=(16, 32), diffusion_step_embed_dim=16,
        noise_scheduler_type="DDIM", num_train_timesteps=50, num_inference_steps=10,
    )
    torch.manual_seed(0)
    policy = DiffusionPolicy(config)
    wrapper = DVACLeRobotPolicy(policy, rule=dvac.DVAC(alpha=1.0, tail=4), record=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConventionWarning)
        for step in range(12):
            batch = {
                "observation.state": torch.randn(2, STATE_DIM) * 0.1 + step * 0.01,
                "observation.environment_state": torch.randn(2, 4) * 0.1,
            }
            assert wrapper.select_action(batch).shape == (2, 2)
    assert wrapper.records and all(1 <= r.n_exec <= 8 for r in wrapper.records)
