"""LeRobot: ``DVACLeRobotPolicy``, a policy that LeRobot's own ``rollout()`` / ``eval_policy()`` run unchanged.

It wraps a ``PI0Policy`` / ``PI05Policy`` / ``SmolVLAPolicy`` / ``DiffusionPolicy`` and replaces the fixed
``n_action_steps`` queue of ``select_action`` by per-environment DVAC N_exec through
:class:`dvac.DVACExecutor` (per-environment queues and windows, sub-batch replanning of only the
environments whose queue ran out). The sampler capture lives in :mod:`dvac.integrations.lerobot`.

What LeRobot 0.6.1 asks of a policy, and how this class meets it: ``lerobot_eval.rollout`` asserts
``isinstance(policy, nn.Module)`` and ``eval_policy`` ``isinstance(policy, PreTrainedPolicy)``. The class
is therefore a subclass of LeRobot's ``PreTrainedPolicy`` where lerobot is importable (of
``torch.nn.Module`` elsewhere, e.g. for the structural replicas of the project's own tests); the wrapped
policy is its sub-module, so ``.to()``, ``.eval()``, ``.training`` and ``.parameters()`` act on it, and any
other attribute (``config``, ...) is forwarded to it. Importing this module imports torch (and lerobot
when installed).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from .. import DVAC, ChunkOutput, DVACConfig, DVACExecutor
from .._validate import check_env_ids
from ..execution.base import batch_size
from .lerobot import ACTION, OBS_PREFIX, LeRobotChunkPolicy

__all__ = ["DVACLeRobotPolicy", "LEROBOT_BASE", "DVACConfigFields", "DVACPolicyMixin", "TRANSITION_KEYS"]


def _base() -> type:
    try:
        from lerobot.policies.pretrained import PreTrainedPolicy
    except ImportError:  # lerobot absent: the wrapper still runs LeRobot-shaped policies
        return torch.nn.Module
    return PreTrainedPolicy


LEROBOT_BASE = _base()
"""``lerobot.policies.pretrained.PreTrainedPolicy`` where lerobot is importable, else ``torch.nn.Module``."""


def _config_class() -> Any:
    try:
        from lerobot.configs import PreTrainedConfig
    except ImportError:
        return object
    return PreTrainedConfig


class _ObservationHistory:
    """Per-environment stacks of the last ``n_obs_steps`` observations, (B, n_obs_steps, ...) per key.

    LeRobot's ``DiffusionPolicy`` keeps one such history for the whole batch inside ``select_action``;
    this one is per environment, so one environment can reset (its history refills with its first
    observation, as LeRobot's ``populate_queues`` does) while the others keep theirs.
    """

    def __init__(self, num_envs: int, n_obs_steps: int) -> None:
        self.num_envs = num_envs
        self.n_obs_steps = n_obs_steps
        self.stacks: dict[str, Any] = {}
        self.fresh = np.ones(num_envs, dtype=bool)

    def reset(self, rows: np.ndarray) -> None:
        self.fresh[rows] = True
        if len(rows) == self.num_envs:
            self.stacks.clear()  # (re)allocated at the next update, under that call's grad/inference mode

    def update(self, obs: Mapping[str, Any], rows: np.ndarray) -> dict[str, Any]:
        """Push obs (b, ...) of environments ``rows`` and return their stacks (b, n_obs_steps, ...)."""
        out = {}
        for key, value in obs.items():
            if key not in self.stacks:
                self.stacks[key] = value.new_zeros((self.num_envs, self.n_obs_steps, *value.shape[1:]))
            stack = self.stacks[key]
            index = torch.as_tensor(rows, device=stack.device)
            shifted = torch.cat([stack[index, 1:], value[:, None]], dim=1)
            refill = value[:, None].expand(-1, self.n_obs_steps, *value.shape[1:])
            fresh = torch.as_tensor(self.fresh[rows], device=stack.device).reshape(-1, *([1] * (stack.ndim - 1)))
            stack[index] = torch.where(fresh, refill, shifted)
            out[key] = stack[index]
        self.fresh[rows] = False
        return out


def _is_shared(value: Any) -> bool:
    """A value every environment shares: a string, a number, None, a 0-d array."""
    if isinstance(value, str | bytes | int | float | bool) or value is None:
        return True
    return hasattr(value, "shape") and len(value.shape) == 0


TRANSITION_KEYS = ("info", "next.reward", "next.done", "next.truncated")
"""Keys ``lerobot.processor.converters.transition_to_batch`` adds to every processed batch (with ``action``):
transition fields, not observations; the policy reads none of them."""


def split_batch(batch: Mapping[str, Any], b: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Per-environment entries and shared ones of a LeRobot batch of ``b`` environments.

    Per environment: tensors / arrays whose leading dimension is ``b``, lists / tuples of ``b`` items
    (LeRobot's ``task`` list), dicts of such. Shared (merged into every sub-batch call): a single string
    (one task for all), a number, None, a 0-d tensor, an empty dict, and the transition fields that every
    ``PolicyProcessorPipeline`` output carries (``info``, ``next.*``, see :data:`TRANSITION_KEYS`).
    Anything else is refused: a tensor with another leading dimension would be mixed up between
    environments when only some of them replan.

    Raises:
        ValueError: naming the key, for an entry that is neither.
    """
    per_env, shared = {}, {}
    for key, value in batch.items():
        if key in TRANSITION_KEYS or key.startswith("next.") or _is_shared(value) or \
                (isinstance(value, Mapping) and not value):
            shared[key] = value
            continue
        if hasattr(value, "shape"):
            rows = int(value.shape[0])
        elif isinstance(value, list | tuple):
            rows = len(value)
        elif isinstance(value, Mapping):
            rows = batch_size(value)
        else:
            raise ValueError(f"batch[{key!r}] is a {type(value).__name__}: expected a batch-first tensor, a list of "
                             f"one item per environment, or a single shared value (a string, a number)")
        if rows != b:
            what = "every observation.* entry must have one row per environment" if key.startswith(OBS_PREFIX) else \
                "per-environment entries need one row per environment; a shared entry must be a single value"
            raise ValueError(f"batch[{key!r}] has leading dimension {rows} but the batch has B={b} environments: "
                             f"{what} (a mismatch would silently mix environments when only some of them replan)")
        per_env[key] = value
    return per_env, shared


def _batch_rows(batch: Mapping[str, Any]) -> int:
    """B: the leading dimension every observation.* tensor shares (else that of the first tensor).

    Raises:
        ValueError: naming each key's rows when the observation.* tensors disagree.
    """
    rows = {key: int(value.shape[0]) for key, value in batch.items()
            if key.startswith(OBS_PREFIX) and hasattr(value, "shape") and len(value.shape) >= 1}
    if len(set(rows.values())) > 1:
        raise ValueError(f"the observation.* entries of the batch disagree on the number of environments B: "
                         f"{rows}; every observation.* entry must have one row per environment (a mismatch "
                         f"would silently mix environments when only some of them replan)")
    if rows:
        return next(iter(rows.values()))
    for value in batch.values():
        if hasattr(value, "shape") and len(value.shape) >= 1:
            return int(value.shape[0])
    raise ValueError(f"batch must hold at least one batch-first tensor, got keys {sorted(batch)}")


class DVACLeRobotPolicy(LEROBOT_BASE):  # type: ignore[misc, valid-type]
    """A LeRobot policy whose ``select_action`` executes DVAC's N_exec per environment instead of n_action_steps.

    LeRobot's evaluation runs it unchanged::

        policy = DVACLeRobotPolicy(PI0Policy.from_pretrained(path), rule=dvac.DVAC(alpha=2.0, tail=5))
        lerobot_eval.rollout(env, policy, env_pre, env_post, preprocessor, postprocessor)   # or eval_policy

    ``select_action(batch)`` returns (B, A) in the policy's normalized space (run the postprocessor, as
    for the wrapped policy). The first call fixes B (after a full ``reset()`` the next batch may have
    another size). When some queues run out, ``predict_action_chunk`` runs on the sub-batch of exactly
    those environments. ``reset()`` clears every queue and window (and the wrapped policy's own
    queues); ``reset(env_ids)`` only those environments'. With ``recorder=`` every call is recorded.
    """

    name = "dvac"
    config_class = _config_class()

    def __init__(
        self,
        policy: Any,
        rule: DVAC | DVACConfig | None = None,
        *,
        convention: str = "noise_at_1",
        check_convention: bool = True,
        record: bool = False,
        recorder: Any = None,
        rtc_estimates: str = "guided",
    ) -> None:
        """
        Args:
            policy: a LeRobot ``PI0Policy`` / ``PI05Policy`` / ``SmolVLAPolicy`` / ``DiffusionPolicy``.
            rule: the DVAC rule (paper defaults when None). ``n_max`` defaults to the chunk size H; pass
                ``dvac.DVAC(n_max=policy.config.n_action_steps)`` to never run past LeRobot's horizon.
            convention: the flow's time convention ("noise_at_1" for every LeRobot flow policy).
            check_convention: warn when the last clean estimate is not the returned chunk.
            record: keep a :class:`dvac.DecisionRecord` per decision in :attr:`records`.
            recorder: a :class:`dvac.recording.TraceRecorder` to write every call to a trace directory.
            rtc_estimates: under RTC, measure the "guided" estimates (default) or the "unguided" ones.
        """
        torch.nn.Module.__init__(self)  # PreTrainedPolicy.__init__ only checks and stores the config
        if rule is None:
            rule = DVACConfig()
        if not isinstance(rule, DVAC | DVACConfig):
            raise ValueError(f"rule must be a dvac.DVAC, a dvac.DVACConfig or None, got {type(rule).__name__}")
        self.chunk_policy = LeRobotChunkPolicy(policy, tail=rule.tail, convention=convention,
                                               check_convention=check_convention, rtc_estimates=rtc_estimates)
        self.policy = policy  # a sub-module when it is an nn.Module
        if isinstance(policy, torch.nn.Module):
            self.training = policy.training  # an eval-mode policy gives an eval-mode wrapper (train() recurses)
        self.config = policy.config
        self._rule_spec = rule
        self.record = record
        self.recorder = recorder
        self.executor: DVACExecutor | None = None
        self._history: _ObservationHistory | None = None
        self._past_records: list = []  # decisions of executors replaced after a full reset()
        self._resized_ok = False
        self.chunk_rule: DVAC | None = None
        self.last_n_exec: np.ndarray | None = None
        self.last_variance: Any = None
        if hasattr(policy, "reset"):
            policy.reset()  # its own queues stay empty: DiffusionPolicy then reads our stacked batch as is

    # ------------------------------------------------------------------------------------------ LeRobot API
    def select_action(self, batch: Mapping[str, Any], env_ids: Any = None, **kwargs: Any) -> torch.Tensor:
        """One action per environment: batch (dict of (b, ...) tensors) -> (b, A) tensor.

        Args:
            batch: LeRobot's observation batch (after the preprocessor), batch first.
            env_ids: the environments in the batch (default: all B); others stay paused.
        """
        if kwargs:
            raise ValueError(f"DVACLeRobotPolicy.select_action takes no sampling arguments (RTC, noise), got "
                             f"{sorted(kwargs)}: each environment replans on its own sub-batch")
        if not isinstance(batch, Mapping):
            raise ValueError(f"batch must be a dict of batch-first tensors, got {type(batch).__name__}")
        batch = {k: v for k, v in batch.items() if k != ACTION}
        b = _batch_rows(batch)
        if self.executor is not None and self._resized_ok and env_ids is None and b != self.executor.num_envs:
            self._past_records += self.executor.records  # a full reset() may start a batch of another size
            self.executor = None
        self._resized_ok = False
        if self.executor is None:
            if env_ids is not None:
                raise ValueError("the first select_action must include every environment (env_ids=None)")
            self._build(b)
        rows = check_env_ids(env_ids, self.executor.num_envs)
        if b != len(rows):
            raise ValueError(f"batch has {b} rows but {len(rows)} environments are stepping "
                             f"(num_envs={self.executor.num_envs}); pass env_ids for a subset")
        per_env, static = split_batch(batch, b)
        if self._history is not None:
            stacked = self._history.update({k: v for k, v in per_env.items() if k.startswith(OBS_PREFIX)
                                            and isinstance(v, torch.Tensor)}, rows)
            per_env = {**per_env, **stacked}
        self.chunk_policy.static = static
        actions = self.executor.act(per_env) if env_ids is None else self.executor.act(per_env, env_ids=rows)
        return torch.as_tensor(actions, device=self.chunk_policy.last_device, dtype=self.chunk_policy.last_dtype)

    def reset(self, env_ids: Any = None) -> None:
        """New episode(s): clear the action queues and DVAC windows of ``env_ids`` (default: all)."""
        if env_ids is None:
            self._resized_ok = True  # the next rollout may hand over a batch of another size
            if hasattr(self.policy, "reset"):
                self.policy.reset()
            if self.chunk_rule is not None:
                self.chunk_rule.reset()
        if self.executor is None:
            return
        rows = check_env_ids(env_ids, self.executor.num_envs)
        self.executor.reset(rows)
        if self._history is not None:
            self._history.reset(rows)

    def predict_action_chunk(self, batch: Mapping[str, Any], **kwargs: Any) -> torch.Tensor:
        """DVAC's trusted prefix of one chunk: batch (dict of (B, ...)) -> (B, N, A), N = min of the rows' N_exec.

        What LeRobot's RTC loop (``lerobot-rollout`` with RTC) and its async policy server call. The actions
        are the wrapped policy's own chunk, cut after the first N of them (normalized space; the
        postprocessor applies as for the full chunk); each row's own N_exec is in :attr:`last_n_exec`
        ((B,) ints), its variance in :attr:`last_variance` ((B, H)). ``kwargs`` (RTC's ``inference_delay``,
        ``prev_chunk_left_over``, ``execution_horizon``) go to the wrapped policy unchanged. Under RTC the
        variance is that of the GUIDED estimates (see :mod:`dvac.integrations.lerobot`).

        RTC replaces its queue by ``chunk[delay:]`` and asks for the next chunk once at most
        ``rtc_queue_threshold`` actions are left, so with d = ceil(latency_s * fps) control steps of
        inference delay: ``rtc_queue_threshold >= d`` (the next chunk arrives before the queue is empty)
        and ``n_min >= d + 1`` (every chunk leaves at least one action after the delay).

        The rule deciding N here keeps its own window (:attr:`chunk_rule`, one row per batch row), apart
        from ``select_action``'s per-environment ones; ``reset()`` clears both.
        """
        if not isinstance(batch, Mapping):
            raise ValueError(f"batch must be a dict of batch-first tensors, got {type(batch).__name__}")
        batch = {k: v for k, v in batch.items() if k != ACTION}
        b = _batch_rows(batch)
        per_env, static = split_batch(batch, b)
        self.chunk_policy.static = static
        output = self.chunk_policy.predict_chunk(per_env, **kwargs)
        if self.chunk_rule is None or self.chunk_rule.num_envs != b:
            self.chunk_rule = DVAC.from_config(self._rule_config(), num_envs=b)
        self.last_n_exec = np.asarray(self.chunk_rule.decide(output.variance))
        self.last_variance = output.variance
        actions = output.actions.to(self.chunk_policy.last_dtype)  # back from the float32 copy of a 16-bit chunk
        return actions[:, : int(self.last_n_exec.min())]

    def predict_chunk(self, batch: Mapping[str, Any]) -> ChunkOutput:
        """One chunk with its DVAC variance, without touching the queues (ChunkOutput, actions (B, H, A)).

        The batch goes to ``predict_action_chunk`` as is (a DiffusionPolicy then needs its observations
        stacked as (B, n_obs_steps, ...)).
        """
        per_env, static = split_batch(dict(batch), _batch_rows(batch))
        self.chunk_policy.static = static
        return self.chunk_policy.predict_chunk(per_env)

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        """The wrapped policy's training forward (DVAC changes inference only)."""
        return self.policy.forward(*args, **kwargs)

    def get_optim_params(self) -> Any:
        return self.policy.get_optim_params()

    def save_pretrained(self, *args: Any, **kwargs: Any) -> Any:
        """Save the wrapped policy (DVAC has no weights; wrap the reloaded policy again)."""
        return self.policy.save_pretrained(*args, **kwargs)

    @classmethod
    def from_pretrained(cls, *args: Any, **kwargs: Any) -> Any:
        raise ValueError("load the LeRobot policy with its own from_pretrained, then wrap it: "
                         "DVACLeRobotPolicy(PI0Policy.from_pretrained(path), rule=...)")

    # --------------------------------------------------------------------------------------------- state
    @property
    def rule(self) -> DVAC | None:
        return None if self.executor is None else self.executor.rule

    @property
    def records(self) -> list:
        return self._past_records + ([] if self.executor is None else self.executor.records)

    @property
    def policy_calls(self) -> np.ndarray | None:
        return None if self.executor is None else self.executor.policy_calls

    def __getattr__(self, name: str) -> Any:
        try:
            return super().__getattr__(name)  # nn.Module: parameters, buffers, sub-modules
        except AttributeError:
            if name.startswith("_") or name in ("policy", "chunk_policy", "executor", "chunk_rule"):
                raise
        policy = self.__dict__.get("_modules", {}).get("policy", self.__dict__.get("policy"))
        if policy is None:
            raise AttributeError(name)
        return getattr(policy, name)

    # ------------------------------------------------------------------------------------------ internals
    def _rule_config(self) -> DVACConfig:
        return self._rule_spec.config if isinstance(self._rule_spec, DVAC) else self._rule_spec

    def _build(self, num_envs: int) -> None:
        # The batch size is learnt from the first batch and may change after reset(): each (re)build gets a
        # fresh rule from the given config; the live one is ``self.rule``.
        self.executor = DVACExecutor(self.chunk_policy, self._rule_config(), num_envs=num_envs, record=self.record)
        if self.recorder is not None:
            self.recorder.attach(self.executor)
        if self.chunk_policy.kind == "diffusion":
            # DiffusionPolicy reads (B, n_obs_steps, ...) observations, even for n_obs_steps = 1
            self._history = _ObservationHistory(num_envs, self.chunk_policy.n_obs_steps)

    def __repr__(self) -> str:
        return f"DVACLeRobotPolicy({type(self.policy).__name__}, {self._rule_spec!r})"


# ------------------------------------------------------------------------------------ the LeRobot plugin
@dataclasses.dataclass
class DVACConfigFields:
    """The DVAC fields of the ``lerobot_policy_dvac`` plugin's configs (``--policy.dvac_alpha=2`` ...).

    Mixed into a LeRobot config class (``class DVACPI0Config(PI0Config, DVACConfigFields)``); they are saved
    in ``config.json`` with the rest. :meth:`dvac_rule` validates them (a ValueError names the field).
    """

    dvac_alpha: float = 2.0
    """DVAC's tolerance in window standard deviations: tau = mu + alpha * sigma (used when dvac_tau is None)."""
    dvac_tau: float | None = None
    """A fixed absolute threshold (> 0); None selects the scale-adaptive one."""
    dvac_tail: int = 5
    """L, the number of final clean estimates whose variance is measured (>= 2, at most the number of steps)."""
    dvac_window: int = 5
    """m, how many previous chunks' variance sequences the rolling window keeps per environment (>= 1)."""
    dvac_n_min: int = 1
    """The fewest actions executed per policy call (>= 1; under RTC at least the inference delay + 1)."""
    dvac_n_max: int | None = None
    """The most actions executed per policy call; None: the chunk size H (n_action_steps is not a bound)."""
    dvac_trace_dir: str | None = None
    """Log every DVAC decision of ``select_action`` to this directory (one run per directory), success
    unknown; ``dvac import-lerobot DIR EVAL_INFO`` joins it to lerobot-eval's results (dvac.integrations.lerobot_trace)."""

    def dvac_rule(self) -> DVACConfig:
        """The :class:`dvac.DVACConfig` of these fields (ValueError naming the ``dvac_*`` field if one is bad)."""
        if self.dvac_trace_dir is not None and (not isinstance(self.dvac_trace_dir, str) or not self.dvac_trace_dir):
            raise ValueError(f"policy.dvac_trace_dir must be a directory path or None, got {self.dvac_trace_dir!r}")
        try:
            return DVACConfig(alpha=self.dvac_alpha, tau=self.dvac_tau, tail=self.dvac_tail,
                              window=self.dvac_window, n_min=self.dvac_n_min, n_max=self.dvac_n_max)
        except ValueError as error:
            raise ValueError(f"policy.dvac_*: {error} (the plugin's fields are the rule's, prefixed dvac_)") from error


class DVACPolicyMixin:
    """DVAC in a LeRobot policy class itself: ``class DVACPI0Policy(DVACPolicyMixin, PI0Policy)``.

    The subclass adds no parameter (the upstream checkpoint's state dict loads as it is, strictly by
    default), and overrides only inference: ``select_action`` executes each environment's DVAC N_exec
    (as :class:`DVACLeRobotPolicy` does), ``predict_action_chunk`` returns the trusted prefix (B, N, A)
    with the RTC keyword arguments kept, ``reset`` also clears DVAC's queues and windows. The rule comes
    from the config's :class:`DVACConfigFields`. After each full ``reset()`` that follows a rollout, the
    policy calls per environment are logged (INFO, logger ``dvac.lerobot``).
    """

    def _dvac_upstream(self) -> type:
        mro = type(self).__mro__
        return mro[mro.index(DVACPolicyMixin) + 1]

    def _dvac(self) -> DVACLeRobotPolicy:
        driver = self.__dict__.get("_dvac_driver")
        if driver is None:
            # Kept out of nn.Module's registry (it wraps this very module): the state dict stays upstream's.
            rule, log = self.config.dvac_rule(), None
            if self.config.dvac_trace_dir is not None:
                from .lerobot_trace import DecisionLog

                log = DecisionLog(self.config.dvac_trace_dir, policy_type=str(getattr(self.config, "type", "dvac")),
                                  rule=rule, config={"chunk_size": int(getattr(self.config, "chunk_size", 0) or 0),
                                                     "n_action_steps": int(getattr(self.config, "n_action_steps", 0) or 0)})
            driver = DVACLeRobotPolicy(_Upstream(self, self._dvac_upstream()), rule=rule, recorder=log)
            self.__dict__["_dvac_driver"] = driver
        return driver

    @property
    def dvac(self) -> DVACLeRobotPolicy:
        """The DVAC driver: ``policy_calls``, ``records``, ``last_n_exec``, ``chunk_rule``, ``executor``."""
        return self._dvac()

    def select_action(self, batch: Mapping[str, Any], **kwargs: Any) -> torch.Tensor:
        """One action per environment (B, A), normalized space: see :meth:`DVACLeRobotPolicy.select_action`."""
        return self._dvac().select_action(batch, **kwargs)

    def predict_action_chunk(self, batch: Mapping[str, Any], **kwargs: Any) -> torch.Tensor:
        """The trusted prefix (B, N, A): see :meth:`DVACLeRobotPolicy.predict_action_chunk` (RTC kwargs kept)."""
        return self._dvac().predict_action_chunk(batch, **kwargs)

    def reset(self, *args: Any, **kwargs: Any) -> None:
        self._dvac_upstream().reset(self, *args, **kwargs)
        driver = self.__dict__.get("_dvac_driver")
        if driver is None:
            return
        calls = driver.policy_calls
        if calls is not None and int(np.asarray(calls).sum()) > 0:
            logging.getLogger("dvac.lerobot").info(
                "DVAC %s: policy calls per environment over the last rollout: %s",
                getattr(self.config, "type", type(self).__name__), np.asarray(calls).tolist())
        if hasattr(driver.recorder, "end_rollout"):
            driver.recorder.end_rollout()  # LeRobot's rollout() starts with reset(): the previous rollout ended
        driver.reset()

    @classmethod
    def from_pretrained(cls, *args: Any, strict: bool = True, **kwargs: Any) -> Any:
        """LeRobot's ``from_pretrained``, strict by default: a checkpoint whose keys differ is refused."""
        return super().from_pretrained(*args, strict=strict, **kwargs)  # type: ignore[misc]


class _Upstream:
    """A plugin policy seen through its upstream class (the vanilla sampler the DVAC driver wraps).

    ``predict_action_chunk`` / ``select_action`` / ``reset`` are the upstream class's; every other attribute
    (``config``, ``model``, ``diffusion``, ``training``) is the policy's own.
    """

    def __init__(self, policy: Any, upstream: type) -> None:
        self.__dict__["_policy"] = policy
        self.__dict__["_upstream"] = upstream

    def predict_action_chunk(self, batch: Mapping[str, Any], **kwargs: Any) -> Any:
        return self._upstream.predict_action_chunk(self._policy, batch, **kwargs)

    def select_action(self, batch: Mapping[str, Any], **kwargs: Any) -> Any:
        return self._upstream.select_action(self._policy, batch, **kwargs)

    def reset(self) -> None:
        self._upstream.reset(self._policy)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["_policy"], name)
