"""A small pi0-like flow-matching action expert for the benchmark (torch).

What is here:

* pure maths in stateless functions (normalization, the flow-matching interpolant, its target
  velocity and loss, Beta-shaped flow-time sampling, a sinusoidal time embedding);
* :class:`PolicyConfig`, a frozen, validated description of the network;
* :class:`FlowPolicy`, the network: a transformer encoder over the H action tokens, conditioned on
  the observation and on the flow time through adaLN-Zero modulation;
* :class:`FlowChunkPolicy`, the adapter that satisfies DVAC's ``ChunkPolicy`` protocol: it draws
  seeded noise, integrates the velocity field with :func:`dvac.sample` and returns a
  :class:`dvac.ChunkOutput` with the chunk (unnormalized) and the denoising variance (normalized);
* :func:`save_checkpoint` / :func:`load_checkpoint`: safetensors + JSON, never pickle.

Time convention (pi0 / openpi / LeRobot, and the paper): **t = 1 is noise, t = 0 is data**::

    x_t = t * noise + (1 - t) * actions        # the interpolant
    u   = noise - actions                      # its time derivative d x_t / d t: the target velocity
    loss = mean((v_theta(x_t, t, obs) - u)**2)

so sampling integrates from t = 1 down to t = 0 with a negative step, and the clean estimate at
time t is ``z = x_t - t * v``.

Normalization: observations are standardised (mean/std); actions are mapped min-max to [-1, 1].
Why min-max for actions: MetaWorld actions live in a bounded box ([-1, 1]^4) and the scripted demos
saturate at the bounds, so their per-dimension standard deviation mostly measures how often a
dimension saturates; dividing by it would give each dimension a different scale. The min-max map
keeps the box a box, gives every dimension the same extent as the unit-variance noise, and so
makes DVAC's variance (a sum over the action dimensions D) weight the dimensions equally and stay
comparable across tasks. (openpi's quantile normalization to [-1, 1] follows the same idea.)
DVAC's variance is computed in this normalized action space: the sampler runs there and actions are
unnormalized only when they are returned.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import dvac
from dvac.bench.checks import require_float, require_int
from dvac.bench.records import atomic_write

__all__ = [
    "CHECKPOINT_CONFIG_FILE",
    "CHECKPOINT_WEIGHTS_FILE",
    "CheckpointError",
    "FlowChunkPolicy",
    "FlowPolicy",
    "NormalizationStats",
    "PolicyConfig",
    "checkpoint_tasks",
    "compute_normalization_stats",
    "flow_interpolant",
    "flow_matching_loss",
    "flow_target_velocity",
    "load_checkpoint",
    "normalize_actions",
    "normalize_observations",
    "sample_flow_time",
    "save_checkpoint",
    "sinusoidal_time_embedding",
    "unnormalize_actions",
]

CHECKPOINT_WEIGHTS_FILE = "model.safetensors"
CHECKPOINT_CONFIG_FILE = "config.json"
_CHECKPOINT_FORMAT = "dvac.bench.FlowPolicy/1"

# A range or a standard deviation below this is treated as "constant" (see the normalizers).
_DEGENERATE_SCALE = 1e-6


# ----------------------------------------------------------------------------------------------
# Validation helpers
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture and flow-matching settings of a :class:`FlowPolicy` (frozen, validated)."""

    obs_dim: int
    """O: length of one observation vector (MetaWorld state: 39)."""

    action_dim: int = 4
    """A (= D in the paper): length of one action (MetaWorld: xyz delta + gripper = 4)."""

    chunk_size: int = 16
    """H: number of future actions predicted per policy call."""

    num_tasks: int = 1
    """1 = single-task policy. >1 adds a learned task embedding (the multi-task option); the task
    index of every sample must then be given to the policy."""

    use_prev_obs: bool = False
    """Also condition on the previous frame's observation (a finite-difference velocity cue)."""

    width: int = 128
    """Transformer width (token dimension); also the width of the condition vector."""

    depth: int = 4
    """Number of transformer blocks."""

    num_heads: int = 4
    """Attention heads per block; must divide `width`."""

    mlp_ratio: float = 2.0
    """Hidden width of each block's MLP, as a multiple of `width`. 2 rather than the usual 4: on
    2 CPU cores it trains ~30% faster at the same width (1.0M instead of 1.3M parameters)."""

    num_steps: int = 10
    """M: default number of Euler steps at inference (pi0 uses 10)."""

    time_beta_alpha: float = 1.5
    """Training flow time t = time_min + (1 - time_min) * s with s ~ Beta(alpha, beta).
    openpi's pi0 (``Pi0.compute_loss`` in ``src/openpi/models/pi0.py``) draws
    ``beta(1.5, 1) * 0.999 + 0.001``; LeRobot's pi0 ``sample_time`` does the same. The density of
    Beta(1.5, 1) grows like s**0.5, so it puts more training samples near t = 1, the noisy end."""

    time_beta_beta: float = 1.0
    """Second Beta parameter of the training time distribution (see `time_beta_alpha`)."""

    time_min: float = 0.001
    """Smallest training flow time; keeps t away from the pure-data end t = 0 (pi0: 0.001)."""

    def __post_init__(self) -> None:
        require_int("obs_dim", self.obs_dim, low=1)
        require_int("action_dim", self.action_dim, low=1)
        require_int("chunk_size", self.chunk_size, low=1)
        require_int("num_tasks", self.num_tasks, low=1)
        if not isinstance(self.use_prev_obs, bool):
            raise ValueError(f"use_prev_obs must be a bool, got {self.use_prev_obs!r}")
        require_int("width", self.width, low=1)
        require_int("depth", self.depth, low=1)
        require_int("num_heads", self.num_heads, low=1)
        if self.width % self.num_heads != 0:
            raise ValueError(
                f"width must be divisible by num_heads, got width={self.width!r}, "
                f"num_heads={self.num_heads!r}"
            )
        require_float("mlp_ratio", self.mlp_ratio, positive=True)
        require_int("num_steps", self.num_steps, low=1)
        require_float("time_beta_alpha", self.time_beta_alpha, positive=True)
        require_float("time_beta_beta", self.time_beta_beta, positive=True)
        if isinstance(self.time_min, bool) or not (
            isinstance(self.time_min, (int, float)) and 0.0 <= self.time_min < 1.0
        ):
            raise ValueError(f"time_min must be a number in [0, 1), got {self.time_min!r}")

    @property
    def mlp_width(self) -> int:
        """Hidden width of each block's MLP."""
        return max(1, round(self.width * self.mlp_ratio))

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (what ``config.json`` holds)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` (a typo is not ignored)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown PolicyConfig field(s): {unknown}")
        return cls(**dict(data))


# ----------------------------------------------------------------------------------------------
# Normalization (stateless)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NormalizationStats:
    """Dataset statistics the policy normalizes with (float32 NumPy arrays).

    ``obs_std`` is already floored (see :func:`compute_normalization_stats`); the action range is
    raw, and :func:`normalize_actions` handles constant dimensions.
    """

    obs_mean: np.ndarray
    """(O,) per-dimension observation mean."""
    obs_std: np.ndarray
    """(O,) per-dimension observation standard deviation, floored at `min_obs_std`."""
    action_low: np.ndarray
    """(A,) per-dimension minimum action in the data."""
    action_high: np.ndarray
    """(A,) per-dimension maximum action in the data."""

    def __post_init__(self) -> None:
        for name in ("obs_mean", "obs_std", "action_low", "action_high"):
            value = np.asarray(getattr(self, name), dtype=np.float32)
            if value.ndim != 1 or not np.all(np.isfinite(value)):
                raise ValueError(f"{name} must be a finite 1-D array, got shape {value.shape}")
            object.__setattr__(self, name, value)
        if self.obs_mean.shape != self.obs_std.shape:
            raise ValueError(
                f"obs_std must have the shape of obs_mean {self.obs_mean.shape}, "
                f"got {self.obs_std.shape}"
            )
        if np.any(self.obs_std <= 0):
            raise ValueError(f"obs_std must be > 0 everywhere, got {self.obs_std}")
        if self.action_low.shape != self.action_high.shape:
            raise ValueError(
                f"action_high must have the shape of action_low {self.action_low.shape}, "
                f"got {self.action_high.shape}"
            )
        if np.any(self.action_high < self.action_low):
            raise ValueError(
                f"action_high must be >= action_low, got low={self.action_low}, "
                f"high={self.action_high}"
            )

    @classmethod
    def identity(cls, obs_dim: int, action_dim: int) -> NormalizationStats:
        """Statistics that make both normalizers the identity (mean 0, std 1, range [-1, 1])."""
        return cls(
            obs_mean=np.zeros(obs_dim, np.float32),
            obs_std=np.ones(obs_dim, np.float32),
            action_low=-np.ones(action_dim, np.float32),
            action_high=np.ones(action_dim, np.float32),
        )


def compute_normalization_stats(
    observations: np.ndarray, actions: np.ndarray, *, min_obs_std: float = 1e-2
) -> NormalizationStats:
    """Per-dimension statistics of a dataset.

    Args:
        observations: (N, O) raw observations.
        actions: (N, A) raw actions.
        min_obs_std: floor for the observation standard deviation. Why a floor: MetaWorld pads
            unused object slots with exact zeros (std 0) and has dimensions that barely move in the
            demos (an object resting on the table); dividing by their tiny std would amplify any
            evaluation-time deviation by orders of magnitude. 1e-2 is 1 cm for positions.

    Returns:
        :class:`NormalizationStats` with (O,) and (A,) float32 arrays.
    """
    observations = np.asarray(observations, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    if observations.ndim != 2 or observations.shape[0] == 0:
        raise ValueError(f"observations must have shape (N>0, O), got {observations.shape}")
    if actions.ndim != 2 or actions.shape[0] != observations.shape[0]:
        raise ValueError(
            f"actions must have shape (N={observations.shape[0]}, A), got {actions.shape}"
        )
    require_float("min_obs_std", min_obs_std, positive=True)
    return NormalizationStats(
        obs_mean=observations.mean(axis=0),
        obs_std=np.maximum(observations.std(axis=0), min_obs_std),
        action_low=actions.min(axis=0),
        action_high=actions.max(axis=0),
    )


def normalize_observations(
    obs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor
) -> torch.Tensor:
    """Standardise observations: ``(obs - mean) / std``.

    Shapes: obs (..., O); mean, std (O,) -> (..., O).
    """
    return (obs - mean) / std


def _action_center_and_half_range(
    low: torch.Tensor, high: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    # A dimension that is constant in the data (e.g. an unused gripper) gets half-range 1: it is
    # shifted to 0 but not scaled, so a sampler excursion there is not blown up on the way out.
    center = 0.5 * (high + low)
    half_range = 0.5 * (high - low)
    half_range = torch.where(
        half_range < _DEGENERATE_SCALE, torch.ones_like(half_range), half_range
    )
    return center, half_range


def normalize_actions(actions: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Min-max map of raw actions to [-1, 1] (data ``low`` -> -1, ``high`` -> +1).

    Shapes: actions (..., A); low, high (A,) -> (..., A).
    """
    center, half_range = _action_center_and_half_range(low, high)
    return (actions - center) / half_range


def unnormalize_actions(
    actions_normalized: torch.Tensor, low: torch.Tensor, high: torch.Tensor
) -> torch.Tensor:
    """Inverse of :func:`normalize_actions`. No clipping: the environment clips to its box.

    Shapes: actions_normalized (..., A); low, high (A,) -> (..., A).
    """
    center, half_range = _action_center_and_half_range(low, high)
    return actions_normalized * half_range + center


# ----------------------------------------------------------------------------------------------
# Flow-matching maths (stateless). t = 1 is noise, t = 0 is data.
# ----------------------------------------------------------------------------------------------


def flow_interpolant(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Point on the straight noise-to-data path: ``x_t = t * noise + (1 - t) * actions``.

    Shapes: actions, noise (B, H, A); t (B,) -> (B, H, A). t = 1 gives the noise, t = 0 the data.
    """
    t = t.reshape(-1, *([1] * (actions.ndim - 1)))
    return t * noise + (1.0 - t) * actions


def flow_target_velocity(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Conditional target velocity ``u = d x_t / d t = noise - actions`` (points toward noise).

    Shapes: actions, noise (B, H, A) -> (B, H, A).
    """
    return noise - actions


def flow_matching_loss(velocity: torch.Tensor, target_velocity: torch.Tensor) -> torch.Tensor:
    """Conditional flow-matching loss: mean squared error over every element.

    Shapes: velocity, target_velocity (B, H, A) -> () scalar.
    """
    return F.mse_loss(velocity, target_velocity)


def sample_flow_time(
    batch_size: int,
    rng: np.random.Generator,
    *,
    alpha: float = 1.5,
    beta: float = 1.0,
    time_min: float = 0.001,
) -> np.ndarray:
    """Training flow times ``t = time_min + (1 - time_min) * s``, ``s ~ Beta(alpha, beta)``.

    The pi0 convention (openpi ``Pi0.compute_loss``: ``beta(1.5, 1) * 0.999 + 0.001``). Drawn
    with an explicit NumPy generator, because torch's Beta sampler takes no generator.

    Returns:
        (batch_size,) float32 in [time_min, 1].
    """
    require_int("batch_size", batch_size, low=1)
    require_float("alpha", alpha, positive=True)
    require_float("beta", beta, positive=True)
    s = rng.beta(alpha, beta, size=batch_size)
    return (time_min + (1.0 - time_min) * s).astype(np.float32)


def sinusoidal_time_embedding(
    t: torch.Tensor, dim: int, *, min_period: float = 4e-3, max_period: float = 4.0
) -> torch.Tensor:
    """Sine/cosine features of a scalar flow time, periods spaced geometrically.

    The period range [4e-3, 4] suits t in [0, 1] (openpi's pi0 uses the same range for its
    time embedding): the shortest period resolves the 1/M spacing of the Euler grid, the longest
    varies monotonically over the whole interval.

    Shapes: t (B,) -> (B, dim); the first dim//2 columns are sines, then cosines (zero-padded to
    dim when dim is odd).
    """
    half = dim // 2
    fraction = torch.linspace(0.0, 1.0, max(half, 1), dtype=torch.float32, device=t.device)[:half]
    period = min_period * (max_period / min_period) ** fraction
    angle = t.to(torch.float32)[:, None] * (2.0 * math.pi / period)[None, :]
    embedding = torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)
    if dim % 2:
        embedding = F.pad(embedding, (0, 1))
    return embedding


# ----------------------------------------------------------------------------------------------
# The network
# ----------------------------------------------------------------------------------------------


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: ``x * (1 + scale) + shift`` per sample. Shapes: x (B, H, W); shift, scale (B, W)."""
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


class _AdaLNBlock(nn.Module):
    """Pre-norm transformer block whose norms are modulated by the condition (DiT adaLN-Zero).

    The gates come out of a zero-initialised projection, so every block starts as the identity and
    the network starts by predicting v = 0; training then opens the residual branches.
    """

    def __init__(self, width: int, num_heads: int, mlp_width: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.norm_attention = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.attention_out = nn.Linear(width, width)
        self.norm_mlp = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(width, mlp_width), nn.GELU(approximate="tanh"), nn.Linear(mlp_width, width)
        )
        self.modulation = nn.Linear(width, 6 * width)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, tokens: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        """tokens (B, H, W), condition (B, W) already passed through SiLU -> (B, H, W)."""
        batch, length, width = tokens.shape
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = self.modulation(condition).chunk(6, -1)

        h = _modulate(self.norm_attention(tokens), shift_a, scale_a)
        q, k, v = self.qkv(h).reshape(batch, length, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        # Full (bidirectional) attention among the H action tokens, as in pi0's action expert.
        attended = F.scaled_dot_product_attention(q, k, v)
        attended = attended.transpose(1, 2).reshape(batch, length, width)
        tokens = tokens + gate_a[:, None, :] * self.attention_out(attended)

        h = _modulate(self.norm_mlp(tokens), shift_m, scale_m)
        return tokens + gate_m[:, None, :] * self.mlp(h)


class FlowPolicy(nn.Module):
    """pi0-like action expert: predicts the flow velocity of a normalized action chunk.

    * action tokens: ``Linear(A -> W)(x_t[k]) + learned position embedding[k]``, k = 0..H-1;
    * observation condition: an MLP of the normalized observation (and of the previous one when
      ``use_prev_obs``), plus a learned task embedding when ``num_tasks > 1``;
    * time condition: sinusoidal embedding of t -> MLP;
    * both conditions are summed into one vector that modulates every block (adaLN-Zero);
    * output: ``Linear(W -> A)`` per token, zero-initialised.

    The observation part is computed once per chunk with :meth:`encode_observation` and reused by
    all M velocity evaluations (:meth:`velocity`). Normalization statistics are buffers, so they
    travel with the weights in the checkpoint.
    """

    def __init__(self, config: PolicyConfig, stats: NormalizationStats | None = None) -> None:
        super().__init__()
        if not isinstance(config, PolicyConfig):
            raise ValueError(f"config must be a PolicyConfig, got {type(config).__name__}")
        if stats is None:
            stats = NormalizationStats.identity(config.obs_dim, config.action_dim)
        if stats.obs_mean.shape != (config.obs_dim,):
            raise ValueError(
                f"stats.obs_mean must have shape ({config.obs_dim},), got {stats.obs_mean.shape}"
            )
        if stats.action_low.shape != (config.action_dim,):
            raise ValueError(
                f"stats.action_low must have shape ({config.action_dim},), "
                f"got {stats.action_low.shape}"
            )
        self.config = config
        width = config.width

        self.register_buffer("obs_mean", torch.from_numpy(stats.obs_mean.copy()))
        self.register_buffer("obs_std", torch.from_numpy(stats.obs_std.copy()))
        self.register_buffer("action_low", torch.from_numpy(stats.action_low.copy()))
        self.register_buffer("action_high", torch.from_numpy(stats.action_high.copy()))

        obs_input_dim = config.obs_dim * (2 if config.use_prev_obs else 1)
        self.obs_encoder = nn.Sequential(
            nn.Linear(obs_input_dim, width),
            nn.SiLU(),
            nn.Linear(width, width),
            nn.SiLU(),
            nn.Linear(width, width),
        )
        self.task_embedding = (
            nn.Embedding(config.num_tasks, width) if config.num_tasks > 1 else None
        )
        self.time_encoder = nn.Sequential(
            nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width)
        )
        self.action_embedding = nn.Linear(config.action_dim, width)
        self.position_embedding = nn.Parameter(torch.randn(config.chunk_size, width) * 0.02)
        self.blocks = nn.ModuleList(
            _AdaLNBlock(width, config.num_heads, config.mlp_width) for _ in range(config.depth)
        )
        self.final_norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Linear(width, 2 * width)
        self.output = nn.Linear(width, config.action_dim)
        for layer in (self.final_modulation, self.output):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    # -- normalization -------------------------------------------------------------------------

    @property
    def stats(self) -> NormalizationStats:
        """The normalization statistics as NumPy (a copy)."""
        return NormalizationStats(
            obs_mean=self.obs_mean.detach().cpu().numpy(),
            obs_std=self.obs_std.detach().cpu().numpy(),
            action_low=self.action_low.detach().cpu().numpy(),
            action_high=self.action_high.detach().cpu().numpy(),
        )

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Raw (..., A) -> normalized (..., A) with this model's statistics."""
        return normalize_actions(actions, self.action_low, self.action_high)

    def unnormalize_actions(self, actions_normalized: torch.Tensor) -> torch.Tensor:
        """Normalized (..., A) -> raw (..., A) with this model's statistics."""
        return unnormalize_actions(actions_normalized, self.action_low, self.action_high)

    # -- forward pieces ------------------------------------------------------------------------

    def encode_observation(
        self,
        obs: torch.Tensor,
        prev_obs: torch.Tensor | None = None,
        task_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Condition vector of raw observations (normalized here).

        Args:
            obs: (B, O) raw observations.
            prev_obs: (B, O) raw observations one environment step earlier; required iff
                ``config.use_prev_obs`` (at an episode's first step pass ``obs`` itself).
            task_index: (B,) int64 task ids in [0, num_tasks); required iff ``num_tasks > 1``.

        Returns:
            obs_features (B, W).
        """
        config = self.config
        if obs.ndim != 2 or obs.shape[1] != config.obs_dim:
            raise ValueError(f"obs must have shape (B, {config.obs_dim}), got {tuple(obs.shape)}")
        features = normalize_observations(obs, self.obs_mean, self.obs_std)
        if config.use_prev_obs:
            if prev_obs is None:
                raise ValueError(
                    "prev_obs is required: the policy was built with use_prev_obs=True"
                )
            if prev_obs.shape != obs.shape:
                raise ValueError(
                    f"prev_obs must have the shape of obs {tuple(obs.shape)}, "
                    f"got {tuple(prev_obs.shape)}"
                )
            prev = normalize_observations(prev_obs, self.obs_mean, self.obs_std)
            features = torch.cat([features, prev], dim=-1)
        encoded = self.obs_encoder(features)
        if self.task_embedding is not None:
            if task_index is None:
                raise ValueError(
                    f"task_index is required: the policy is multi-task (num_tasks={config.num_tasks})"
                )
            if task_index.shape != (obs.shape[0],):
                raise ValueError(
                    f"task_index must have shape ({obs.shape[0]},), got {tuple(task_index.shape)}"
                )
            low, high = int(task_index.min()), int(task_index.max())
            if low < 0 or high >= config.num_tasks:
                raise ValueError(
                    f"task_index must lie in [0, {config.num_tasks}), got values in [{low}, {high}]"
                )
            encoded = encoded + self.task_embedding(task_index.long())
        return encoded

    def velocity(
        self, x: torch.Tensor, t: torch.Tensor | float, obs_features: torch.Tensor
    ) -> torch.Tensor:
        """Predicted flow velocity at a noisy normalized chunk (t = 1 noise, t = 0 data).

        Args:
            x: (B, H, A) normalized noisy chunk x_t.
            t: (B,) flow times (a scalar or 0-d tensor is broadcast to the batch).
            obs_features: (B, W) from :meth:`encode_observation`.

        Returns:
            v (B, H, A), an estimate of ``noise - actions``.
        """
        config = self.config
        batch = x.shape[0]
        if x.shape[1:] != (config.chunk_size, config.action_dim):
            raise ValueError(
                f"x must have shape (B, {config.chunk_size}, {config.action_dim}), "
                f"got {tuple(x.shape)}"
            )
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
        if t.ndim == 0:
            t = t.expand(batch)
        if t.shape != (batch,):
            raise ValueError(f"t must have shape ({batch},) or be a scalar, got {tuple(t.shape)}")

        time_features = self.time_encoder(sinusoidal_time_embedding(t, config.width))
        condition = F.silu(obs_features + time_features)
        tokens = self.action_embedding(x) + self.position_embedding
        for block in self.blocks:
            tokens = block(tokens, condition)
        shift, scale = self.final_modulation(condition).chunk(2, dim=-1)
        return self.output(_modulate(self.final_norm(tokens), shift, scale))

    def forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor | float,
        obs: torch.Tensor,
        prev_obs: torch.Tensor | None = None,
        task_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``velocity(x, t, encode_observation(obs, prev_obs, task_index))``; shapes as there."""
        return self.velocity(x, t, self.encode_observation(obs, prev_obs, task_index))

    def num_parameters(self) -> int:
        """Number of learned parameters (the normalization buffers excluded)."""
        return sum(p.numel() for p in self.parameters())


# ----------------------------------------------------------------------------------------------
# ChunkPolicy adapter
# ----------------------------------------------------------------------------------------------


def _as_float_tensor(name: str, value: Any, expected_shape: tuple[int, ...]) -> torch.Tensor:
    array = np.asarray(value, dtype=np.float32)
    if array.shape != expected_shape:
        raise ValueError(f"{name} must have shape {expected_shape}, got {array.shape}")
    return torch.from_numpy(np.ascontiguousarray(array))


class FlowChunkPolicy:
    """``ChunkPolicy`` adapter around a :class:`FlowPolicy` for DVAC's executors.

    Each call draws noise (B, H, A) from its own seeded ``torch.Generator``, integrates the
    velocity field with :func:`dvac.sample` (uniform Euler from t = 1 (noise) to t = 0 (data),
    M = ``num_steps`` evaluations) in the model's normalized action space, and returns the chunk
    unnormalized, the denoising variance V(k) of the last ``tail`` clean estimates (normalized
    space, summed over the A action dimensions) and nfe = M.

    Observations may be passed as an array (B, O) or as a dict with keys ``"observation"`` (B, O),
    optionally ``"prev_observation"`` (B, O), ``"task_index"`` (B,) and ``"noise"`` (B, H, A);
    keyword arguments of :meth:`predict_chunk` take precedence over dict entries. Noise given by
    the caller (standard normal, in the normalized action space) is used as is and the generator
    is not advanced.
    """

    def __init__(
        self,
        model: FlowPolicy,
        *,
        num_steps: int | None = None,
        tail: int = 5,
        seed: int = 0,
        task_index: int | None = None,
        return_estimates: bool = False,
    ) -> None:
        """
        Args:
            model: the trained network (the EMA weights); put in eval mode here.
            num_steps: M Euler steps; None = ``model.config.num_steps``.
            tail: L, number of final clean estimates the variance is computed over, 2 <= L <= M.
            seed: seed of the noise generator.
            task_index: default task id for a multi-task model when a call gives none.
            return_estimates: also return the last L clean estimates (B, L, H, A), normalized.
        """
        if not isinstance(model, FlowPolicy):
            raise ValueError(f"model must be a FlowPolicy, got {type(model).__name__}")
        num_steps = model.config.num_steps if num_steps is None else num_steps
        require_int("num_steps", num_steps, low=1)
        # A variance needs at least two estimates (dvac.sample enforces the same range).
        require_int("tail", tail, low=2)
        if tail > num_steps:
            raise ValueError(f"tail must be <= num_steps={num_steps}, got {tail!r}")
        require_int("seed", seed, low=0)
        if task_index is not None:
            require_int("task_index", task_index, low=0)
            if task_index >= model.config.num_tasks:
                raise ValueError(
                    f"task_index must be < num_tasks={model.config.num_tasks}, got {task_index!r}"
                )
        self.model = model.eval()
        self.num_steps = int(num_steps)
        self.tail = int(tail)
        self.task_index = task_index
        self.return_estimates = bool(return_estimates)
        self._generator = torch.Generator(device="cpu")
        self.reseed(seed)

    @property
    def chunk_size(self) -> int:
        """H."""
        return self.model.config.chunk_size

    @property
    def action_dim(self) -> int:
        """A."""
        return self.model.config.action_dim

    def reseed(self, seed: int) -> None:
        """Restart the noise stream (e.g. at the start of each evaluation episode)."""
        require_int("seed", seed, low=0)
        self._generator.manual_seed(int(seed))

    def predict_chunk(
        self,
        obs: np.ndarray | Mapping[str, np.ndarray],
        *,
        prev_obs: np.ndarray | None = None,
        task_index: np.ndarray | int | None = None,
        noise: np.ndarray | None = None,
    ) -> dvac.ChunkOutput:
        """One policy call.

        Args:
            obs: (B, O) raw observations, or a dict (see the class docstring).
            prev_obs: (B, O) observations one environment step earlier (use_prev_obs models).
            task_index: (B,) int task ids or one int for the whole batch (multi-task models).
            noise: (B, H, A) initial flow noise x_0 (t = 1); None draws it from the policy's own
                generator. Evaluation passes noise drawn per environment, so that an episode's
                outcome does not depend on which other environments share its batch.

        Returns:
            ``dvac.ChunkOutput`` with actions (B, H, A) float32 raw; variance (B, H) in the
            normalized action space, float64 holding exactly the float32 values (so a JSON trace
            replays bit for bit); estimates (B, L, H, A) float32 normalized, or None; nfe = M.
        """
        config = self.model.config
        if isinstance(obs, Mapping):
            if "observation" not in obs:
                raise ValueError(f"obs dict must have an 'observation' key, got {sorted(obs)}")
            prev_obs = obs.get("prev_observation") if prev_obs is None else prev_obs
            noise = obs.get("noise") if noise is None else noise
            task_index = obs.get("task_index") if task_index is None else task_index
            obs = obs["observation"]
        obs_array = np.asarray(obs, dtype=np.float32)
        if obs_array.ndim != 2 or obs_array.shape[1] != config.obs_dim:
            raise ValueError(f"obs must have shape (B, {config.obs_dim}), got {obs_array.shape}")
        batch = obs_array.shape[0]
        obs_tensor = torch.from_numpy(np.ascontiguousarray(obs_array))
        prev_tensor = None
        if config.use_prev_obs:
            if prev_obs is None:
                raise ValueError(
                    "prev_obs is required: the policy was built with use_prev_obs=True"
                )
            prev_tensor = _as_float_tensor("prev_obs", prev_obs, obs_array.shape)
        task_tensor = None
        if config.num_tasks > 1:
            task_index = self.task_index if task_index is None else task_index
            if task_index is None:
                raise ValueError(
                    "task_index is required: the policy is multi-task "
                    f"(num_tasks={config.num_tasks}) and no default task_index was set"
                )
            task_array = np.broadcast_to(np.asarray(task_index, dtype=np.int64), (batch,))
            task_tensor = torch.from_numpy(task_array.copy())

        with torch.inference_mode():
            obs_features = self.model.encode_observation(obs_tensor, prev_tensor, task_tensor)
            if noise is None:
                noise_tensor = torch.randn(
                    (batch, config.chunk_size, config.action_dim), generator=self._generator
                )
            else:
                shape = (batch, config.chunk_size, config.action_dim)
                noise_tensor = _as_float_tensor("noise", noise, shape)

            def velocity_fn(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                return self.model.velocity(x, t, obs_features)

            result = dvac.sample(velocity_fn, noise_tensor, self.num_steps, tail=self.tail)
            actions = self.model.unnormalize_actions(torch.as_tensor(result.actions))
            variance = np.asarray(_to_numpy(result.variance), dtype=np.float64)
            estimates = (
                np.asarray(_to_numpy(result.estimates), dtype=np.float32)
                if self.return_estimates
                else None
            )
        return dvac.ChunkOutput(
            actions=actions.numpy().astype(np.float32, copy=False),
            variance=variance,
            estimates=estimates,
            nfe=int(result.nfe),
        )


def _to_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


# ----------------------------------------------------------------------------------------------
# Checkpoints: safetensors + JSON, never pickle
# ----------------------------------------------------------------------------------------------


class CheckpointError(ValueError):
    """A checkpoint exists but cannot be read (corrupt, truncated, or from another model)."""


def save_checkpoint(
    model: FlowPolicy,
    config: PolicyConfig,
    path: str | os.PathLike,
    *,
    tasks: Sequence[str] | None = None,
) -> Path:
    """Save ``model`` (weights + normalization buffers) and ``config`` into directory ``path``.

    Writes ``model.safetensors`` and then ``config.json``, each atomically (temp file +
    ``os.replace``); ``config.json`` goes last, so its presence means the weights are complete.
    ``tasks`` (the training data's task names: task id i is ``tasks[i]``) is stored in
    ``config.json`` under ``"tasks"``, so that an evaluator can map a task name to the id a
    multi-task model was trained with; read it back with :func:`checkpoint_tasks`.

    Returns:
        The checkpoint directory.
    """
    from safetensors.torch import save_file

    if not isinstance(model, FlowPolicy):
        raise ValueError(f"model must be a FlowPolicy, got {type(model).__name__}")
    if config != model.config:
        raise ValueError(f"config must equal model.config ({model.config}), got {config}")
    if tasks is not None:
        tasks = list(tasks)
        if not all(isinstance(task, str) for task in tasks):
            raise ValueError(f"tasks must be a sequence of str, got {tasks!r}")
        if config.num_tasks > 1 and len(tasks) != config.num_tasks:
            raise ValueError(
                f"tasks must name num_tasks={config.num_tasks} tasks, got {len(tasks)}: {tasks}"
            )
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {
        name: tensor.detach().cpu().contiguous() for name, tensor in model.state_dict().items()
    }
    atomic_write(
        directory / CHECKPOINT_WEIGHTS_FILE,
        lambda temp: save_file(tensors, str(temp), metadata={"format": _CHECKPOINT_FORMAT}),
    )
    document = {"format": _CHECKPOINT_FORMAT, "policy_config": config.to_dict(), "tasks": tasks}
    atomic_write(
        directory / CHECKPOINT_CONFIG_FILE,
        lambda temp: temp.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n"),
    )
    return directory


def _checkpoint_paths(path: str | os.PathLike) -> tuple[Path, Path, Path]:
    """(directory, weights file, config file) of a checkpoint given its directory or weights file."""
    directory = Path(path)
    if directory.name == CHECKPOINT_WEIGHTS_FILE:
        directory = directory.parent
    return directory, directory / CHECKPOINT_WEIGHTS_FILE, directory / CHECKPOINT_CONFIG_FILE


def _read_checkpoint_document(directory: Path, config_path: Path) -> dict[str, Any]:
    """The parsed ``config.json``; FileNotFoundError / CheckpointError naming the path."""
    if not config_path.is_file():
        raise FileNotFoundError(f"no FlowPolicy checkpoint at {directory}: missing {config_path}")
    try:
        document = json.loads(config_path.read_text())
        found = document.get("format") if isinstance(document, dict) else type(document).__name__
        if found != _CHECKPOINT_FORMAT:
            raise ValueError(f"format is {found!r}, expected {_CHECKPOINT_FORMAT!r}")
    except ValueError as error:  # json.JSONDecodeError is a ValueError
        raise CheckpointError(f"corrupt checkpoint config {config_path}: {error}") from error
    return document


def checkpoint_tasks(path: str | os.PathLike) -> tuple[str, ...] | None:
    """Task names stored with a checkpoint (task id i is the i-th name), or None if none were."""
    directory, _, config_path = _checkpoint_paths(path)
    tasks = _read_checkpoint_document(directory, config_path).get("tasks")
    return None if tasks is None else tuple(tasks)


def load_checkpoint(path: str | os.PathLike) -> FlowPolicy:
    """Load a :class:`FlowPolicy` saved by :func:`save_checkpoint` (in eval mode, on the CPU).

    Args:
        path: the checkpoint directory (or its ``model.safetensors`` file).

    Raises:
        FileNotFoundError: the directory or one of its two files is missing (names the path).
        CheckpointError: a file is corrupt or does not match the config (names the path).
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    directory, weights_path, config_path = _checkpoint_paths(path)
    for required in (weights_path, config_path):
        if not required.is_file():
            raise FileNotFoundError(f"no FlowPolicy checkpoint at {directory}: missing {required}")
    document = _read_checkpoint_document(directory, config_path)
    try:
        config = PolicyConfig.from_dict(document["policy_config"])
    except (ValueError, KeyError, TypeError) as error:
        raise CheckpointError(f"corrupt checkpoint config {config_path}: {error}") from error

    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"corrupt checkpoint weights {weights_path}: {error}") from error

    model = FlowPolicy(config)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as error:
        raise CheckpointError(
            f"checkpoint weights {weights_path} do not match its config {config_path}: {error}"
        ) from error
    return model.eval()
