"""The generic torch path: any nn.Module velocity field f(x, t, cond) as a ChunkPolicy."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dvac  # noqa: E402
from dvac.integrations import TorchFlowPolicy  # noqa: E402

H, D, OBS_DIM = 6, 3, 4


class PointMassField(torch.nn.Module):
    """The exact flow to the point mass a = cond @ W (per row): v = (x - a) / t, or (a - x) / (1 - t) flipped."""

    def __init__(self, flipped: bool = False) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.linspace(-1, 1, OBS_DIM * H * D).reshape(OBS_DIM, H * D))
        self.flipped = flipped

    def target(self, cond):
        return (cond @ self.w).reshape(-1, H, D)

    def forward(self, x, t, cond):
        a = self.target(cond)
        if self.flipped:  # GR00T: t = 0 is noise, x_t = (1 - t) n + t a
            return (a - x) / (1 - t)[:, None, None]
        return (x - a) / t[:, None, None]


class WigglyField(torch.nn.Module):
    """A field whose clean estimates keep moving: v = sin(3x) * t + cos(cond) (numpy twin below)."""

    def forward(self, x, t, cond):
        return torch.sin(3 * x) * t[:, None, None] + torch.cos(cond[:, :1, None]) * 0.5


def wiggly_numpy(cond):
    return lambda x, t: np.sin(3 * x) * t[:, None, None] + np.cos(cond[:, :1, None]) * 0.5


def obs(b: int = 3) -> np.ndarray:
    return np.sin(np.arange(b * OBS_DIM, dtype=np.float32).reshape(b, OBS_DIM))


@pytest.mark.parametrize("flipped", [False, True])
def test_point_mass_estimates_are_the_target_in_either_convention(flipped):
    module = PointMassField(flipped)
    policy = TorchFlowPolicy(module, H, D, num_steps=8, tail=4, convention="noise_at_0" if flipped else "noise_at_1")
    out = policy.predict_chunk(obs())
    target = module.target(torch.as_tensor(obs())).detach()
    torch.testing.assert_close(out.actions, target, atol=1e-5, rtol=1e-5)
    assert out.variance.shape == (3, H) and float(out.variance.abs().max()) < 1e-9
    assert out.nfe == 8


def test_matches_the_core_sampler_on_a_numpy_twin():
    policy = TorchFlowPolicy(WigglyField(), H, D, num_steps=10, tail=5, seed=7)
    out = policy.predict_chunk(obs())
    noise = torch.randn((3, H, D), generator=torch.Generator().manual_seed(7)).numpy().astype(np.float64)
    ref = dvac.sample(wiggly_numpy(obs().astype(np.float64)), noise, 10, tail=5)
    np.testing.assert_allclose(out.actions.numpy(), ref.actions, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out.variance.numpy(), ref.variance, rtol=1e-3, atol=1e-7)
    assert float(ref.variance.max()) > 1e-3


def test_runs_under_the_executor_reproducibly_with_postprocess_outside_the_variance():
    def run(seed):
        policy = TorchFlowPolicy(WigglyField(), H, D, num_steps=6, tail=3, seed=seed, postprocess=lambda a: 10 * a)
        executor = dvac.DVACExecutor(policy, dvac.DVAC(alpha=0.5, tail=3), num_envs=3, record=True)
        return [executor.act(obs()) for _ in range(10)], executor.records

    a1, r1 = run(0)
    a2, r2 = run(0)
    a3, _ = run(1)
    np.testing.assert_array_equal(np.stack(a1), np.stack(a2))
    assert not np.allclose(np.stack(a1), np.stack(a3))
    assert [r.n_exec for r in r1] == [r.n_exec for r in r2]
    plain = TorchFlowPolicy(WigglyField(), H, D, num_steps=6, tail=3, seed=0).predict_chunk(obs())
    scaled = TorchFlowPolicy(WigglyField(), H, D, num_steps=6, tail=3, seed=0, postprocess=lambda a: 10 * a).predict_chunk(obs())
    torch.testing.assert_close(scaled.actions, 10 * plain.actions)
    torch.testing.assert_close(scaled.variance, plain.variance)  # variance stays in the module's space


def test_dict_observations_and_bad_inputs():
    class DictField(torch.nn.Module):
        def forward(self, x, t, cond):
            return x * 0 + cond["state"][:, :1, None]

    out = TorchFlowPolicy(DictField(), H, D, num_steps=4, tail=2).predict_chunk({"state": obs(2)})
    assert out.actions.shape == (2, H, D)
    class ThreeWide(torch.nn.Module):  # a module trained for D=3, configured with action_dim=2
        def forward(self, x, t, cond):
            return torch.zeros(x.shape[0], x.shape[1], 3)

    with pytest.raises(ValueError, match=r"\(chunk_size=6, action_dim=2\), got shape \(3, 6, 3\)"):
        TorchFlowPolicy(ThreeWide(), H, 2, num_steps=4, tail=2).predict_chunk(obs())
    with pytest.raises(ValueError, match="tail must be <= num_steps=4"):
        TorchFlowPolicy(WigglyField(), H, D, num_steps=4, tail=5)
    with pytest.raises(ValueError, match="convention must be"):
        TorchFlowPolicy(WigglyField(), H, D, num_steps=4, tail=2, convention="t0_noise")
    with pytest.raises(ValueError, match=r"module must be callable as module\(x, t, cond\), got str"):
        TorchFlowPolicy("my_policy.safetensors", H, D, num_steps=4, tail=2)
    with pytest.raises(ValueError, match="chunk_size must be an integer >= 1"):
        TorchFlowPolicy(WigglyField(), 0, D, num_steps=4, tail=2)
