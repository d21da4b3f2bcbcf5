"""DVAC inside LeRobot 0.6.1's own tools: its processors, the ``lerobot_policy_dvac`` plugin, RTC, ``lerobot-eval``.

Runs where lerobot is installed (``make test-lerobot``, offline); skipped in the project's venv. The
models are LeRobot's own classes, tiny and randomly initialised (``integrations/_lerobot_tiny.py``); the
processors are LeRobot's ``make_pre_post_processors`` and env processors, with a tokenizer built offline.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip(
    "lerobot",
    reason="lerobot is not installed here (it needs Python >= 3.12 and torch < 2.12): run `make test-lerobot`",
)

import dvac  # noqa: E402
from dvac.integrations import ConventionWarning, DVACLeRobotPolicy  # noqa: E402
from integrations import _lerobot_tiny as tiny  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
PLUGIN = REPO / "plugins" / "lerobot_policy_dvac"
KINDS = (*tiny.FLOW_KINDS, "diffusion")
B, TAIL, STEPS = 2, 5, 24
FIXED_CALLS = [STEPS // tiny.CHUNK] * B  # what n_action_steps = H = 8 makes over a 24-step episode


@pytest.fixture(autouse=True)
def strict_convention():
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConventionWarning)
        yield


def rollout(policy, kind: str, *, seed: int = 0) -> dict:
    """LeRobot's own rollout() with LeRobot's own policy and env processors, on the registered tiny env."""
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.scripts import lerobot_eval

    preprocessor, postprocessor = tiny.processors(policy)
    env_cfg = tiny.TinyEnvConfig(pixels=kind != "diffusion", episode_length=STEPS)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    env = env_cfg.create_envs(B)[env_cfg.type][0]
    torch.manual_seed(seed)
    try:
        return lerobot_eval.rollout(env, policy, env_pre, env_post, preprocessor, postprocessor,
                                    seeds=list(range(1, B + 1)))
    finally:
        env.close()


def raw_observation(step: int = 0, b: int = B) -> dict:
    """An observation as rollout() hands it to the preprocessor (after preprocess_observation)."""
    batch = tiny.observation_batch("pi0", b, step)
    return {"observation.state": batch["observation.state"], "observation.image": batch["observation.image"],
            "task": [f"task {i}" for i in range(b)]}


# ------------------------------------------------------------------------------ item 1: real processors
@pytest.mark.parametrize("kind", KINDS)
def test_rollout_with_lerobots_own_processors_runs_plugin_and_wrapper_and_forced_n_exec_is_vanilla(kind):
    fixed = rollout(tiny.build(kind), kind)["action"]
    forced = rollout(tiny.build(kind, plugin=True, dvac_tau=1e30, dvac_tail=TAIL), kind)["action"]
    assert torch.equal(forced, fixed)  # N_exec forced to H = n_action_steps: vanilla's actions bit for bit

    plugin = tiny.build(kind, plugin=True, dvac_alpha=0.5, dvac_tail=TAIL)
    data = rollout(plugin, kind)
    assert data["action"].shape == (B, STEPS, tiny.ACTION_DIM) and torch.isfinite(data["action"]).all()
    calls = plugin.dvac.policy_calls.tolist()
    assert calls != FIXED_CALLS and all(0 < c < STEPS for c in calls)  # DVAC active, not replanning every step
    wrapper = DVACLeRobotPolicy(tiny.build(kind), rule=dvac.DVAC(alpha=0.5, tail=TAIL))
    assert torch.equal(rollout(wrapper, kind)["action"], data["action"])  # the plugin is the wrapper


def test_a_processed_batch_carries_transition_fields_and_a_mixed_entry_still_raises_naming_it():
    policy = tiny.build("smolvla", plugin=True, dvac_tail=TAIL)
    preprocessor, _ = tiny.processors(policy)
    batch = preprocessor(raw_observation())
    assert batch["info"] == {} and {"next.reward", "next.done", "next.truncated"} <= set(batch)
    assert policy.select_action(batch).shape == (B, tiny.ACTION_DIM)
    with pytest.raises(ValueError, match=r"batch\['index'\] has leading dimension 1 but the batch has B=2"):
        policy.select_action({**batch, "index": torch.zeros(1)})


# ---------------------------------------------------------------------------------- item 2: the plugin
def test_the_plugin_registers_its_types_with_lerobots_factory_and_validates_the_dvac_fields():
    import lerobot_policy_dvac
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_policy_config

    for name, upstream in lerobot_policy_dvac.UPSTREAM.items():
        config_cls = PreTrainedConfig.get_choice_class(name)
        assert issubclass(config_cls, PreTrainedConfig.get_choice_class(upstream))
        policy_cls = get_policy_class(name)
        assert issubclass(policy_cls, get_policy_class(upstream)) and policy_cls.config_class is config_cls
    config = make_policy_config("dvac_pi05", dvac_alpha=1.5, dvac_n_min=2)
    assert config.type == "dvac_pi05" and config.dvac_rule() == dvac.DVACConfig(alpha=1.5, n_min=2)
    with pytest.raises(ValueError, match=r"policy\.dvac_\*: alpha must be a finite number >= 0, got alpha=-1"):
        make_policy_config("dvac_pi0", dvac_alpha=-1)
    with pytest.raises(ValueError, match=r"policy\.dvac_\*: tail must be an integer >= 2"):
        make_policy_config("dvac_smolvla", dvac_tail=1)


@pytest.mark.parametrize("kind", ["pi0", "pi05"])
def test_the_plugin_policy_has_the_upstream_state_dict(kind):
    upstream, plugin = tiny.build(kind), tiny.build(kind, plugin=True)
    assert list(plugin.state_dict()) == list(upstream.state_dict())
    ours, theirs = plugin.state_dict(), upstream.state_dict()
    assert all(torch.equal(ours[k], theirs[k]) for k in theirs)  # same seed: the same initial weights


def test_an_upstream_checkpoint_loads_into_the_plugin_strictly_and_a_foreign_one_is_refused(tmp_path):
    from lerobot.policies.factory import get_policy_class
    from safetensors.torch import load_file, save_file

    upstream = tiny.build("smolvla")
    upstream.save_pretrained(tmp_path / "ckpt")
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps({**config, "type": "dvac_smolvla", "dvac_alpha": 1.0}))
    policy = get_policy_class("dvac_smolvla").from_pretrained(tmp_path / "ckpt")
    assert type(policy).__name__ == "DVACSmolVLAPolicy" and policy.config.dvac_alpha == 1.0
    loaded, saved = policy.state_dict(), upstream.state_dict()
    assert list(loaded) == list(saved) and all(torch.equal(loaded[k], saved[k]) for k in saved)
    weights = tmp_path / "ckpt" / "model.safetensors"
    save_file({**load_file(weights), "extra.weight": torch.zeros(1)}, weights)
    with pytest.raises(RuntimeError, match="extra.weight"):
        get_policy_class("dvac_smolvla").from_pretrained(tmp_path / "ckpt")


# ------------------------------------------------------------------------ item 3: predict_action_chunk
@pytest.mark.parametrize("kind", ["pi0", "smolvla"])
def test_predict_action_chunk_returns_the_trusted_prefix_of_the_vanilla_chunk(kind):
    from lerobot.rollout.inference.rtc import supports_rtc_inference

    vanilla, policy = tiny.build(kind), tiny.build(kind, plugin=True, dvac_alpha=0.5, dvac_tail=TAIL)
    assert supports_rtc_inference(policy)  # the RTC keyword arguments are kept
    preprocessor, _ = tiny.processors(policy)
    lengths = []
    for step in range(6):
        batch = preprocessor(raw_observation(step))
        torch.manual_seed(step)
        chunk = vanilla.predict_action_chunk(batch)
        torch.manual_seed(step)
        prefix = policy.predict_action_chunk(batch)
        n = int(policy.dvac.last_n_exec.min())
        assert prefix.shape == (B, n, tiny.ACTION_DIM) and torch.equal(prefix, chunk[:, :n])
        lengths.append(n)
    assert min(lengths) < tiny.CHUNK  # DVAC cut some chunk short: the comparison is not only of full chunks


def _rtc_spies(policy, a: int):
    """Independent recorders of the guided (RTC processor) and unguided (model) estimates, in float64."""
    from lerobot.policies.rtc.modeling_rtc import RTCProcessor

    guided, unguided = [], []
    real_rtc, real_step = RTCProcessor.denoise_step, type(policy.model).denoise_step

    def rtc_spy(self, x_t, prev_chunk_left_over, inference_delay, time, original_denoise_step_partial,
                execution_horizon=None):
        v = real_rtc(self, x_t, prev_chunk_left_over, inference_delay, time, original_denoise_step_partial,
                     execution_horizon)
        guided.append((x_t.double() - time * v.double())[..., :a].detach())
        return v

    def step_spy(self, *args, **kwargs):
        v = real_step(self, *args, **kwargs)
        unguided.append((kwargs["x_t"].double() - kwargs["timestep"].double()[:, None, None] * v.double())[..., :a].detach())
        return v

    patches = (mock.patch.object(RTCProcessor, "denoise_step", rtc_spy),
               mock.patch.object(type(policy.model), "denoise_step", step_spy))
    return guided, unguided, patches


def _tail_variance(estimates: list, tail: int) -> np.ndarray:
    return torch.stack(estimates[-tail:], dim=1).numpy().var(axis=1).sum(axis=-1)


def test_under_rtc_dvac_measures_the_guided_estimates_and_unguided_on_request():
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    rtc = {"rtc_config": RTCConfig(enabled=True, execution_horizon=6)}
    policy = tiny.build("smolvla", plugin=True, dvac_alpha=0.5, dvac_tail=TAIL, **rtc)
    vanilla = tiny.build("smolvla", **rtc)
    preprocessor, _ = tiny.processors(policy)
    batch = preprocessor(raw_observation(0, b=1))
    kwargs = {"inference_delay": 2, "prev_chunk_left_over": torch.full((1, 6, tiny.ACTION_DIM), 0.8)}
    torch.manual_seed(3)
    chunk = vanilla.predict_action_chunk(batch, **kwargs)
    assert policy.dvac.policy is not None  # the driver binds denoise_step's signature before the spies wrap it
    guided, unguided, patches = _rtc_spies(policy, tiny.ACTION_DIM)
    with patches[0], patches[1]:
        torch.manual_seed(3)
        prefix = policy.predict_action_chunk(batch, **kwargs)  # strict_convention: the last guided z IS the chunk
    n = int(policy.dvac.last_n_exec.min())
    assert torch.equal(prefix, chunk[:, :n])
    assert len(guided) == len(unguided) == 10
    measured = policy.dvac.last_variance.double().numpy()
    np.testing.assert_allclose(measured, _tail_variance(guided, TAIL), rtol=1e-5, atol=1e-9)
    assert np.abs(_tail_variance(guided, TAIL) - _tail_variance(unguided, TAIL)).max() > 1e-4  # guidance acts

    wrapper = DVACLeRobotPolicy(vanilla, rule=dvac.DVAC(alpha=0.5, tail=TAIL), rtc_estimates="unguided")
    guided, unguided, patches = _rtc_spies(vanilla, tiny.ACTION_DIM)
    with patches[0], patches[1]:
        torch.manual_seed(3)
        wrapper.predict_action_chunk(batch, **kwargs)
    np.testing.assert_allclose(wrapper.last_variance.double().numpy(), _tail_variance(unguided, TAIL),
                               rtol=1e-5, atol=1e-9)


# ------------------------------------------------------------------------------ item 6: lerobot-eval
@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """An upstream tiny SmolVLA checkpoint (weights, config, processors) and its dvac_smolvla copy."""
    root = tmp_path_factory.mktemp("lerobot-eval")
    policy = tiny.build("smolvla")
    upstream = root / "smolvla"
    policy.save_pretrained(upstream)
    for pipeline in tiny.processors(policy):
        pipeline.save_pretrained(upstream)
    dvac_ckpt = root / "dvac_smolvla"
    shutil.copytree(upstream, dvac_ckpt)
    config = json.loads((dvac_ckpt / "config.json").read_text())
    (dvac_ckpt / "config.json").write_text(json.dumps({**config, "type": "dvac_smolvla", "dvac_alpha": 0.5}))
    site = root / "site"  # the plugin INSTALLED (a distribution LeRobot discovers), not only importable
    source = root / "plugin-src"
    shutil.copytree(PLUGIN, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--no-index", "--target", str(site), str(source)], check=True, timeout=300)
    return {"root": root, "upstream": upstream, "dvac": dvac_ckpt, "site": site,
            "env_pkg": tiny.env_package(root / "envpkg")}


def lerobot_eval(paths: dict, out: Path, *args: str, installed: bool) -> tuple[dict, str]:
    """``lerobot-eval`` in a subprocess (offline, CPU) on the tiny env; returns (eval_info.json, its log)."""
    plugin = str(paths["site"]) if installed else str(PLUGIN / "src")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([plugin, str(REPO / "src"), str(REPO / "tests"), paths["env_pkg"]])}
    command = [str(Path(sys.executable).with_name("lerobot-eval")), *args, "--env.type=dvac_tiny",
               "--env.discover_packages_path=gym_dvac_tiny", f"--env.episode_length={STEPS}",
               f"--eval.batch_size={B}", f"--eval.n_episodes={2 * B}", "--eval.use_async_envs=false",
               "--policy.device=cpu", "--seed=1",
               f"--output_dir={out}"]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300, cwd=paths["root"])
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads((out / "eval_info.json").read_text()), done.stdout + done.stderr


def episodes(info: dict) -> dict:
    """The per-episode results of eval_info.json's one task (rewards, successes), without paths or timings."""
    (task,) = info["per_task"]
    return {k: v for k, v in task["metrics"].items() if "video" not in k and not k.endswith("_s")}


def calls_logged(log: str) -> list[list[int]]:
    return [json.loads(m) for m in re.findall(r"policy calls per environment over the last rollout: (\[[^\]]*\])", log)]


def test_lerobot_eval_runs_the_installed_plugin_by_policy_path_with_dvac_active_and_its_trace_imports(
        checkpoints, tmp_path):
    from dvac.bench.analysis import analyze, load_run
    from dvac.bench.analysis.calibrate import calibrate
    from dvac.integrations.lerobot_trace import import_lerobot_eval

    decisions = tmp_path / "decisions"
    info, log = lerobot_eval(checkpoints, tmp_path / "out", f"--policy.path={checkpoints['dvac']}",
                             f"--policy.dvac_trace_dir={decisions}", installed=True)
    assert info["overall"]["n_episodes"] == 2 * B
    logged = calls_logged(log)
    assert logged and logged[0] != FIXED_CALLS and all(0 < c < STEPS for c in logged[0]), log[-3000:]

    # the decisions (success unknown to the policy) joined to lerobot-eval's own per-episode successes
    trace = import_lerobot_eval(decisions, tmp_path / "out" / "eval_info.json")
    run = load_run(trace)
    (unit,) = run.units
    assert unit.method == "dvac_smolvla" and len(run.episodes[unit]) == 2 * B
    episodes_ = sorted(run.episodes[unit], key=lambda e: e.seed)
    assert [e.success for e in episodes_] == episodes(info)["successes"]  # LeRobot's successes, in its order
    assert [e.policy_calls for e in episodes_[:B]] == logged[0]  # the first rollout's calls, as the policy logged
    assert all(e.steps == STEPS and e.nfe == 10 * e.policy_calls for e in episodes_)
    consistency = analyze(trace, write=False)["online_consistency"]
    assert consistency[0]["matching_calls"] == consistency[0]["calls"] == sum(e.policy_calls for e in episodes_)
    assert 1 <= calibrate(run, target_exec_len=4, mode="tau").chosen.mean_n_exec <= tiny.CHUNK
    with pytest.raises(ValueError, match="already holds episodes"):
        import_lerobot_eval(decisions, tmp_path / "out" / "eval_info.json")


def test_lerobot_eval_by_type_and_discover_path_with_forced_n_exec_equals_vanilla(checkpoints, tmp_path):
    tiny_fields = [f"--policy.chunk_size={tiny.CHUNK}", f"--policy.n_action_steps={tiny.CHUNK}",
                   "--policy.max_state_dim=8", "--policy.max_action_dim=6", f"--policy.tokenizer_max_length={tiny.TOKENS}",
                   f"--policy.resize_imgs_with_padding=[{tiny.IMAGE},{tiny.IMAGE}]",
                   f"--policy.vlm_model_name={tiny.smolvlm_dir()}", "--policy.load_vlm_weights=false",
                   "--policy.num_vlm_layers=2"]
    forced, log = lerobot_eval(
        checkpoints, tmp_path / "forced", "--policy.discover_packages_path=lerobot_policy_dvac",
        "--policy.type=dvac_smolvla", f"--policy.pretrained_path={checkpoints['upstream']}", "--policy.dvac_tau=1e30",
        *tiny_fields, installed=False)
    assert calls_logged(log)[0] == FIXED_CALLS
    vanilla, _ = lerobot_eval(checkpoints, tmp_path / "vanilla", f"--policy.path={checkpoints['upstream']}",
                              installed=False)
    assert episodes(forced) == episodes(vanilla) and episodes(vanilla)  # rewards and successes, exactly
