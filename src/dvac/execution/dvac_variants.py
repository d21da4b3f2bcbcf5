"""DVAC variants (the paper's future work): hysteresis, smoothing, quantile and per-index z-score thresholds,
a gripper-flip trigger and per-dimension weights. The paper's rule, :class:`dvac.DVAC`, is not touched.

Every variant reads the same V(0..H-1) and keeps a rolling window of each environment's last m sequences
(pushed after the decision, as Algorithm 1 orders it; an empty window uses the current chunk's own values):

    threshold   dvac-alphaA  tau = mu + A sigma of the window's scalars      (as the paper)
                dvac-tauT    tau = T
                dvac-qQ      tau = the Q-quantile of the window's scalars    (linear interpolation)
                dvac-zZ      index k is high when (V(k) - mu_k) / sigma_k > Z, mu_k, sigma_k over the window's
                             values AT index k (V grows with k); needs 2 chunks in the window, else no cut
    modifiers   -hystC       cut only at the first run of C consecutive high indices (N_exec = its start)
                -smoothW     V is first averaged over a centred window of W indices (the window holds smoothed V)
                -grip        also cut before a predicted gripper flip (sign change of the last action dim)
                -nogrip      V excludes the last action dimension (from the policy's tail estimates)

N_exec = the first cut index, clipped to [n_min, n_max]; n_max when there is none. Host NumPy (float64).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .._array import to_numpy
from .._validate import is_int, is_real
from ..maths import check_finite, tail_variance
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord, Plan
from .context import DEPLOYABLE, BuildContext, Needs
from .naming import NUMBER, format_number

__all__ = ["DVACVariant", "DVACVariantConfig", "DVACVariantFamily", "smooth_indices", "first_run", "gripper_flip_index"]

_THRESHOLDS = {"alpha": "alpha", "tau": "tau", "quantile": "q", "zscore": "z"}


def smooth_indices(variance: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average over the last axis: (..., H) -> (..., H), index k averages k-(W-1)//2 .. k+W//2
    (clipped to [0, H-1], so the ends average fewer values). W = 1 returns the input."""
    if width <= 1:
        return np.asarray(variance, dtype=np.float64)
    v = np.asarray(variance, dtype=np.float64)
    horizon = v.shape[-1]
    csum = np.concatenate([np.zeros((*v.shape[:-1], 1)), np.cumsum(v, axis=-1)], axis=-1)
    lo = np.clip(np.arange(horizon) - (width - 1) // 2, 0, horizon)
    hi = np.clip(np.arange(horizon) + width // 2 + 1, 0, horizon)
    return (csum[..., hi] - csum[..., lo]) / (hi - lo)


def first_run(high: np.ndarray, length: int) -> np.ndarray:
    """(b,) int64: the first k where high[k .. k+length-1] are all True, -1 where none. ``high``: (b, H) bool."""
    b, horizon = high.shape
    if length > horizon:
        return np.full(b, -1, dtype=np.int64)
    run = np.ones((b, horizon - length + 1), dtype=bool)
    for j in range(length):
        run &= high[:, j : horizon - length + 1 + j]
    return np.where(run.any(axis=1), run.argmax(axis=1), -1).astype(np.int64)


def gripper_flip_index(actions: np.ndarray) -> np.ndarray:
    """(b,) int64: the first k >= 1 where the last action dim changes sign ((a > 0) flips), -1 where none.
    ``actions``: (b, H, A), environment space (MetaWorld: -1 opens, +1 closes the gripper)."""
    closed = np.asarray(actions)[..., -1] > 0
    flip = closed[:, 1:] != closed[:, :-1]
    return np.where(flip.any(axis=1), flip.argmax(axis=1) + 1, -1).astype(np.int64)


@dataclass(frozen=True)
class DVACVariantConfig:
    """A DVAC variant; at least one of a quantile/z-score threshold or a modifier (else it is the paper's rule)."""

    threshold: str = "alpha"
    """How tau is set: alpha (mu + value*sigma), tau (fixed), quantile (of the window), zscore (per index)."""
    value: float = 2.0
    """alpha, tau (> 0), the quantile q in (0, 1), or the z-score."""
    hysteresis: int = 1
    """C: a cut needs C consecutive high indices (1: the first high index, as the paper)."""
    smooth: int = 1
    """W: centred moving-average width over the indices before thresholding (1: none)."""
    gripper: bool = False
    """Also cut right before a predicted gripper flip."""
    nogrip: bool = False
    """Exclude the last action dimension (the gripper) from V (needs the policy's tail estimates)."""
    tail: int = 5
    """L, final clean estimates the variance is measured over (>= 2)."""
    window: int = 5
    """m, previous chunks in the rolling window (>= 1; the z-score needs >= 2)."""
    n_min: int = 1
    """Minimum executed actions."""
    n_max: int | None = None
    """Maximum executed actions; None means H."""

    def __post_init__(self) -> None:
        if self.threshold not in _THRESHOLDS:
            raise ValueError(f"threshold must be one of {sorted(_THRESHOLDS)}, got threshold={self.threshold!r}")
        if not is_real(self.value) or not np.isfinite(self.value):
            raise ValueError(f"value must be a finite number, got value={self.value!r}")
        if (self.threshold == "tau" and self.value <= 0) or (self.threshold == "alpha" and self.value < 0) or (
                self.threshold == "quantile" and not 0 < self.value < 1):
            raise ValueError(f"value={self.value!r} is out of range for threshold={self.threshold!r}")
        for name, low in (("hysteresis", 1), ("smooth", 1), ("tail", 2), ("window", 1), ("n_min", 1)):
            if not is_int(getattr(self, name)) or getattr(self, name) < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {name}={getattr(self, name)!r}")
        if self.n_max is not None and (not is_int(self.n_max) or self.n_max < self.n_min):
            raise ValueError(f"n_max must be None or an integer >= n_min={self.n_min}, got n_max={self.n_max!r}")
        for name in ("gripper", "nogrip"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {name}={getattr(self, name)!r}")
        if self.threshold == "zscore" and self.window < 2:
            raise ValueError(f"the z-score threshold needs window >= 2, got window={self.window}")
        if self.threshold in ("alpha", "tau") and self.hysteresis == 1 and self.smooth == 1 and not (self.gripper or self.nogrip):
            raise ValueError(f"threshold={self.threshold!r} with hysteresis=1, smooth=1 and neither gripper nor nogrip "
                             "is the paper's rule: use dvac.DVACConfig (method dvac-alphaA / dvac-tauT)")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class DVACVariant(ChunkExecutor):
    """Execute the prefix a DVAC variant chooses (see the module docstring), per environment."""

    def __init__(self, policy: ChunkPolicy, config: DVACVariantConfig, *, num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        if not isinstance(config, DVACVariantConfig):
            raise ValueError(f"config must be a DVACVariantConfig, got {type(config).__name__}")
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.config = config
        self.needs_estimates = config.nogrip
        self._window: np.ndarray | None = None  # (B, m, H) float64
        self._counts = np.zeros(num_envs, dtype=np.int64)
        self._slot = np.zeros(num_envs, dtype=np.int64)

    def _variance(self, output: ChunkOutput) -> Any | None:
        if not self.config.nogrip:
            return super()._variance(output)
        if output.estimates is None:
            raise ValueError("the -nogrip variant needs the policy's tail estimates: predict_chunk must return "
                             "ChunkOutput(estimates=...) (FlowChunkPolicy(return_estimates=True))")
        dims = output.estimates.shape[-1]
        weights = np.ones(dims)
        weights[-1] = 0.0
        return tail_variance(output.estimates, self.config.tail, weights=weights)

    def _variance_tail(self, num_estimates: int) -> int:
        return self.config.tail

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        c = self.config
        if variance is None:
            raise ValueError("DVACVariant needs the policy's denoising variance: predict_chunk must return "
                             "ChunkOutput(variance=...) or ChunkOutput(estimates=...); got neither")
        raw = np.asarray(to_numpy(variance), dtype=np.float64)
        check_finite(raw, non_negative=True)
        b, horizon = raw.shape
        n_max = horizon if c.n_max is None else c.n_max
        if n_max > horizon or c.n_min > horizon:
            raise ValueError(f"n_min={c.n_min} and n_max={n_max} must be <= the chunk size H={horizon}")
        v = smooth_indices(raw, c.smooth)
        if self._window is None or self._window.shape[2] != horizon:
            self._window = np.zeros((self.num_envs, c.window, horizon))
        counts = self._counts[env_ids]
        signals: dict[str, Any] = {}
        if c.smooth > 1:
            signals["smoothed"] = v
        tau = None
        if c.threshold == "zscore":
            high, z = self._zscore(v, env_ids, counts)
            signals["zscore"] = z
        else:
            tau = np.full(b, c.value) if c.threshold == "tau" else self._window_tau(v, env_ids, counts)
            high = v > tau[:, None]
        cut = first_run(high, c.hysteresis)
        if c.gripper:
            flip = gripper_flip_index(to_numpy(output.actions))
            signals["gripper_flip"] = flip
            cut = np.where((flip >= 0) & ((cut < 0) | (flip < cut)), flip, cut)
        n_exec = np.where(cut >= 0, np.clip(cut, c.n_min, n_max), n_max).astype(np.int64)
        self._push(v, env_ids)
        return Plan(n_exec=n_exec, tau=tau, signals=signals)

    def _window_tau(self, v: np.ndarray, env_ids: np.ndarray, counts: np.ndarray) -> np.ndarray:
        tau = np.empty(len(env_ids))
        for j, env in enumerate(env_ids):
            values = v[j] if counts[j] == 0 else self._window[env, : counts[j]].ravel()
            if self.config.threshold == "alpha":
                tau[j] = values.mean() + self.config.value * values.std()
            else:
                tau[j] = np.quantile(values, self.config.value)
        return tau

    def _zscore(self, v: np.ndarray, env_ids: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        high = np.zeros(v.shape, dtype=bool)
        z = np.full(v.shape, np.nan)
        for j, env in enumerate(env_ids):
            if counts[j] < 2:
                continue  # too few chunks for a per-index spread: no cut
            past = self._window[env, : counts[j]]
            mu, sd = past.mean(axis=0), past.std(axis=0)
            with np.errstate(divide="ignore", invalid="ignore"):
                z[j] = np.where(sd > 0, (v[j] - mu) / np.where(sd > 0, sd, 1.0), np.sign(v[j] - mu) * np.inf)
            high[j] = z[j] > self.config.value
        return high, z

    def _push(self, v: np.ndarray, env_ids: np.ndarray) -> None:
        self._window[env_ids, self._slot[env_ids]] = v
        self._slot[env_ids] = (self._slot[env_ids] + 1) % self.config.window
        self._counts[env_ids] = np.minimum(self._counts[env_ids] + 1, self.config.window)

    def _reset_strategy(self, env_ids: np.ndarray) -> None:
        self._counts[env_ids] = 0
        self._slot[env_ids] = 0

    def __repr__(self) -> str:
        return f"DVACVariant({self.config}, num_envs={self.num_envs})"


_SUFFIXES = (("L", "tail"), ("m", "window"), ("nmin", "n_min"), ("nmax", "n_max"), ("hyst", "hysteresis"), ("smooth", "smooth"))


class DVACVariantFamily:
    """DVAC variants; the plain paper rule (alpha or tau without a modifier) is :class:`~dvac.execution.adaptive.DVACFamily`'s."""

    kind = "dvac-variant"
    role = DEPLOYABLE
    examples = ("dvac-alpha2-hyst2", "dvac-alpha2-smooth3", "dvac-q0.9", "dvac-z2", "dvac-alpha2-grip",
                "dvac-alpha2-nogrip", "dvac-tau0.01-hyst3-L3")
    syntax = ("'dvac-alphaA|tauT|qQ|zZ' with modifiers -hyst<C> -smooth<W> -grip -nogrip (e.g. dvac-alpha2-hyst2, "
              "dvac-q0.9, dvac-z2, dvac-alpha2-nogrip), optionally -L<tail> -m<window> -nmin<n> -nmax<n>")
    _head = re.compile(rf"^dvac-(alpha|tau|q|z)({NUMBER})$")

    def parse(self, name: str) -> DVACVariantConfig | None:
        if not name.startswith("dvac-"):
            return None
        options: dict[str, Any] = {}
        for key, attr in _SUFFIXES:
            if m := re.search(rf"-{key}(\d+)(?=-|$)", name):
                options[attr] = int(m.group(1))
        for flag in ("grip", "nogrip"):
            if re.search(rf"-{flag}(?=-|$)", name):
                options["gripper" if flag == "grip" else "nogrip"] = True
        head = re.sub(r"-((L|m|nmin|nmax|hyst|smooth)\d+|grip|nogrip)(?=-|$)", "", name)
        m = self._head.match(head)
        if not m:
            return None
        threshold = {v: k for k, v in _THRESHOLDS.items()}[m.group(1)]
        if threshold in ("alpha", "tau") and not {"hysteresis", "smooth", "gripper", "nogrip"} & set(options):
            return None  # the paper's rule, named by the dvac family
        return DVACVariantConfig(threshold=threshold, value=float(m.group(2)), **options)

    def name(self, c: DVACVariantConfig) -> str:
        parts = [f"dvac-{_THRESHOLDS[c.threshold]}{format_number(c.value)}"]
        parts += [f"hyst{c.hysteresis}"] if c.hysteresis != 1 else []
        parts += [f"smooth{c.smooth}"] if c.smooth != 1 else []
        parts += ["grip"] if c.gripper else []
        parts += ["nogrip"] if c.nogrip else []
        default = DVACVariantConfig(threshold="quantile", value=0.5)
        parts += [f"{key}{getattr(c, attr)}" for key, attr in _SUFFIXES[:4] if getattr(c, attr) != getattr(default, attr)]
        return "-".join(parts)

    def strategy(self, c: DVACVariantConfig, chunk_size: int) -> dict[str, Any]:
        return {"kind": self.kind, **c.to_dict(), "n_max": chunk_size if c.n_max is None else c.n_max}

    def check(self, c: DVACVariantConfig, chunk_size: int) -> None:
        for what, value in (("N_max", c.n_max), ("n_min", c.n_min), ("hysteresis", c.hysteresis), ("smooth", c.smooth)):
            if value is not None and value > chunk_size:
                raise ValueError(f"method {self.name(c)!r} has {what}={value} > the policy's chunk size H={chunk_size}")

    def needs(self, c: DVACVariantConfig) -> Needs:
        return Needs()

    def build(self, c: DVACVariantConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return DVACVariant(policy, c, num_envs=context.num_envs, record=context.record)
