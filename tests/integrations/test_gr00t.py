"""GR00T-style flow heads: t = 0 is NOISE, integer time buckets, capture by forward hooks."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dvac  # noqa: E402
from dvac.integrations import CaptureChunkPolicy, ConventionWarning, Gr00tFlowCapture  # noqa: E402
from integrations._replicas import STATE_DIM, TinyGr00tHead, row_noise  # noqa: E402


def inputs(b: int):
    state = torch.sin(torch.arange(b * STATE_DIM, dtype=torch.float32).reshape(b, STATE_DIM))
    return state, torch.zeros(b, dtype=torch.long)


@torch.no_grad()
def oracle(head: TinyGr00tHead, state, embodiment):
    """An independent forward-time Euler loop: z_i = x_i + (1 - t_i) v_i with t_i = i / M (t = 0 noise)."""
    m = head.num_inference_timesteps
    x = row_noise(state, head.action_horizon, head.action_dim)
    zs = []
    for i in range(m):
        t = i / m
        features = head.action_encoder(x, torch.full((x.shape[0],), int(t * head.num_timestep_buckets)), embodiment)
        tokens = torch.cat([head.state_encoder(state)[:, None, :], features], dim=1)
        v = head.action_decoder(head.model(tokens) + tokens, embodiment)[:, -head.action_horizon :]
        zs.append(x + (1 - t) * v)
        x = x + v / m
    return torch.stack(zs, dim=1), x


def test_hooks_capture_the_flipped_estimates_and_end_on_the_chunk():
    head = TinyGr00tHead(action_dim=5, num_inference_timesteps=4)
    state, embodiment = inputs(3)
    capture = Gr00tFlowCapture(head, tail=3, action_dim=3, num_timestep_buckets=1000)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConventionWarning)
        with capture:
            pred = head.get_action(state, embodiment)["action_pred"]
        out = capture.chunk_output(pred[..., :3])
    zs, x_final = oracle(head, state, embodiment)
    torch.testing.assert_close(pred, x_final)
    torch.testing.assert_close(capture.trace.estimates(), zs[:, -3:, :, :3], atol=1e-6, rtol=1e-5)
    expected = zs[:, -3:, :, :3].double().numpy().var(axis=1).sum(-1)
    np.testing.assert_allclose(out.variance.numpy(), expected, rtol=1e-4, atol=1e-9)
    assert out.nfe == 4 and float(out.variance.max()) > 1e-4
    assert capture.trace.times() == [0.25, 0.5, 0.75]  # continuous grid times, t = 0 was noise
    assert not head.action_encoder._forward_pre_hooks and not head.action_decoder._forward_hooks


def test_reading_the_head_with_the_pi0_convention_warns_with_the_fix():
    head = TinyGr00tHead()
    state, embodiment = inputs(2)
    capture = Gr00tFlowCapture(head, tail=2, convention="noise_at_1")
    with capture:
        pred = head.get_action(state, embodiment)["action_pred"]
    with pytest.warns(ConventionWarning, match="pass convention='noise_at_0'"):
        capture.chunk_output(pred)


def test_a_wrong_step_count_is_detected_from_the_time_buckets():
    head = TinyGr00tHead(num_inference_timesteps=4)
    state, embodiment = inputs(1)
    capture = Gr00tFlowCapture(head, tail=2, num_steps=5, num_timestep_buckets=1000)
    with pytest.warns(ConventionWarning, match="time bucket"), capture:
        head.get_action(state, embodiment)


def test_gr00t_chunk_policy_runs_under_the_dvac_executor():
    head = TinyGr00tHead(action_horizon=6, action_dim=4)
    capture = Gr00tFlowCapture(head, tail=3)

    def predict(obs):
        state = torch.as_tensor(obs, dtype=torch.float32)
        return head.get_action(state, torch.zeros(len(obs), dtype=torch.long))["action_pred"]

    policy = CaptureChunkPolicy(predict, capture, chunk_size=6, action_dim=4)
    executor = dvac.DVACExecutor(policy, dvac.DVAC(alpha=0.5, tail=3), num_envs=2, record=True)
    for step in range(12):
        obs = np.sin(np.arange(2 * STATE_DIM).reshape(2, STATE_DIM) + 0.3 * step)
        assert executor.act(obs).shape == (2, 4)
    assert executor.policy_calls.min() >= 2
    assert all(1 <= r.n_exec <= 6 for r in executor.records)


def test_bad_heads_and_shapes_are_refused():
    with pytest.raises(ValueError, match=r"head\.action_encoder.*has children \['inp'\]"):
        class NotAHead(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.inp = torch.nn.Linear(2, 2)

        Gr00tFlowCapture(NotAHead(), num_steps=4, action_horizon=4)
    with pytest.raises(ValueError, match="tail must be <= num_steps=4"):
        Gr00tFlowCapture(TinyGr00tHead(), tail=5)
    head = TinyGr00tHead(action_dim=5)
    capture = Gr00tFlowCapture(head, tail=2, action_dim=7)
    state, embodiment = inputs(1)
    with pytest.raises(ValueError, match="action-dimension mismatch"), capture:
        head.get_action(state, embodiment)
