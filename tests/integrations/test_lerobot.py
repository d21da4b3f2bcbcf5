"""LeRobot adapter on structural replicas of LeRobot's sampling loops (no lerobot install needed)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dvac  # noqa: E402
from dvac.integrations import ConventionWarning, DVACLeRobotPolicy, LeRobotFlowCapture  # noqa: E402
from dvac.integrations.lerobot import LeRobotChunkPolicy  # noqa: E402
from integrations._replicas import (  # noqa: E402
    STATE_DIM,
    Feature,
    OpenpiPortModel,
    TinyFlowConfig,
    TinyFlowModel,
    TinyFlowPolicy,
)

MODELS = [TinyFlowModel, OpenpiPortModel]


def states(b: int, step: int = 0) -> torch.Tensor:
    """Per-environment states that differ across environments and drift with the control step."""
    env = torch.arange(b, dtype=torch.float32)[:, None]
    return torch.sin(0.9 * env + 0.37 * step + torch.arange(STATE_DIM, dtype=torch.float32)[None]) * (1 + 0.2 * env)


@torch.no_grad()
def oracle_estimates(policy: TinyFlowPolicy, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """An independent Euler loop: all M clean estimates z_i = x_i - t_i v_i (real dims) and x_M."""
    cfg = policy.config
    m = cfg.num_inference_steps
    x = policy.model.sample_noise(state)
    zs = []
    for i in range(m):
        t = 1.0 - i / m
        v = policy.model.velocity(x, torch.full((x.shape[0],), t), state)
        zs.append((x - t * v)[..., : cfg.action_dim])
        x = x - v / m
    return torch.stack(zs, dim=1), x[..., : cfg.action_dim]


def numpy_tail_variance(estimates: torch.Tensor, tail: int) -> np.ndarray:
    z = estimates[:, -tail:].double().numpy()
    return z.var(axis=1).sum(axis=-1)


@pytest.mark.parametrize("model_cls", MODELS)
def test_capture_last_estimate_is_the_chunk_and_matches_an_independent_loop(model_cls):
    policy = TinyFlowPolicy(model_cls=model_cls)
    batch = {"observation.state": states(3)}
    capture = LeRobotFlowCapture(policy, tail=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConventionWarning)
        with capture:
            chunk = policy.predict_action_chunk(batch)
        out = capture.chunk_output(chunk)
    assert chunk.shape == (3, 8, 4)
    torch.testing.assert_close(capture.trace.last_estimate(), chunk, atol=1e-5, rtol=1e-5)
    all_z, x_final = oracle_estimates(policy, batch["observation.state"])
    torch.testing.assert_close(chunk, x_final, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(capture.trace.estimates(), all_z[:, -4:], atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(out.variance.numpy(), numpy_tail_variance(all_z, 4), rtol=1e-4, atol=1e-7)
    assert out.nfe == policy.config.num_inference_steps
    assert float(out.variance.max()) > 1e-4  # the tiny field's estimates do move: a non-trivial oracle


def test_padded_action_dims_are_excluded_from_the_variance():
    policy = TinyFlowPolicy(TinyFlowConfig(max_action_dim=6, action_dim=2))
    state = states(2)
    capture = LeRobotFlowCapture(policy, tail=5)
    with capture:
        chunk = policy.predict_action_chunk({"observation.state": state})
    variance = capture.chunk_output(chunk).variance.numpy()
    all_z_real, _ = oracle_estimates(policy, state)
    np.testing.assert_allclose(variance, numpy_tail_variance(all_z_real, 5), rtol=1e-4, atol=1e-7)
    # with the padding counted the variance would differ: the padded dims do move
    cfg_full = TinyFlowConfig(max_action_dim=6, action_dim=6)
    full = TinyFlowPolicy(cfg_full)
    all_z_full, _ = oracle_estimates(full, state)
    assert np.abs(numpy_tail_variance(all_z_full, 5) - variance).max() > 1e-4


def test_capture_removes_its_wrapper_and_leaves_the_class_alone():
    policy = TinyFlowPolicy()
    capture = LeRobotFlowCapture(policy, tail=3)
    with capture:
        assert "denoise_step" in vars(policy.model)
        policy.predict_action_chunk({"observation.state": states(1)})
    assert "denoise_step" not in vars(policy.model)
    assert type(policy.model).denoise_step is TinyFlowModel.denoise_step
    # outside the capture nothing is recorded
    steps = capture.trace.num_steps
    policy.predict_action_chunk({"observation.state": states(1)})
    assert capture.trace.num_steps == steps


def test_per_step_time_tensors_of_a_hard_prefix():
    """A sampler that passes per-step (B, H) times, 0 on a clamped prefix: there z = x = the prefix.

    (No LeRobot 0.6.1 policy samples this way; the path is checked on this replica only.)"""
    policy = TinyFlowPolicy()
    cfg = policy.config
    state = states(2)
    prefix = torch.full((2, cfg.chunk_size, cfg.max_action_dim), 0.25)
    mask = torch.zeros(2, cfg.chunk_size, cfg.max_action_dim, dtype=torch.bool)
    mask[:, :3] = True
    policy.model.hard_prefix = (prefix, mask)
    capture = LeRobotFlowCapture(policy, tail=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConventionWarning)
        with capture:
            chunk = policy.predict_action_chunk({"observation.state": state})
        out = capture.chunk_output(chunk)
    z = capture.trace.estimates()
    torch.testing.assert_close(z[:, :, :3], torch.full_like(z[:, :, :3], 0.25))
    assert torch.all(out.variance[:, :3] == 0)
    assert torch.all(out.variance[:, 3:] > 0)


def test_wrong_time_convention_warns_with_the_fix():
    policy = TinyFlowPolicy()
    capture = LeRobotFlowCapture(policy, tail=4, convention="noise_at_0")
    with capture:
        chunk = policy.predict_action_chunk({"observation.state": states(2)})
    with pytest.warns(ConventionWarning, match="pass convention='noise_at_1'"):
        capture.chunk_output(chunk)


def test_a_policy_without_a_recognizable_sampler_is_refused_by_name():
    class ACTLike:
        config = TinyFlowConfig()

        def __init__(self):
            self.model = torch.nn.Linear(2, 2)

        def predict_action_chunk(self, batch):
            return torch.zeros(1, 8, 4)

    with pytest.raises(ValueError, match=r"policy\.model\.denoise_step.*got ACTLike.*policy\.model is Linear"):
        DVACLeRobotPolicy(ACTLike())
    with pytest.raises(ValueError, match="denoise_step"):
        LeRobotFlowCapture(ACTLike())


def test_denoise_step_without_x_t_and_timestep_is_refused():
    class OtherNames(TinyFlowModel):
        def denoise_step(self, state, noisy, t):  # noqa: D102
            return self.velocity(noisy, t, state)

    policy = TinyFlowPolicy(model_cls=OtherNames)
    with pytest.raises(ValueError, match=r"lacks \['x_t', 'timestep'\]"):
        LeRobotFlowCapture(policy)
    LeRobotFlowCapture(policy, x_name="noisy", t_name="t")  # the names are configurable


def test_action_dimension_mismatches_raise_value_errors():
    too_wide = TinyFlowPolicy(TinyFlowConfig(max_action_dim=6, action_dim=4))
    too_wide.config.output_features = {"action": Feature((7,))}
    with pytest.raises(ValueError, match="action-dimension mismatch.*7.*max_action_dim=6"):
        LeRobotFlowCapture(too_wide)

    class WrongSlice(TinyFlowPolicy):
        def predict_action_chunk(self, batch):
            return self.model.sample_actions(batch["observation.state"])[:, :, :3]  # 3 != 4 real dims

    chunk_policy = LeRobotChunkPolicy(WrongSlice(), tail=3)
    with pytest.raises(ValueError, match="action-dimension mismatch"):
        chunk_policy.predict_chunk({"observation.state": states(1)})
    with pytest.raises(ValueError, match="output_features"):
        bad = TinyFlowPolicy()
        bad.config.output_features = {}
        LeRobotChunkPolicy(bad)


def test_fewer_steps_than_the_tail_is_a_clear_error():
    policy = TinyFlowPolicy(TinyFlowConfig(num_inference_steps=3))
    capture = LeRobotFlowCapture(policy, tail=5)
    with capture:
        chunk = policy.predict_action_chunk({"observation.state": states(1)})
    with pytest.raises(ValueError, match="ran 3 denoising steps, fewer than tail L=5"):
        capture.chunk_output(chunk)


# ------------------------------------------------------------------------------------ DVACLeRobotPolicy
def run_episode(wrapper: DVACLeRobotPolicy, b: int, steps: int, start: int = 0) -> list[torch.Tensor]:
    return [wrapper.select_action({"observation.state": states(b, s), "task": "pick the cube"})
            for s in range(start, start + steps)]


def test_select_action_executes_per_env_dvac_lengths_with_sub_batch_replanning():
    b, steps = 3, 40
    policy = TinyFlowPolicy()
    rule = dvac.DVAC(alpha=0.5, tail=4)
    wrapper = DVACLeRobotPolicy(policy, rule=rule, record=True)
    actions = run_episode(wrapper, b, steps)
    assert all(a.shape == (b, 4) and a.dtype == torch.float32 for a in actions)

    records = wrapper.records
    # 1) each environment's decisions are those of its own DVAC window (a fresh rule per environment)
    for env in range(b):
        own = [r for r in records if r.env_id == env]
        solo = dvac.DVAC(alpha=0.5, tail=4)
        expected = [int(solo.decide(np.asarray([r.variance]))[0]) for r in own]
        assert [r.n_exec for r in own] == expected
        # and the chunk executed is the one planned from that environment's own observation
        for r in own:
            solo_chunk = policy.predict_action_chunk({"observation.state": states(b, r.step)[env : env + 1]})[0]
            for k in range(r.n_exec):
                if r.step + k < steps:
                    torch.testing.assert_close(actions[r.step + k][env], solo_chunk[k], atol=1e-5, rtol=1e-5)
        # the queue ran exactly N_exec actions: the next plan comes N_exec steps later
        plan_steps = [r.step for r in own]
        assert plan_steps == list(np.cumsum([0] + [r.n_exec for r in own[:-1]]))

    # 2) sub-batch replanning: each model call had exactly the environments that planned at that step
    per_step = {}
    for r in records:
        per_step[r.step] = per_step.get(r.step, 0) + 1
    dvac_calls = policy.model.calls[: len(per_step)]
    assert dvac_calls == [per_step[s] for s in sorted(per_step)]
    assert any(0 < n < b for n in dvac_calls), "decisions never diverged across environments: vacuous test"
    assert len({r.n_exec for r in records}) > 1
    # 3) the non-batched "task" string reached every call
    assert all(batch["task"] == "pick the cube" for batch in policy.seen_batches[: len(per_step)])


def test_reset_clears_queues_and_windows():
    b = 2
    policy = TinyFlowPolicy()
    wrapper = DVACLeRobotPolicy(policy, rule=dvac.DVAC(alpha=0.5, tail=4), record=True)
    run_episode(wrapper, b, 7)
    wrapper.reset()
    calls_before = len(policy.model.calls)
    after = run_episode(wrapper, b, 5, start=100)
    assert policy.model.calls[calls_before] == b  # every queue was cleared: all environments replan
    fresh_policy = TinyFlowPolicy()
    fresh = DVACLeRobotPolicy(fresh_policy, rule=dvac.DVAC(alpha=0.5, tail=4), record=True)
    fresh_actions = run_episode(fresh, b, 5, start=100)
    for a, f in zip(after, fresh_actions, strict=True):  # same decisions as a wrapper that never ran
        torch.testing.assert_close(a, f)
    assert [r.n_exec for r in wrapper.records if r.episode == 1] == [r.n_exec for r in fresh.records]


def test_reset_of_one_environment_only():
    b = 3
    policy = TinyFlowPolicy()
    wrapper = DVACLeRobotPolicy(policy, rule=dvac.DVAC(alpha=0.5, tail=4), record=True)
    run_episode(wrapper, b, 2)
    wrapper.reset([1])
    calls_before = len(policy.model.calls)
    wrapper.select_action({"observation.state": states(b, 2)})
    new = [r for r in wrapper.records if r.step == 0 and r.episode == 1]
    assert [r.env_id for r in new] == [1]  # only environment 1 replanned (the others still had actions)
    assert policy.model.calls[calls_before] == 1
    solo = dvac.DVAC(alpha=0.5, tail=4)  # its window was cleared: decided as a first chunk
    assert new[0].n_exec == int(solo.decide(np.asarray([new[0].variance]))[0])


def test_dvac_policy_checks_batch_size_and_forwards_attributes():
    policy = TinyFlowPolicy()
    wrapper = DVACLeRobotPolicy(policy, rule=dvac.DVAC(tail=3))
    assert wrapper.config is policy.config  # forwarded
    wrapper.select_action({"observation.state": states(2)})
    with pytest.raises(ValueError, match="batch has 3 rows"):
        wrapper.select_action({"observation.state": states(3)})
    wrapper.reset()  # a full reset may start a batch of another size (LeRobot's last rollout batch)
    assert wrapper.select_action({"observation.state": states(3)}).shape == (3, 4)
    assert wrapper.rule.num_envs == 3
    with pytest.raises(ValueError, match="rule must be"):
        DVACLeRobotPolicy(policy, rule="paper")


def test_a_batch_entry_of_another_leading_dimension_is_refused_by_name():
    """The mix-up it prevents: with only environments 0 and 2 replanning, a 2-row state would be read as
    the states of rows 0 and 1. A single task string stays shared; a list of B tasks is per environment."""
    b = 3
    policy = TinyFlowPolicy()
    wrapper = DVACLeRobotPolicy(policy, rule=dvac.DVAC(alpha=0.5, tail=4))
    with pytest.raises(ValueError, match=r"disagree on the number of environments B: \{'observation.image': 3, 'observation.state': 2\}"):
        wrapper.select_action({"observation.image": torch.zeros(b, 1), "observation.state": states(2)})
    with pytest.raises(ValueError, match=r"batch\['task'\] has leading dimension 2"):
        wrapper.select_action({"observation.state": states(b), "task": ["a", "b"]})
    wrapper.select_action({"observation.state": states(b), "task": "one task for all"})
    wrapper.select_action({"observation.state": states(b, 1), "task": ["a", "b", "c"]})
    assert policy.seen_batches[0]["task"] == "one task for all"


def test_the_wrapper_is_a_torch_module_that_forwards_to_the_policy():
    policy = TinyFlowPolicy()
    wrapper = DVACLeRobotPolicy(policy, rule=dvac.DVAC(tail=3))
    assert isinstance(wrapper, torch.nn.Module)  # LeRobot's rollout asserts it
    assert wrapper.config is policy.config and wrapper.model is policy.model
    wrapper.eval()
    assert not wrapper.training
    chunk = wrapper.predict_action_chunk({"observation.state": states(2)})
    vanilla = policy.predict_action_chunk({"observation.state": states(2)})
    n = int(wrapper.last_n_exec.min())  # DVAC's trusted prefix of the same (deterministic) chunk
    assert chunk.shape == (2, n, vanilla.shape[-1]) and torch.equal(chunk, vanilla[:, :n])
    with pytest.raises(ValueError, match="no sampling arguments"):
        wrapper.select_action({"observation.state": states(2)}, noise=torch.zeros(1))
    with pytest.raises(AttributeError):
        wrapper._nope  # noqa: B018


def test_aloha_adaptation_warns_about_the_aloha_encoding_not_the_convention():
    class AlohaPolicy(TinyFlowPolicy):
        def predict_action_chunk(self, batch):
            chunk = super().predict_action_chunk(batch)
            chunk[:, :, 1] *= -1  # what SmolVLA's _pi_aloha_encode_actions does to joints 1, 2, 8, 9
            return chunk

    policy = AlohaPolicy()
    policy.config.adapt_to_pi_aloha = True
    capture = LeRobotFlowCapture(policy, tail=4)
    with capture:
        chunk = policy.predict_action_chunk({"observation.state": states(2)})
    with pytest.warns(ConventionWarning, match="adapt_to_pi_aloha") as caught:
        capture.chunk_output(chunk)
    assert "pass convention=" not in str(caught[0].message)
    with warnings.catch_warnings():  # DVACLeRobotPolicy skips the check for it
        warnings.simplefilter("error", ConventionWarning)
        DVACLeRobotPolicy(policy, rule=dvac.DVAC(tail=4)).select_action({"observation.state": states(2)})


def test_torch_compile_with_graph_breaks_still_captures():
    policy = TinyFlowPolicy()
    state = states(2)
    reference = LeRobotFlowCapture(policy, tail=4)
    with reference:
        expected = policy.predict_action_chunk({"observation.state": state})
    expected_variance = reference.chunk_output(expected).variance
    policy.model.sample_actions = torch.compile(policy.model.sample_actions, backend="eager")
    capture = LeRobotFlowCapture(policy, tail=4)
    with capture:
        chunk = policy.predict_action_chunk({"observation.state": state})
    out = capture.chunk_output(chunk)
    torch.testing.assert_close(chunk, expected)
    torch.testing.assert_close(out.variance, expected_variance)


def test_rtc_guidance_is_outside_the_hook_so_the_recorded_velocity_is_unguided():
    """RTC calls the original denoise_step, then corrects the velocity outside it (here a simple pull)."""

    class RTCLikeModel(TinyFlowModel):
        unguided: list = []

        @torch.no_grad()
        def sample_actions(self, state, noise=None):
            x = self.sample_noise(state)
            m = self.config.num_inference_steps
            for step in range(m):
                t = torch.full((x.shape[0],), 1.0 - step / m)
                v = self.denoise_step(state=state, x_t=x, timestep=t)
                self.unguided.append((x.clone(), t.clone(), v.clone()))
                guided = v - 0.5 * (0.3 - (x - t[:, None, None] * v))  # pull the estimate towards 0.3
                x = x - guided / m
            return x

    policy = TinyFlowPolicy(model_cls=RTCLikeModel)
    capture = LeRobotFlowCapture(policy, tail=3)
    with capture:
        chunk = policy.predict_action_chunk({"observation.state": states(2)})
    unguided = [(x - t[:, None, None] * v)[..., :4] for x, t, v in policy.model.unguided[-3:]]
    torch.testing.assert_close(capture.trace.estimates(), torch.stack(unguided, dim=1))
    with pytest.warns(ConventionWarning):
        capture.chunk_output(chunk)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConventionWarning)
        assert capture.chunk_output(chunk, check=False).variance.shape == (2, 8)


def test_a_processed_batch_keeps_its_transition_fields_shared_and_a_mixed_one_raises():
    """What every PolicyProcessorPipeline output carries (transition_to_batch): action None, next.*, info {}."""
    policy = TinyFlowPolicy()
    wrapper = DVACLeRobotPolicy(policy, rule=dvac.DVAC(tail=3))
    b = 3
    processed = {"observation.state": states(b), "action": None, "next.reward": 0.0, "next.done": False,
                 "next.truncated": False, "info": {}, "task": ["a", "b", "c"]}
    assert wrapper.select_action(processed).shape == (b, 4)
    seen = policy.seen_batches[-1]
    assert seen["info"] == {} and seen["next.done"] is False and "action" not in seen
    assert wrapper.predict_action_chunk(processed).shape[0] == b
    with pytest.raises(ValueError, match=r"batch\['index'\] has leading dimension 2 but the batch has B=3"):
        wrapper.select_action({**processed, "index": torch.arange(2)})
