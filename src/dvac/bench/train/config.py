"""Training settings: TrainConfig, its presets, and the learning-rate and EMA-decay schedules."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from typing import Any

from dvac._validate import require_float, require_int
from dvac.bench.policy.config import config_from_dict

__all__ = ["TRAIN_PRESETS", "TrainConfig", "ema_decay_at", "learning_rate_at", "weak_checkpoint_steps"]


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of :func:`train` (frozen, validated). Presets: :data:`TRAIN_PRESETS`."""

    steps: int = 4000
    """Optimizer steps."""

    batch_size: int = 96
    """(observation, chunk) pairs per step, drawn uniformly with replacement from all frames.
    96 x 4000 steps fits the "one task in <= 5 minutes on 2 CPU cores" budget (measured
    1400-1550 pairs/s for the default 1.0M-parameter policy: 62-68 s per 1000 steps)."""

    learning_rate: float = 3e-4
    """Peak AdamW learning rate (reached at the end of the warmup)."""

    weight_decay: float = 1e-4
    """AdamW decoupled weight decay, applied to matrices only (not to biases or norms)."""

    adam_beta1: float = 0.9
    """AdamW first-moment decay."""

    adam_beta2: float = 0.95
    """AdamW second-moment decay (0.95 rather than 0.999: steadier with small noisy batches)."""

    warmup_steps: int = 200
    """Linear learning-rate warmup from ~0 to `learning_rate`; must be <= `steps`."""

    final_lr_fraction: float = 0.1
    """The cosine schedule decays to `learning_rate * final_lr_fraction` at the last step."""

    ema_decay: float = 0.999
    """Decay of the weight EMA (the saved model). Warmed up as min(decay, (1+k)/(10+k)) so that
    short runs are not dominated by the random initial weights."""

    grad_clip_norm: float | None = 1.0
    """Clip the global gradient norm to this value; None disables clipping."""

    seed: int = 0
    """Seeds the initial weights, the batch indices, the flow times and the noise."""

    num_threads: int | None = 2
    """``torch.set_num_threads`` during training (restored afterwards); None leaves it as is."""

    log_every: int = 50
    """Steps per entry of the loss curve (and per progress-bar update)."""

    weak_checkpoint_at: float | None = None
    """Also save the EMA weights after this fraction of the steps, 0 < f < 1 (after
    :func:`weak_checkpoint_steps` optimizer steps), into ``<out_dir>/weak/``: an early checkpoint of
    the same run, the weak policy of BID's forward contrast. Saving only reads the weights, so the
    final weights are bit-identical to a run without it. None: no weak checkpoint."""

    def __post_init__(self) -> None:
        require_int("steps", self.steps, low=1)
        require_int("batch_size", self.batch_size, low=1)
        require_float("learning_rate", self.learning_rate, positive=True)
        require_float("weight_decay", self.weight_decay, low=0.0)
        for name in ("adam_beta1", "adam_beta2", "ema_decay"):
            value = getattr(self, name)
            require_float(name, value, low=0.0)
            if not value < 1.0:
                raise ValueError(f"{name} must be < 1, got {name}={value!r}")
        require_int("warmup_steps", self.warmup_steps, low=0)
        if self.warmup_steps > self.steps:
            raise ValueError(
                f"warmup_steps must be <= steps={self.steps}, got warmup_steps={self.warmup_steps!r}"
            )
        require_float("final_lr_fraction", self.final_lr_fraction, low=0.0, high=1.0)
        if self.grad_clip_norm is not None:
            require_float("grad_clip_norm", self.grad_clip_norm, positive=True)
        require_int("seed", self.seed, low=0)
        if self.num_threads is not None:
            require_int("num_threads", self.num_threads, low=1)
        require_int("log_every", self.log_every, low=1)
        if self.weak_checkpoint_at is not None:
            require_float("weak_checkpoint_at", self.weak_checkpoint_at, positive=True)
            if not self.weak_checkpoint_at < 1.0:
                raise ValueError(f"weak_checkpoint_at must be in (0, 1), got weak_checkpoint_at={self.weak_checkpoint_at!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form. ``weak_checkpoint_at`` appears only when set, so that the runs finished
        before it existed still match their config (and are reused rather than refused)."""
        data = asdict(self)
        if data["weak_checkpoint_at"] is None:
            del data["weak_checkpoint_at"]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        return config_from_dict(cls, data)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TrainConfig:
        """A named preset from :data:`TRAIN_PRESETS`, with fields optionally overridden."""
        if name not in TRAIN_PRESETS:
            raise ValueError(f"name must be one of {sorted(TRAIN_PRESETS)}, got {name!r}")
        return replace(TRAIN_PRESETS[name], **overrides)


TRAIN_PRESETS: dict[str, TrainConfig] = {
    # Seconds: checks that the pipeline runs end to end; the policy is not usable.
    "smoke": TrainConfig(steps=50, batch_size=32, warmup_steps=5, log_every=10),
    # One MetaWorld task on 2 CPU cores in about five minutes.
    "default": TrainConfig(),
    # More steps for multi-task datasets or when the time is there.
    "long": TrainConfig(steps=20000, batch_size=256, warmup_steps=500, log_every=100),
}
"""Named :class:`TrainConfig` presets: ``smoke`` (seconds), ``default`` (~5 min), ``long``."""


def learning_rate_at(step: int, config: TrainConfig) -> float:
    """Learning rate of optimizer step ``step`` (0-based): linear warmup, then cosine decay.

    Warmup: ``lr * (step + 1) / warmup_steps`` for step < warmup_steps. Then, with
    p = (step - warmup) / (steps - warmup) in [0, 1):
    ``lr * (f + (1 - f) * 0.5 * (1 + cos(pi * p)))``, f = final_lr_fraction.
    """
    require_int("step", step, low=0)
    if step < config.warmup_steps:
        return config.learning_rate * (step + 1) / config.warmup_steps
    decay_steps = max(1, config.steps - config.warmup_steps)
    progress = min(1.0, (step - config.warmup_steps) / decay_steps)
    cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
    fraction = config.final_lr_fraction
    return config.learning_rate * (fraction + (1.0 - fraction) * cosine)


def weak_checkpoint_steps(config: TrainConfig) -> int | None:
    """Optimizer steps after which the weak checkpoint is saved: ``max(1, round(f * steps))``, or None."""
    if config.weak_checkpoint_at is None:
        return None
    return max(1, min(config.steps, round(config.weak_checkpoint_at * config.steps)))


def ema_decay_at(step: int, ema_decay: float) -> float:
    """EMA decay used after optimizer step ``step`` (0-based): ``min(ema_decay, (1+step)/(10+step))``.

    The warmup keeps the average from being anchored to the random initial weights: the first
    update copies 90% of the new weights, and the nominal decay is reached after ~10/(1-decay) steps.
    """
    require_int("step", step, low=0)
    return min(ema_decay, (1.0 + step) / (10.0 + step))
