"""Evaluation test helpers: untrained policies of the MetaWorld shapes (tiny or at the default size), and
episode files compared byte for byte without their wall-clock fields.

A freshly built FlowPolicy's output layers are zero (its velocity is 0 everywhere), which makes every
chunk the same and every variance 0: useless for testing numerics. ``random_weights`` replaces every
parameter with seeded Gaussian values, so actions depend on the observation and the noise, and the
denoising variance is non-zero (about 1e-4, this project's own variance scale).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import torch

from dvac.bench.policy import FlowPolicy, PolicyConfig, save_checkpoint

TINY = {"chunk_size": 8, "width": 32, "depth": 1, "num_heads": 2, "num_steps": 4}
"""A policy small enough for plumbing tests (milliseconds per call)."""


def make_checkpoint(path: Path, *, seed: int = 0, random_weights: bool = True, tasks: Sequence[str] | None = None,
                    **config: object) -> Path:
    """Save an untrained policy (PolicyConfig defaults, i.e. 1.03M parameters, unless overridden) to ``path``."""
    torch.manual_seed(seed)
    policy_config = PolicyConfig(obs_dim=39, action_dim=4, **config)
    model = FlowPolicy(policy_config)
    if random_weights:
        with torch.no_grad():
            for parameter in model.parameters():
                fan_in = parameter.shape[-1] if parameter.ndim > 1 else 1
                parameter.copy_(torch.randn_like(parameter) * 0.5 / fan_in**0.5)
    return save_checkpoint(model, policy_config, path, tasks=tasks)


WALL_CLOCK = re.compile(rb'"(inference_time_s|sim_time_s)":[-+.0-9eE]+,')
"""The two fields of an episode record that measure time, not behaviour: removed before comparing bytes."""


LOOKAHEAD_POLICY = {"obs_dim": 39, "action_dim": 4, "chunk_size": 16, "width": 32, "depth": 1, "num_heads": 2,
                    "num_steps": 3}
"""A tiny H = 16 policy of the MetaWorld shapes, for the look-ahead (oracle) tests."""


def save_shaped_policy(path: Path, config: PolicyConfig, *, seed: int = 0) -> Path:
    """A FlowPolicy of ``config`` with seeded noise (std 0.3) added to its initial weights, saved at ``path``
    (adaLN-Zero starts as v = 0: the noise gives the untrained field some shape)."""
    torch.manual_seed(seed)
    model = FlowPolicy(config)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    save_checkpoint(model, config, path)
    return path


def strip_wall_clock(data: bytes) -> bytes:
    """An episode file's (or line's) bytes without its wall-clock fields."""
    return WALL_CLOCK.sub(b"", data)


def lines_by_seed(path: Path) -> dict[int, bytes]:
    """Each record's line without its wall-clock fields, by seed (files list episodes in finishing order)."""
    lines = [line for line in Path(path).read_bytes().split(b"\n") if line]
    return {int(re.search(rb'"seed":(\d+)', line).group(1)): strip_wall_clock(line) for line in lines}
