"""PolicyConfig: the frozen, validated settings of a FlowPolicy (architecture and flow matching)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, TypeVar

from dvac._validate import require_bool, require_float, require_int

__all__ = ["PolicyConfig", "config_from_dict"]

_Config = TypeVar("_Config")


def config_from_dict(cls: type[_Config], data: Mapping[str, Any]) -> _Config:
    """The dataclass ``cls`` built from ``data`` (its ``to_dict()``); ``ValueError`` for a key that is not a field
    (a typo is not ignored) or data that is not a mapping. The dataclass validates the values."""
    if not isinstance(data, Mapping):
        raise ValueError(f"data must be a mapping of {cls.__name__} fields, got data={data!r}")
    unknown = sorted(set(data) - {f.name for f in fields(cls)})
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s): {unknown}")
    return cls(**dict(data))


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
        # a NumPy bool is stored as a Python bool, so that config.json stays plain JSON
        object.__setattr__(self, "use_prev_obs", require_bool("use_prev_obs", self.use_prev_obs))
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
        require_float("time_min", self.time_min, low=0.0)
        if not self.time_min < 1.0:
            raise ValueError(f"time_min must be < 1, got time_min={self.time_min!r}")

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
        return config_from_dict(cls, data)
