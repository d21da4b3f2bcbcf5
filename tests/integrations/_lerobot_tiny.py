"""Tiny REAL LeRobot policies built offline (random init, no hub), a tiny vector env, and processors.

Only for the tests that run where lerobot is installed (``make test-lerobot``). The policies are
LeRobot 0.6.1's own classes (``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy``, ``DiffusionPolicy``) with
their real sampling loops; only the size of the vision-language backbone is shrunk:

- pi0 / pi0.5: ``get_gemma_config`` returns a 1-layer, width-32 Gemma (8 heads: LeRobot's joint
  attention hard-codes 8) for both the PaliGemma language model and the action expert; the PaliGemma
  config gets a 1-layer SigLIP with 8-pixel patches, and its projector maps onto the language width
  (LeRobot would set 2048 for gemma_2b).
- SmolVLA: ``vlm_model_name`` is a local directory (:func:`smolvlm_dir`) holding a tiny ``SmolVLMConfig``
  and a real ``SmolVLMProcessor`` around the offline tokenizer (no weights are loaded:
  ``load_vlm_weights=False``), so ``AutoProcessor`` and SmolVLA's own tokenizer step read it as they would
  read the hub's.

The tokenizer (:func:`tokenizer_dir`) is a real ``PreTrainedTokenizerFast`` built offline from a
character vocabulary. pi0 / pi0.5's processors name the hub's ``google/paligemma-3b-pt-224``;
:func:`offline_tokenizer` answers that one name with it (the rest of LeRobot's pipelines is untouched).
:func:`tokenize` is the older stand-in (character codes), kept for the tests of the wrapper alone.
Real action width A = 2, padded to max_action_dim = 6; H = 8; M = 10 steps.

:class:`TinyEnvConfig` (``--env.type=dvac_tiny``) is registered the way LeRobot registers its envs
(``EnvConfig.register_subclass``; the gym id ``gym_dvac_tiny/Reach-v0`` is registered on import of this module;
a ``lerobot-eval`` subprocess imports it through a one-line package ``gym_dvac_tiny``, see :func:`env_package`).
"""

from __future__ import annotations

import contextlib
import functools
import string
import tempfile
from dataclasses import dataclass, field
from typing import Any
from unittest import mock

import gymnasium as gym
import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

STATE_DIM, ACTION_DIM, IMAGE = 3, 2, 32
CHUNK, TOKENS = 8, 8
FLOW_KINDS = ("pi0", "pi05", "smolvla")


def features(image: bool = True) -> dict[str, Any]:
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))}
    if image:
        inputs["observation.image"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, IMAGE, IMAGE))
    else:
        inputs["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(4,))
    return {"input_features": inputs,
            "output_features": {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}}


@contextlib.contextmanager
def _tiny_paligemma(module: Any):
    from transformers.models.auto import CONFIG_MAPPING

    def gemma(variant: str) -> Any:
        return module.GemmaConfig(width=32, depth=1, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=4)

    def paligemma() -> Any:
        config = CONFIG_MAPPING["paligemma"]()
        vision = config.vision_config
        vision.hidden_size, vision.num_hidden_layers, vision.num_attention_heads, vision.patch_size = 32, 1, 2, 8
        return config

    real = module.PaliGemmaForConditionalGenerationWithPiGemma

    def vlm(config: Any) -> Any:
        config.vision_config.intermediate_size = 64  # LeRobot sets 4304
        config.vision_config.projection_dim = config.text_config.hidden_size  # onto the tiny language width
        return real(config=config)

    with mock.patch.object(module, "get_gemma_config", gemma), \
            mock.patch.object(module, "CONFIG_MAPPING", {"paligemma": paligemma, "gemma": CONFIG_MAPPING["gemma"]}), \
            mock.patch.object(module, "PaliGemmaForConditionalGenerationWithPiGemma", vlm):
        yield


def _plugin(kind: str, config_cls: type, policy_cls: type) -> tuple[type, type]:
    """The lerobot_policy_dvac classes of an upstream kind (same constructor, same parameters)."""
    import importlib

    X = {"pi0": "PI0", "pi05": "PI05", "smolvla": "SmolVLA", "diffusion": "Diffusion"}[kind]
    config = getattr(importlib.import_module(f"lerobot_policy_dvac.configuration_dvac_{kind}"), f"DVAC{X}Config")
    policy = getattr(importlib.import_module(f"lerobot_policy_dvac.modeling_dvac_{kind}"), f"DVAC{X}Policy")
    assert issubclass(config, config_cls) and issubclass(policy, policy_cls)
    return config, policy


def build(kind: str, *, seed: int = 0, plugin: bool = False, **overrides: Any) -> Any:
    """A tiny real LeRobot policy of ``kind`` ("pi0", "pi05", "smolvla", "diffusion"), in eval mode.

    ``plugin=True``: the lerobot_policy_dvac class of that kind (``DVACPI0Policy`` ...), built from the same
    seed, so its weights equal the upstream policy's; ``overrides`` may then hold ``dvac_*`` fields.
    """
    torch.manual_seed(seed)
    common = {"chunk_size": CHUNK, "n_action_steps": CHUNK, "max_state_dim": 8, "max_action_dim": 6,
              "tokenizer_max_length": TOKENS, "device": "cpu", **features()}
    if kind in ("pi0", "pi05"):
        if kind == "pi0":
            from lerobot.policies.pi0 import modeling_pi0 as module
            from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config
        else:
            from lerobot.policies.pi05 import modeling_pi05 as module
            from lerobot.policies.pi05.configuration_pi05 import PI05Config as Config
        Policy = getattr(module, "PI0Policy" if kind == "pi0" else "PI05Policy")
        if plugin:
            Config, Policy = _plugin(kind, Config, Policy)
        with _tiny_paligemma(module):
            policy = Policy(Config(**common, image_resolution=(IMAGE, IMAGE), **overrides))
    elif kind == "smolvla":
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

        Config, Policy = (SmolVLAConfig, SmolVLAPolicy) if not plugin else _plugin(kind, SmolVLAConfig, SmolVLAPolicy)
        policy = Policy(Config(**{**common, **smolvla_fields(), **overrides}))
    elif kind == "diffusion":
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        Config, Policy = (DiffusionConfig, DiffusionPolicy) if not plugin else \
            _plugin(kind, DiffusionConfig, DiffusionPolicy)
        config = Config(**features(image=False), horizon=16, n_obs_steps=2, n_action_steps=CHUNK,
                        down_dims=(16, 32), diffusion_step_embed_dim=16, noise_scheduler_type="DDIM",
                        num_train_timesteps=50, num_inference_steps=10, device="cpu", **overrides)
        policy = Policy(config)
    else:
        raise ValueError(f"kind must be one of {FLOW_KINDS + ('diffusion',)}, got kind={kind!r}")
    return policy.eval()


SPECIAL = {"fake_image_token": "<fake_token_around_image>", "global_image_token": "<global-img>",
           "image_token": "<image>", "end_of_utterance_token": "<end_of_utterance>"}


@functools.cache
def tokenizer_dir() -> str:
    """A real fast tokenizer (one token per printable character, SmolVLM's special tokens), saved offline."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {t: i for i, t in enumerate(["<pad>", "<unk>", "<bos>", "<eos>", *SPECIAL.values(), *string.printable])}
    backend = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Split("", "isolated")
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, pad_token="<pad>", unk_token="<unk>",
                                        bos_token="<bos>", eos_token="<eos>", extra_special_tokens=SPECIAL)
    local = tempfile.mkdtemp(prefix="tiny-tokenizer-")
    tokenizer.save_pretrained(local)
    return local


@functools.cache
def smolvlm_dir() -> str:
    """A tiny SmolVLM directory: its config, and a real SmolVLMProcessor around :func:`tokenizer_dir`'s tokenizer."""
    from transformers import (
        AutoTokenizer,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    local = tempfile.mkdtemp(prefix="tiny-smolvlm-")
    SmolVLMConfig(
        text_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 4,
                     "num_key_value_heads": 2, "head_dim": 8, "vocab_size": 1000},
        vision_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1,
                       "num_attention_heads": 2, "patch_size": 8, "image_size": IMAGE},
        scale_factor=2,
    ).save_pretrained(local)
    SmolVLMProcessor(image_processor=SmolVLMImageProcessor(), video_processor=SmolVLMVideoProcessor(),
                     tokenizer=AutoTokenizer.from_pretrained(tokenizer_dir()), image_seq_len=4).save_pretrained(local)
    return local


def smolvla_fields() -> dict[str, Any]:
    """The SmolVLAConfig fields of the tiny SmolVLA (beyond the common chunk / width ones)."""
    return {"resize_imgs_with_padding": (IMAGE, IMAGE), "vlm_model_name": smolvlm_dir(),
            "load_vlm_weights": False, "num_vlm_layers": 2}


PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"


@contextlib.contextmanager
def offline_tokenizer():
    """LeRobot's TokenizerProcessorStep gets the offline tokenizer for the hub's PaliGemma name (only that one)."""
    from lerobot.processor import tokenizer_processor
    from transformers import AutoTokenizer

    real = AutoTokenizer.from_pretrained

    def from_pretrained(name: str, *args: Any, **kwargs: Any) -> Any:
        return real(tokenizer_dir() if name == PALIGEMMA_TOKENIZER else name, *args, **kwargs)

    with mock.patch.object(tokenizer_processor.AutoTokenizer, "from_pretrained", from_pretrained):
        yield


def processors(policy: Any) -> tuple[Any, Any]:
    """LeRobot's own ``make_pre_post_processors(policy.config)`` (offline tokenizer), no dataset statistics."""
    from lerobot.policies.factory import make_pre_post_processors

    with offline_tokenizer():
        return make_pre_post_processors(policy.config)


def tokenize(batch: dict[str, Any]) -> dict[str, Any]:
    """Stand-in for LeRobot's tokenizer step: per-environment task strings -> (B, TOKENS) ids and mask."""
    b = batch["observation.state"].shape[0]
    tasks = batch.get("task", [""] * b)
    tasks = [tasks] * b if isinstance(tasks, str) else list(tasks)
    ids = torch.zeros(b, TOKENS, dtype=torch.long)
    mask = torch.zeros(b, TOKENS, dtype=torch.bool)
    for row, text in enumerate(tasks):
        codes = [1 + ord(c) % 900 for c in text[:TOKENS]] or [1]
        ids[row, : len(codes)] = torch.tensor(codes)
        mask[row, : len(codes)] = True
    return {**batch, "observation.language.tokens": ids, "observation.language.attention_mask": mask}


def observation_batch(kind: str, b: int, step: int = 0) -> dict[str, Any]:
    """A preprocessed batch of b environments that differ from each other and drift with the step."""
    generator = torch.Generator().manual_seed(1000 * step + 7)
    env = torch.arange(b, dtype=torch.float32)[:, None]
    state = torch.sin(0.9 * env + 0.37 * step + torch.arange(STATE_DIM, dtype=torch.float32)[None])
    if kind == "diffusion":
        return {"observation.state": state, "observation.environment_state": torch.rand(b, 4, generator=generator)}
    batch = {"observation.state": state, "observation.image": torch.rand(b, 3, IMAGE, IMAGE, generator=generator),
             "task": [f"task {i}" for i in range(b)]}
    return tokenize(batch)


class TinyEnv(gym.Env):
    """A point that the actions push around; 'success' once it is near the origin; pixels are its shade."""

    metadata = {"render_fps": 10, "render_modes": ["rgb_array"]}

    def __init__(self, pixels: bool = True) -> None:
        self.pixels = pixels
        spaces = {"agent_pos": gym.spaces.Box(-10, 10, (STATE_DIM,), np.float64)}
        if pixels:
            spaces["pixels"] = gym.spaces.Box(0, 255, (IMAGE, IMAGE, 3), np.uint8)
        else:
            spaces["environment_state"] = gym.spaces.Box(-10, 10, (4,), np.float64)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-10, 10, (ACTION_DIM,), np.float32)
        self.task = "reach the origin"
        self.task_description = "reach the origin"

    def _obs(self) -> dict[str, np.ndarray]:
        obs = {"agent_pos": self.pos.copy()}
        if self.pixels:
            obs["pixels"] = np.full((IMAGE, IMAGE, 3), int(np.clip(128 + 40 * self.pos[0], 0, 255)), np.uint8)
        else:
            obs["environment_state"] = np.concatenate([self.pos, [np.linalg.norm(self.pos)]])
        return obs

    def render(self) -> np.ndarray:
        """What lerobot-eval's videos show: the pixels observation."""
        return np.full((IMAGE, IMAGE, 3), int(np.clip(128 + 40 * self.pos[0], 0, 255)), np.uint8)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-1, 1, STATE_DIM)
        return self._obs(), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self.pos[:ACTION_DIM] += 0.05 * np.clip(np.asarray(action, dtype=np.float64), -1, 1)
        success = bool(np.linalg.norm(self.pos) < 0.3)
        return self._obs(), -float(np.linalg.norm(self.pos)), success, False, {"is_success": success}


def vector_env(num_envs: int, *, pixels: bool = True, max_steps: int = 24) -> gym.vector.SyncVectorEnv:
    return gym.vector.SyncVectorEnv(
        [lambda: gym.wrappers.TimeLimit(TinyEnv(pixels), max_episode_steps=max_steps) for _ in range(num_envs)])


def identity(x: Any) -> Any:
    return x


GYM_ID = "gym_dvac_tiny/Reach-v0"


def _make_env(pixels: bool = True) -> gym.Env:
    return TinyEnv(pixels)  # gym.make adds the TimeLimit of its max_episode_steps


if GYM_ID not in gym.registry:
    gym.register(GYM_ID, entry_point=_make_env)


@EnvConfig.register_subclass("dvac_tiny")
@dataclass
class TinyEnvConfig(EnvConfig):
    """``--env.type=dvac_tiny``: :class:`TinyEnv` through LeRobot's ``make_env`` (gym id ``gym_dvac_tiny/Reach-v0``)."""

    task: str | None = "Reach-v0"
    fps: int = 10
    episode_length: int = 24
    pixels: bool = True
    features: dict[str, PolicyFeature] = field(default_factory=lambda: {
        "action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
    })
    features_map: dict[str, str] = field(default_factory=lambda: {
        "action": "action", "agent_pos": "observation.state", "pixels": "observation.image",
        "environment_state": "observation.environment_state",
    })

    def __post_init__(self) -> None:
        if self.pixels:
            self.features["pixels"] = PolicyFeature(type=FeatureType.VISUAL, shape=(IMAGE, IMAGE, 3))
        else:
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(4,))

    @property
    def gym_kwargs(self) -> dict:
        return {"pixels": self.pixels, "max_episode_steps": self.episode_length}


def env_package(directory: Any) -> str:
    """Write the package ``gym_dvac_tiny`` (it imports this module) under ``directory``; return ``directory``.

    ``lerobot-eval --env.discover_packages_path=gym_dvac_tiny`` imports a PACKAGE (LeRobot's ``load_plugin``
    walks its ``__path__``), with ``directory`` and the tests' root on PYTHONPATH.
    """
    import pathlib

    package = pathlib.Path(directory) / "gym_dvac_tiny"
    package.mkdir(parents=True, exist_ok=True)
    (package / "__init__.py").write_text("from integrations._lerobot_tiny import TinyEnvConfig  # noqa: F401\n")
    return str(directory)
