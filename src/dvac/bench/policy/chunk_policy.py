"""FlowChunkPolicy: the adapter that makes a FlowPolicy a ``dvac.ChunkPolicy`` for DVAC's executors.

It draws seeded noise, integrates the velocity field with :func:`dvac.sample` (t = 1 noise to
t = 0 data) and returns a :class:`dvac.ChunkOutput` with the chunk (unnormalized) and the denoising
variance (in the normalized action space).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

import dvac
from dvac._array import to_numpy
from dvac._validate import require_int
from dvac.bench.policy.network import FlowPolicy

__all__ = ["FlowChunkPolicy"]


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
        batch_block: int | None = None,
    ) -> None:
        """
        Args:
            model: the trained network (the EMA weights); put in eval mode here.
            num_steps: M Euler steps; None = ``model.config.num_steps``.
            tail: L, number of final clean estimates the variance is computed over, 2 <= L <= M.
            seed: seed of the noise generator.
            task_index: default task id for a multi-task model when a call gives none.
            return_estimates: also return the last L clean estimates (B, L, H, A), normalized.
            batch_block: run the network on blocks of exactly this many rows (the last block padded
                with zero rows that are then dropped), so that a row's numbers do not depend on the
                batch it came in: a forward pass's float32 rounding depends on its batch size (rows
                at B = 1..5 differ from the same rows at B = 8 by up to 4.8e-7 at the default model
                size), not on the other rows' values or a row's position within a block of a fixed
                size. None: one pass over the batch as given. A call with fewer rows may run on a
                smaller block, :attr:`compute_block`, where that gives the very same bits.
        """
        if not isinstance(model, FlowPolicy):
            raise ValueError(f"model must be a FlowPolicy, got {type(model).__name__}")
        num_steps = model.config.num_steps if num_steps is None else num_steps
        require_int("num_steps", num_steps, low=1)
        # A variance needs at least two estimates (dvac.sample enforces the same range).
        require_int("tail", tail, low=2)
        if tail > num_steps:
            raise ValueError(f"tail must be <= num_steps={num_steps}, got tail={tail!r}")
        require_int("seed", seed, low=0)
        if task_index is not None:
            require_int("task_index", task_index, low=0)
            if task_index >= model.config.num_tasks:
                raise ValueError(
                    f"task_index must be < num_tasks={model.config.num_tasks}, "
                    f"got task_index={task_index!r}"
                )
        self.model = model.eval()
        self.num_steps = int(num_steps)
        self.tail = int(tail)
        self.task_index = task_index
        self.return_estimates = bool(return_estimates)
        if batch_block is not None:
            require_int("batch_block", batch_block, low=1)
        self.batch_block = None if batch_block is None else int(batch_block)
        self._compute_block: tuple[int, int] | None = None  # (torch threads, rows) once probed
        self._generator = torch.Generator(device="cpu")
        self.reseed(seed)

    @property
    def compute_block(self) -> int | None:
        """Rows of the smallest pass that computes every row exactly as a ``batch_block`` pass does (None
        without ``batch_block``).

        A float32 pass's rounding depends on its number of rows only through the kernels the linear
        algebra library picks for that shape (their reduction order), not on the rows' values; so a
        pass of d rows (d dividing ``batch_block``) either gives every row the bits of the full block
        for all inputs or differs on random ones. Such a d (:func:`smallest_equivalent_block`) is found
        by a probe on random rows (seeded apart from the policy's generator, which it does not advance)
        the first time it is needed for these weights in this process, and again when the number of
        torch threads changes: 4 of 8 rows on the 2-core machine's CPU torch, where 1 to 3 rows differ.
        A call with at most ``batch_block - d`` rows left over then pays ceil(rows / d) passes of d rows
        instead of a padded pass of
        ``batch_block``.
        """
        if self.batch_block is None:
            return None
        threads = torch.get_num_threads()
        if self._compute_block is None or self._compute_block[0] != threads:
            key = (_weights_digest(self.model), self.num_steps, self.tail, self.return_estimates, self.batch_block,
                   threads)
            if key not in _PROBED:  # the same weights in the same process: every unit of a case
                _PROBED[key] = smallest_equivalent_block(self._probe, self.batch_block)
            self._compute_block = (threads, _PROBED[key])
        return self._compute_block[1]

    def _probe(self, rows: slice) -> dvac.ChunkOutput:
        """One unblocked pass over ``rows`` of a fixed random batch of ``batch_block`` rows (the probe of
        :attr:`compute_block`)."""
        config = self.model.config
        block = int(self.batch_block)
        rng = np.random.default_rng(0x5EED)
        stats = self.model.stats
        obs = (stats.obs_mean + stats.obs_std * rng.standard_normal((block, config.obs_dim))).astype(np.float32)
        prev = (stats.obs_mean + stats.obs_std * rng.standard_normal((block, config.obs_dim))).astype(np.float32)
        noise = rng.standard_normal((block, config.chunk_size, config.action_dim)).astype(np.float32)
        tasks = rng.integers(0, config.num_tasks, block)
        return self._single_pass(obs[rows], prev[rows] if config.use_prev_obs else None,
                                 tasks[rows] if config.num_tasks > 1 else None, noise[rows], None)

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
        num_samples: int | None = None,
    ) -> dvac.ChunkOutput:
        """One policy call.

        Args:
            obs: (B, O) raw observations, or a dict (see the class docstring).
            prev_obs: (B, O) observations one environment step earlier (use_prev_obs models).
            task_index: (B,) int task ids or one int for the whole batch (multi-task models).
            noise: (B, H, A) initial flow noise x_0 (t = 1); None draws it from the policy's own
                generator. Evaluation passes noise drawn per environment, so that an episode's
                outcome does not depend on which other environments share its batch. With S > 1
                samples, (B, S, H, A): sample j of row b starts from noise[b, j].
            num_samples: S independent chunks per observation, sampled in one batched pass
                (None: 1, or noise.shape[1] for 4-d noise). With S > 1 the output also holds
                ``samples`` (B, S, H, A) and ``sample_variances`` (B, S, H); actions, variance and
                estimates are sample 0's, and nfe = S * M.

        Returns:
            ``dvac.ChunkOutput`` with actions (B, H, A) float32 raw; variance (B, H) in the
            normalized action space, float64 holding exactly the float32 values (so a JSON trace
            replays bit for bit); estimates (B, L, H, A) float32 normalized, or None; nfe = M.
        """
        if isinstance(obs, Mapping):
            obs, prev_obs, task_index, noise = _unpack_observation_dict(obs, prev_obs, task_index, noise)
        config = self.model.config
        obs_array = np.asarray(obs, dtype=np.float32)
        if obs_array.ndim != 2 or obs_array.shape[1] != config.obs_dim:
            raise ValueError(f"obs must have shape (B, {config.obs_dim}), got {obs_array.shape}")
        batch = obs_array.shape[0]
        if self.batch_block is not None and (batch != self.batch_block or _num_samples(num_samples, noise) > 1):
            return self._in_blocks(obs_array, prev_obs, task_index, noise, num_samples)
        return self._single_pass(obs_array, prev_obs, task_index, noise, num_samples)

    def _single_pass(
        self, obs_array: np.ndarray, prev_obs: Any, task_index: Any, noise: Any, num_samples: int | None
    ) -> dvac.ChunkOutput:
        """:meth:`predict_chunk` as one network pass over the (B, O) float32 ``obs_array`` as given."""
        batch = obs_array.shape[0]
        obs_tensor, prev_tensor, task_tensor = self._conditioning(obs_array, prev_obs, task_index)
        with torch.inference_mode():
            obs_features = self.model.encode_observation(obs_tensor, prev_tensor, task_tensor)
            n_samples = _num_samples(num_samples, noise)
            noise_tensor = self._noise(noise, batch, n_samples)
            if n_samples > 1:
                obs_features = obs_features.repeat_interleave(n_samples, dim=0)
            flat = self._sample(noise_tensor, obs_features)
        return flat if n_samples == 1 else _as_samples(flat, batch, n_samples)

    def _conditioning(
        self, obs: np.ndarray, prev_obs: Any, task_index: Any
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """The network's inputs for (B, O) observations: observation (B, O), previous one (B, O) or None,
        task ids (B,) int64 or None; raises ValueError when the model needs an input the call lacks."""
        config = self.model.config
        obs_tensor = torch.from_numpy(np.ascontiguousarray(obs))
        prev_tensor = None
        if config.use_prev_obs:
            if prev_obs is None:
                raise ValueError(
                    "prev_obs is required: the policy was built with use_prev_obs=True"
                )
            prev_tensor = _as_float_tensor("prev_obs", prev_obs, obs.shape)
        task_tensor = None
        if config.num_tasks > 1:
            task_index = self.task_index if task_index is None else task_index
            if task_index is None:
                raise ValueError(
                    "task_index is required: the policy is multi-task "
                    f"(num_tasks={config.num_tasks}) and no default task_index was set"
                )
            task_array = np.broadcast_to(np.asarray(task_index, dtype=np.int64), (obs.shape[0],))
            task_tensor = torch.from_numpy(task_array.copy())
        return obs_tensor, prev_tensor, task_tensor

    def _noise(self, noise: Any, batch: int, n_samples: int) -> torch.Tensor:
        """The initial noise (B * S, H, A), row ``b * S + j`` = sample j of row b: the caller's (B, H, A) or
        (B, S, H, A) ``noise``, or, when it is None, drawn from the policy's generator."""
        config = self.model.config
        if noise is None:
            return torch.randn(
                (batch * n_samples, config.chunk_size, config.action_dim), generator=self._generator
            )
        shape = (batch, config.chunk_size, config.action_dim)
        if n_samples > 1 or np.ndim(noise) == 4:
            shape = (batch, n_samples, *shape[1:])
        return _as_float_tensor("noise", noise, shape).reshape(-1, *shape[-2:])

    def _sample(self, noise: torch.Tensor, obs_features: torch.Tensor) -> dvac.ChunkOutput:
        """One single-sample output per noise row (N, H, A), conditioned on the matching row of ``obs_features``."""

        def velocity_fn(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.model.velocity(x, t, obs_features)

        result = dvac.sample(velocity_fn, noise, self.num_steps, tail=self.tail)
        actions = self.model.unnormalize_actions(torch.as_tensor(result.actions))
        variance = np.asarray(to_numpy(result.variance), dtype=np.float64)
        estimates = (
            np.asarray(to_numpy(result.estimates), dtype=np.float32)
            if self.return_estimates
            else None
        )
        actions = actions.numpy().astype(np.float32, copy=False)
        return dvac.ChunkOutput(actions=actions, variance=variance, estimates=estimates, nfe=int(result.nfe))

    def _in_blocks(
        self, obs: np.ndarray, prev_obs: Any, task_index: Any, noise: Any, num_samples: int | None
    ) -> dvac.ChunkOutput:
        """:meth:`predict_chunk` over blocks of ``batch_block`` rows (the last one zero-padded), reassembled.

        Rows left over after the full blocks run on passes of :attr:`compute_block` rows (the last one
        zero-padded) when fewer of them than a full block hold them, else on one padded full block: the
        same bits either way. The noise a call without ``noise`` would draw from the generator is drawn
        first, for the real rows only, so the generator advances exactly as in an unblocked call.
        """
        block, batch = int(self.batch_block), obs.shape[0]
        config = self.model.config
        if noise is None:
            n_samples = _num_samples(num_samples, None)
            drawn = torch.randn(
                (batch * n_samples, config.chunk_size, config.action_dim), generator=self._generator
            ).numpy()
            noise = drawn.reshape(batch, n_samples, *drawn.shape[1:]) if n_samples > 1 else drawn
        if task_index is not None:
            task_index = np.broadcast_to(np.asarray(task_index, dtype=np.int64), (batch,))
        elif config.num_tasks > 1 and self.task_index is not None:
            task_index = np.full(batch, self.task_index, dtype=np.int64)
        n_samples = _num_samples(num_samples, noise)
        if n_samples > 1:
            # Every (row, sample) pair is a row of its own in the blocks, so sample s is computed exactly as
            # a single-sample query from the same noise (bit for bit, whatever S and the batch are).
            flat = self.predict_chunk(
                np.repeat(obs, n_samples, axis=0),
                prev_obs=None if prev_obs is None else np.repeat(np.asarray(prev_obs), n_samples, axis=0),
                task_index=None if task_index is None else np.repeat(task_index, n_samples),
                noise=np.asarray(noise).reshape(batch * n_samples, *np.shape(noise)[2:]),
            )
            return _as_samples(flat, batch, n_samples)
        parts = []
        for start, size in _pass_layout(batch, block, int(self.compute_block or block)):
            rows = slice(start, min(start + size, batch))
            def pad(value: Any, rows: slice = rows, size: int = size) -> Any:
                return None if value is None else _pad_rows(np.asarray(value)[rows], size)
            out = self._single_pass(pad(obs), pad(prev_obs), pad(task_index), pad(noise), num_samples)
            parts.append((rows.stop - rows.start, size, out))
        return _concatenate_outputs(parts)


def _unpack_observation_dict(
    obs: Mapping[str, Any], prev_obs: Any, task_index: Any, noise: Any
) -> tuple[Any, Any, Any, Any]:
    """``(observation, prev_obs, task_index, noise)`` from a dict observation; given arguments take precedence."""
    if "observation" not in obs:
        raise ValueError(f"obs dict must have an 'observation' key, got {sorted(obs)}")
    prev_obs = obs.get("prev_observation") if prev_obs is None else prev_obs
    noise = obs.get("noise") if noise is None else noise
    task_index = obs.get("task_index") if task_index is None else task_index
    return obs["observation"], prev_obs, task_index, noise


def _num_samples(num_samples: int | None, noise: Any) -> int:
    """S from the num_samples argument and the noise's shape ((B, H, A): 1, (B, S, H, A): S); they must agree."""
    from_noise = None if noise is None or np.ndim(noise) != 4 else int(np.shape(noise)[1])
    if num_samples is None:
        return from_noise or 1
    require_int("num_samples", num_samples, low=1)
    if (from_noise is not None and from_noise != num_samples) or (noise is not None and np.ndim(noise) == 3 and num_samples > 1):
        raise ValueError(f"num_samples={num_samples} does not match noise of shape {tuple(np.shape(noise))}")
    return int(num_samples)


def _as_samples(flat: dvac.ChunkOutput, batch: int, n_samples: int) -> dvac.ChunkOutput:
    """The S-sample output of ``batch`` rows from a single-sample output over their ``batch * S`` pairs."""
    samples = flat.actions.reshape(batch, n_samples, *flat.actions.shape[1:])
    sample_variances = flat.variance.reshape(batch, n_samples, -1)
    estimates = flat.estimates
    if estimates is not None:
        estimates = estimates.reshape(batch, n_samples, *estimates.shape[1:])[:, 0]
    return dvac.ChunkOutput(actions=samples[:, 0], variance=sample_variances[:, 0], estimates=estimates,
                            nfe=int(flat.nfe) * n_samples, samples=samples, sample_variances=sample_variances)


def _pad_rows(array: np.ndarray, rows: int) -> np.ndarray:
    """``array`` with zero rows appended up to ``rows`` rows (first axis)."""
    if array.shape[0] == rows:
        return array
    padding = np.zeros((rows - array.shape[0], *array.shape[1:]), dtype=array.dtype)
    return np.concatenate([array, padding])


def _concatenate_outputs(parts: list[tuple[int, int, dvac.ChunkOutput]]) -> dvac.ChunkOutput:
    """One ChunkOutput from per-pass outputs ``(n, rows of the pass, output)``: the first ``n`` rows of every
    per-row field of each pass."""
    first_size, first = parts[0][1], parts[0][2]
    fields = {}
    for field in dataclasses.fields(first):
        value = getattr(first, field.name)
        if isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == first_size:
            fields[field.name] = np.concatenate([getattr(out, field.name)[:n] for n, _, out in parts])
        else:
            fields[field.name] = value
    return dataclasses.replace(first, **fields)


def _pass_layout(batch: int, block: int, small: int) -> list[tuple[int, int]]:
    """``(first row, rows of the pass)`` covering ``batch`` rows: full passes of ``block`` rows, then the
    rest on ceil(rest / small) passes of ``small`` rows when those hold fewer rows than one ``block``
    pass, else on one (padded) ``block`` pass. A call of 0 rows gets one padded pass (its empty output)."""
    layout = [(start, block) for start in range(0, batch - batch % block, block)]
    start, rest = batch - batch % block, batch % block
    if rest or not batch:
        passes = -(-rest // small)
        if passes * small < block:
            layout += [(start + i * small, small) for i in range(max(passes, 1))]
        else:
            layout.append((start, block))
    return layout


_PROBED: dict[tuple[Any, ...], int] = {}
"""compute_block per (weights digest, M, L, estimates, batch_block, torch threads), probed once per process."""


def _weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 of a model's parameters and buffers (names, dtypes, shapes, bytes)."""
    import hashlib

    digest = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        array = tensor.detach().cpu().contiguous().numpy()
        digest.update(f"{name}:{array.dtype}:{array.shape};".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def smallest_equivalent_block(run: Any, block: int) -> int:
    """A d dividing ``block`` whose passes over ``block`` rows, d rows at a time, reproduce one pass over all
    of them bit for bit: the divisors are tried from the largest down and the search stops at the first
    that differs (``block`` itself when the largest already differs).

    ``run(rows: slice) -> ChunkOutput`` computes one pass over those rows of a fixed batch of ``block`` rows.
    Every array field (actions, variance, estimates, samples) must be equal, bitwise, NaN for NaN.
    """
    reference = run(slice(0, block))
    best = block
    for d in sorted((d for d in range(1, block) if block % d == 0), reverse=True):
        parts = [(d, d, run(slice(start, start + d))) for start in range(0, block, d)]
        if not _bitwise_equal(_concatenate_outputs(parts), reference):
            break
        best = d
    return best


def _bitwise_equal(a: dvac.ChunkOutput, b: dvac.ChunkOutput) -> bool:
    """Whether every field of two outputs holds the same values (arrays: same dtype, shape and bytes)."""
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif x != y:
            return False
    return True
