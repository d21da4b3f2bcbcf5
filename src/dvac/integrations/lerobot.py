"""LeRobot: reading the denoising trajectory of ``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy``, ``DiffusionPolicy``.

Checked against LeRobot 0.6.1 (``make test-lerobot``: tiny randomly initialised real models, offline).
This module is the capture side (no framework import until used); the policy wrapper that LeRobot's
``rollout`` / ``eval_policy`` run, ``DVACLeRobotPolicy``, is in :mod:`dvac.integrations.lerobot_policy`.

How LeRobot samples (``lerobot.policies.common.flow_matching.euler_integrate``): noise
(B, H, max_action_dim) at t = 1, then for step = 0..M-1, ``time = 1 + step * dt`` with dt = -1/M,
``v_t = self.denoise_step(..., x_t=x_t, timestep=time_tensor)`` and ``x_t = x_t + dt * v_t``; the policy
slices the real action dimensions ``config.output_features["action"].shape[0]`` off the padded
``max_action_dim`` and returns the chunk in the model's NORMALIZED action space (the postprocessor
unnormalizes it). TIME CONVENTION: t = 1 is noise, t = 0 is data ("noise_at_1"): z = x_t - t * v_t.

:class:`LeRobotFlowCapture` wraps ``policy.model.denoise_step`` on the instance (the class is untouched;
the model looks the method up on ``self`` at every step, so the wrapper sees each (x_t, t, v_t)). It binds
the call to the method's signature, so keyword (``x_t=``, ``timestep=``) and positional callers both work,
and computes the estimate at once, so a caller that later changes its time tensor in place (openpi's
torch port does ``time += dt``; checked on a structural replica only) cannot corrupt what was recorded.

RTC (real-time chunking, ``config.rtc_config.enabled``): ``euler_integrate`` then gets each step's velocity
from ``policy.model.rtc_processor.denoise_step(x_t=..., time=..., original_denoise_step_partial=...)``,
which calls the original ``denoise_step`` (the UNGUIDED velocity) and subtracts its guidance correction
(pulling the first ``inference_delay`` actions toward ``prev_chunk_left_over``). DVAC measures the GUIDED
estimates by default (``rtc_estimates="guided"``: the hook is on the RTC processor's ``denoise_step``):
they are the trajectory the returned chunk comes from (the last guided estimate IS the chunk, so the
convention check holds), whereas the unguided ones describe a chunk that is never executed.
``rtc_estimates="unguided"`` hooks the model's ``denoise_step`` instead (the last estimate then differs
from the chunk once guidance acts: the convention check is skipped). Without ``prev_chunk_left_over`` RTC
returns the model's own velocity, so both are the same. The guided choice is checked against independent
recorders of both on a tiny real SmolVLA with ``RTCConfig(enabled=True)`` (``make test-lerobot``).

torch.compile (``config.compile_model=True`` compiles ``model.sample_actions``): the recording is wrapped in
``torch.compiler.disable``, so it is safe, at the price of one graph break per denoising step.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

from .. import ChunkOutput
from ..maths import check_convention as _check_convention_name
from ._trace import Capture, EstimateTrace
from .diffusion import SchedulerCapture

__all__ = [
    "LeRobotFlowCapture",
    "LeRobotDiffusionCapture",
    "LeRobotChunkPolicy",
    "real_action_dim",
    "rtc_enabled",
    "ALOHA_HINT",
]

ALOHA_HINT = (
    "config.adapt_to_pi_aloha=True re-encodes the chunk after sampling (aloha joint flips and gripper "
    "transform), so the last clean estimate cannot equal the returned chunk whatever the time convention "
    "(the convention is not the cause); pass check_convention=False (the variance stays that of the "
    "sampler's own estimates, before the aloha encoding)"
)

ACTION = "action"
OBS_PREFIX = "observation."


def real_action_dim(config: Any) -> int:
    """The real action width ``config.output_features["action"].shape[0]`` (before padding to max_action_dim)."""
    features = getattr(config, "output_features", None)
    try:
        shape = features[ACTION].shape
        width = int(shape[0])
    except (TypeError, KeyError, IndexError, AttributeError) as error:
        raise ValueError(
            f"expected policy.config.output_features['action'].shape (the real action width), got "
            f"output_features={features!r}"
        ) from error
    if width < 1:
        raise ValueError(f"policy.config.output_features['action'].shape[0] must be >= 1, got {width}")
    return width


def rtc_enabled(policy: Any) -> bool:
    """Whether the flow policy samples with RTC guidance (``config.rtc_config.enabled`` and an RTC processor)."""
    config = getattr(policy, "config", None)
    rtc_config = getattr(config, "rtc_config", None)
    model = _flow_model(policy)
    return bool(getattr(rtc_config, "enabled", False)) and getattr(model, "rtc_processor", None) is not None


def _describe(obj: Any, attrs: tuple[str, ...]) -> str:
    found = [a for a in attrs if hasattr(obj, a)]
    return f"{type(obj).__name__} with attributes {found}" if found else f"{type(obj).__name__} without any of {list(attrs)}"


def _flow_model(policy: Any) -> Any | None:
    """policy.model if it samples through denoise_step (pi0/pi05/SmolVLA), the policy itself if it does, else None."""
    model = getattr(policy, "model", None)
    if model is not None and callable(getattr(model, "denoise_step", None)):
        return model
    if callable(getattr(policy, "denoise_step", None)):
        return policy
    return None


def _diffusion_scheduler(policy: Any) -> Any | None:
    diffusion = getattr(policy, "diffusion", None)
    scheduler = getattr(diffusion, "noise_scheduler", None)
    return scheduler if callable(getattr(scheduler, "step", None)) else None


def _no_sampler_error(policy: Any) -> ValueError:
    model = getattr(policy, "model", None)
    found = _describe(policy, ("model", "diffusion", "predict_action_chunk"))
    if model is not None:
        found += f"; policy.model is {_describe(model, ('denoise_step', 'sample_actions'))}"
    return ValueError(
        "expected a LeRobot policy with a recognizable sampler: a flow-matching policy whose "
        "policy.model.denoise_step(..., x_t=..., timestep=...) is called at every Euler step (PI0Policy, "
        "PI05Policy, SmolVLAPolicy), or a DiffusionPolicy with policy.diffusion.noise_scheduler.step; "
        f"got {found}"
    )


def _compiler_disable(fn: Any) -> Any:
    """torch.compiler.disable(fn): dynamo graph-breaks around the recording instead of tracing it."""
    import torch

    disable = getattr(getattr(torch, "compiler", None), "disable", None)
    return disable(fn) if disable is not None else fn


class LeRobotFlowCapture(Capture):
    """Record (x_t, t, v_t) at every Euler step of a LeRobot flow policy while active.

    Example::

        capture = LeRobotFlowCapture(policy, tail=5)
        with capture:
            chunk = policy.predict_action_chunk(batch)       # (B, H, A), normalized space
        out = capture.chunk_output(chunk)                    # ChunkOutput(actions, variance (B, H), nfe=M)
    """

    def __init__(
        self,
        policy: Any,
        *,
        tail: int = 5,
        convention: str = "noise_at_1",
        action_dim: int | None = None,
        check_convention: bool = True,
        x_name: str = "x_t",
        t_name: str = "timestep",
        rtc_estimates: str = "guided",
    ) -> None:
        """
        Args:
            policy: a LeRobot flow policy (``policy.model.denoise_step``) or its model (``.denoise_step``).
            tail: L >= 2, the number of final clean estimates kept.
            convention: "noise_at_1" for every LeRobot/openpi flow policy; "noise_at_0" (FLIPPED) only for a
                model that integrates from t = 0 noise.
            action_dim: real action width; default ``policy.config.output_features["action"].shape[0]``
                (the padded dimensions up to ``max_action_dim`` are dropped before the variance).
            check_convention: after sampling, check that the last estimate is the returned chunk (warns).
            x_name, t_name: the parameter names of the sample and the time in ``denoise_step``.
            rtc_estimates: with RTC enabled (``config.rtc_config.enabled``), "guided" records the RTC
                processor's guided velocities (the trajectory of the returned chunk), "unguided" the model's
                own (see the module docstring). Ignored without RTC.
        """
        model = _flow_model(policy)
        if model is None:
            raise _no_sampler_error(policy)
        if rtc_estimates not in ("guided", "unguided"):
            raise ValueError(f"rtc_estimates must be 'guided' or 'unguided', got rtc_estimates={rtc_estimates!r}")
        self.model = model
        config = getattr(policy, "config", None) or getattr(model, "config", None)
        self.rtc_estimates = rtc_estimates
        if action_dim is None and config is not None and getattr(config, "output_features", None) is not None:
            action_dim = real_action_dim(config)
        max_dim = getattr(config, "max_action_dim", None)
        if action_dim is not None and isinstance(max_dim, int) and action_dim > max_dim:
            raise ValueError(
                f"action-dimension mismatch: the real action width {action_dim} exceeds "
                f"config.max_action_dim={max_dim} that the model denoises"
            )
        self.policy = policy
        signature = inspect.signature(model.denoise_step)
        missing = [n for n in (x_name, t_name) if n not in signature.parameters]
        if missing:
            raise ValueError(
                f"expected denoise_step to take parameters {x_name!r} and {t_name!r}; "
                f"{type(model).__name__}.denoise_step{signature} lacks {missing} (pass x_name= / t_name=)"
            )
        self.signature = signature
        self.x_name, self.t_name = x_name, t_name
        self._check_convention = bool(check_convention)
        if getattr(config, "adapt_to_pi_aloha", False):
            self.fix_hint = ALOHA_HINT
        self.trace = EstimateTrace(
            tail, convention=_check_convention_name(convention), action_dim=action_dim,
            source=f"LeRobot {type(policy).__name__}",
        )
        self._record = _compiler_disable(self._record_step)

    @property
    def check_convention(self) -> bool:  # type: ignore[override]
        """The check asked for, except for unguided estimates under RTC (the last one is not the chunk)."""
        return self._check_convention and not (rtc_enabled(self.policy) and self.rtc_estimates == "unguided")

    def _hook(self) -> tuple[Any, inspect.Signature, str, str]:
        """(object, its denoise_step signature, x name, t name) to hook now: RTC may be enabled after construction."""
        if rtc_enabled(self.policy) and self.rtc_estimates == "guided":
            # RTCProcessor.denoise_step(x_t, prev_chunk_left_over, inference_delay, time, ...) -> guided v
            processor = self.model.rtc_processor
            return processor, inspect.signature(processor.denoise_step), "x_t", "time"
        return self.model, self.signature, self.x_name, self.t_name

    def _record_step(self, x: Any, t: Any, v: Any) -> None:
        detach = (lambda a: a.detach()) if hasattr(x, "detach") else (lambda a: a)
        t = detach(t) if hasattr(t, "detach") else t
        self.trace.record_velocity(detach(x), t, detach(v))

    def _install(self) -> None:
        model, signature, x_name, t_name = self._hook()
        self.target = model
        self._had_own = "denoise_step" in vars(model)
        original = model.denoise_step
        self._previous = original
        record = self._record

        def denoise_step(*args: Any, **kwargs: Any) -> Any:
            velocity = original(*args, **kwargs)
            arguments = signature.bind_partial(*args, **kwargs).arguments
            record(arguments[x_name], arguments[t_name], velocity)
            return velocity

        model.denoise_step = denoise_step

    def _remove(self) -> None:
        if self._had_own:
            self.target.denoise_step = self._previous
        else:
            del self.target.denoise_step


class LeRobotDiffusionCapture(SchedulerCapture):
    """Record x0-hat at every ``policy.diffusion.noise_scheduler.step`` of a LeRobot ``DiffusionPolicy``.

    ``DiffusionModel.generate_actions`` denoises a horizon of ``config.horizon`` steps and returns
    ``[n_obs_steps - 1 : n_obs_steps - 1 + n_action_steps]``; the capture keeps that same window, so the
    variance is over the chunk the policy returns (raise ``n_action_steps`` up to
    ``horizon - n_obs_steps + 1`` to give DVAC the whole executable tail).
    """

    def __init__(self, policy: Any, *, tail: int = 5, check_convention: bool = True) -> None:
        scheduler = _diffusion_scheduler(policy)
        if scheduler is None:
            raise _no_sampler_error(policy)
        config = policy.config
        start = int(config.n_obs_steps) - 1
        super().__init__(
            scheduler, tail=tail, action_dim=real_action_dim(config),
            horizon_slice=slice(start, start + int(config.n_action_steps)), check_convention=check_convention,
            source=f"LeRobot {type(policy).__name__}",
        )


class LeRobotChunkPolicy:
    """A LeRobot policy as a :class:`dvac.ChunkPolicy`: ``predict_action_chunk`` under a capture.

    ``predict_chunk(batch)`` returns ChunkOutput(actions (b, H, A) torch, normalized space; variance (b, H)).
    Entries of the batch that are not per-environment (set in :attr:`static`) are merged into every call.
    """

    def __init__(self, policy: Any, *, tail: int = 5, convention: str = "noise_at_1",
                 check_convention: bool = True, rtc_estimates: str = "guided") -> None:
        if not callable(getattr(policy, "predict_action_chunk", None)):
            raise ValueError(
                f"expected a LeRobot policy with predict_action_chunk(batch); got {_describe(policy, ('predict_action_chunk', 'select_action'))}"
            )
        config = getattr(policy, "config", None)
        if config is None:
            raise ValueError(f"expected a LeRobot policy with a .config, got {type(policy).__name__} without one")
        self.policy = policy
        self.action_dim = real_action_dim(config)
        if _flow_model(policy) is not None:
            self.kind = "flow"
            if int(getattr(config, "n_obs_steps", 1)) != 1:
                raise ValueError(f"flow policies with n_obs_steps > 1 are not supported, got n_obs_steps={config.n_obs_steps}")
            if getattr(config, "adapt_to_pi_aloha", False):
                check_convention = False  # see ALOHA_HINT: the chunk is re-encoded after sampling
            self.capture: Capture = LeRobotFlowCapture(policy, tail=tail, convention=convention,
                                                       check_convention=check_convention,
                                                       rtc_estimates=rtc_estimates)
            self.chunk_size = int(config.chunk_size)
        elif _diffusion_scheduler(policy) is not None:
            self.kind = "diffusion"
            self.capture = LeRobotDiffusionCapture(policy, tail=tail, check_convention=check_convention)
            self.chunk_size = int(config.n_action_steps)
        else:
            raise _no_sampler_error(policy)
        self.n_obs_steps = int(getattr(config, "n_obs_steps", 1))
        self.static: dict[str, Any] = {}
        self.last_device: Any = None
        self.last_dtype: Any = None

    def predict_chunk(self, obs: Mapping[str, Any], **kwargs: Any) -> ChunkOutput:
        """One captured chunk; ``kwargs`` (RTC's ``inference_delay``, ``prev_chunk_left_over``) go to the policy."""
        import torch

        batch = {**obs, **self.static}
        with self.capture:
            actions = self.policy.predict_action_chunk(batch, **kwargs)
        if not isinstance(actions, torch.Tensor) or actions.ndim != 3:
            raise ValueError(f"predict_action_chunk must return a (b, H, A) tensor, got {type(actions).__name__} "
                             f"{getattr(actions, 'shape', '')}")
        if actions.shape[-1] != self.action_dim:
            raise ValueError(
                f"action-dimension mismatch: predict_action_chunk returned A={actions.shape[-1]} but "
                f"config.output_features['action'] says {self.action_dim}"
            )
        self.last_device, self.last_dtype = actions.device, actions.dtype
        output = self.capture.chunk_output(actions)
        if actions.dtype in (torch.bfloat16, torch.float16):
            output = ChunkOutput(actions=actions.float(), variance=output.variance, nfe=output.nfe)
        return output
