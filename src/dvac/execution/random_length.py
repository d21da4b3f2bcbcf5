"""Random executed lengths, the null model: N_exec drawn uniformly from [n_min, n_max] at every policy call.

Any adaptive rule should beat random lengths at the same mean N_exec: mixing horizons alone changes success
at a given cost. ``random-A-B`` draws from the integers A..B; ``random-meanX`` from the widest integer range
centred on X inside [1, H], i.e. [X - w, X + w] with w = min(X - 1, H - X) (X a whole or half number, so the
ends are integers and the mean is exactly X; H = 16: mean 8 -> [1, 15], mean 10 -> [4, 16], mean 2 -> [1, 3]).

Reproducible: the draw of call c of an episode comes from ``numpy.random.default_rng([salt, *episode key, c])``
where the episode key is the seed given to ``reset(seeds=...)`` (the benchmark passes the layout seed), so an
episode's lengths depend neither on its slot nor on its batch.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validate import is_int, require_float, require_int
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord
from .context import NULL_MODEL, BuildContext, Needs
from .naming import format_number

__all__ = ["RandomLength", "RandomConfig", "RandomFamily", "matched_range"]

_SALT = 0x52414E44  # "RAND"


def matched_range(mean: float, horizon: int) -> tuple[int, int]:
    """The widest integer range [lo, hi] inside [1, H] whose uniform mean is exactly ``mean`` (2 * mean whole)."""
    mean = require_float("mean", mean, low=1.0, high=float(horizon))
    if not float(2 * mean).is_integer():
        raise ValueError(f"mean must be a whole or half number (the range's ends are integers), got mean={mean}")
    half = min(mean - 1.0, horizon - mean)
    return int(round(mean - half)), int(round(mean + half))


class RandomLength(ChunkExecutor):
    """Execute N_exec ~ Uniform{n_min, ..., n_max} actions of each chunk (give ``mean`` to match a mean instead)."""

    counts_actions = True

    def __init__(self, policy: ChunkPolicy, n_min: int | None = None, n_max: int | None = None, *,
                 mean: float | None = None, num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        if (mean is None) == (n_min is None or n_max is None):
            raise ValueError(f"give either n_min and n_max or mean, got n_min={n_min!r}, n_max={n_max!r}, mean={mean!r}")
        if mean is None:
            n_min = require_int("n_min", n_min, low=1)
            n_max = require_int("n_max", n_max, low=n_min)
        else:
            mean = require_float("mean", mean, low=1.0)
        self.n_min, self.n_max, self.mean = n_min, n_max, mean

    def range_for(self, horizon: int) -> tuple[int, int]:
        """[n_min, n_max] used with chunks of ``horizon`` actions."""
        if self.mean is not None:
            return matched_range(self.mean, horizon)
        if self.n_max > horizon:
            raise ValueError(f"n_max must be <= the chunk size H={horizon}, got n_max={self.n_max}")
        return self.n_min, self.n_max

    def _execution_lengths(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> tuple[np.ndarray, None]:
        lo, hi = self.range_for(output.actions.shape[1])
        draws = [np.random.default_rng([_SALT, *self._episode_key(int(e)), int(self.policy_calls[e])]).integers(lo, hi + 1)
                 for e in env_ids]
        return np.asarray(draws, dtype=np.int64), None

    def _check_latency(self, d: int, horizon: int | None) -> None:
        if d and horizon is not None:
            lo, hi = self.range_for(horizon)
            if lo <= d or hi + d > horizon:
                raise ValueError(f"random lengths [{lo}, {hi}] cannot run with latency={d}: need n_min > latency "
                                 f"and n_max + latency <= H={horizon}")

    def __repr__(self) -> str:
        spec = f"mean={self.mean}" if self.mean is not None else f"n_min={self.n_min}, n_max={self.n_max}"
        return f"RandomLength({spec}, num_envs={self.num_envs})"


@dataclass(frozen=True)
class RandomConfig:
    """Uniform random executed lengths: a range, or a mean (the range then follows from H, see the module)."""

    n_min: int | None = None
    """Smallest N_exec (>= 1), with ``n_max``; None when ``mean`` is given."""
    n_max: int | None = None
    """Largest N_exec (>= n_min, <= H)."""
    mean: float | None = None
    """Target mean N_exec (a whole or half number in [1, H]); None when the range is given."""

    def __post_init__(self) -> None:
        if self.mean is None:
            if not (is_int(self.n_min) and is_int(self.n_max)) or self.n_min < 1 or self.n_max < self.n_min:
                raise ValueError(f"a random method needs 1 <= n_min <= n_max, got n_min={self.n_min!r}, n_max={self.n_max!r}")
        else:
            if self.n_min is not None or self.n_max is not None:
                raise ValueError("a random method takes a range (n_min, n_max) or a mean, not both")
            require_float("mean", self.mean, low=1.0)
            if not float(2 * self.mean).is_integer():
                raise ValueError(f"mean must be a whole or half number, got mean={self.mean!r}")


class RandomFamily:
    """``random-A-B`` / ``random-meanX``, the null model."""

    kind = "random"
    role = NULL_MODEL
    syntax = "'random-A-B' (uniform N_exec in A..B, e.g. random-2-16) or 'random-meanX' (e.g. random-mean8)"
    examples = ("random-2-16", "random-mean8", "random-mean2.5")
    _range = re.compile(r"^random-(\d+)-(\d+)$")
    _mean = re.compile(r"^random-mean(\d+(?:\.5)?)$")

    def parse(self, name: str) -> RandomConfig | None:
        if m := self._range.match(name):
            return RandomConfig(n_min=int(m.group(1)), n_max=int(m.group(2)))
        if m := self._mean.match(name):
            return RandomConfig(mean=float(m.group(1)))
        return None

    def name(self, config: RandomConfig) -> str:
        if config.mean is not None:
            return f"random-mean{format_number(config.mean)}"
        return f"random-{config.n_min}-{config.n_max}"

    def strategy(self, config: RandomConfig, chunk_size: int) -> dict[str, Any]:
        lo, hi = (config.n_min, config.n_max) if config.mean is None else matched_range(config.mean, chunk_size)
        return {"kind": self.kind, "n_min": lo, "n_max": hi, "mean": (lo + hi) / 2, "matched": config.mean is not None}

    def check(self, config: RandomConfig, chunk_size: int) -> None:
        if config.mean is not None:
            if config.mean > chunk_size:
                raise ValueError(f"method {self.name(config)!r} has mean {config.mean} > the policy's chunk size H={chunk_size}")
        elif config.n_max > chunk_size:
            raise ValueError(f"method {self.name(config)!r} has n_max={config.n_max} > the policy's chunk size H={chunk_size}")

    def needs(self, config: RandomConfig) -> Needs:
        return Needs()

    def build(self, config: RandomConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return RandomLength(policy, config.n_min, config.n_max, mean=config.mean, num_envs=context.num_envs,
                            record=context.record)
