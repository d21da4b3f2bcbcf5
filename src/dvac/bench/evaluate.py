"""Evaluation: rollouts of a trained policy under execution strategies on identical seeded layouts.

One :class:`WorkUnit` is (task, condition, method, seeds). It runs B environments at once through the
core's batched executors (the policy runs only for the environments that need a new chunk) and appends one
JSON line per finished episode to ``RUN_DIR/episodes/<task>__<condition>__<method>.jsonl`` (fsynced, see
:mod:`dvac.bench.records`). A unit that is run again skips the seeds already recorded, so an interrupted
evaluation resumes with no episode lost or counted twice.

Determinism: the flow noise of every policy call is drawn from ``(layout seed, control step)`` of its own
environment, so an episode's outcome depends neither on which other episodes share its batch nor on the
number of environments or workers, nor on resumption.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import dvac

from .records import append_jsonl, read_jsonl

__all__ = [
    "MethodSpec",
    "parse_method",
    "default_methods",
    "EvalConfig",
    "WorkUnit",
    "UnitResult",
    "episodes_path",
    "run_unit",
]

_FIXED = re.compile(r"^fixed-(\d+)$")
_ALPHA = re.compile(r"^dvac-alpha(\d+(?:\.\d+)?)$")
_TAU = re.compile(r"^dvac-tau(\d+(?:\.\d+)?(?:e-?\d+)?)$")


def _fmt_number(x: float) -> str:
    """Shortest decimal that names a method parameter: 2.0 -> '2', 0.01 -> '0.01', 1e-4 -> '0.0001'."""
    text = f"{x:.10f}".rstrip("0").rstrip(".")
    return text if text else "0"


@dataclass(frozen=True)
class MethodSpec:
    """An execution strategy and its parameters; ``name`` is its canonical string form."""

    kind: str
    """"fixed" (execute n actions per chunk) or "dvac"."""
    n: int | None = None
    """Fixed horizon: actions executed per chunk."""
    rule: dvac.DVACConfig | None = None
    """DVAC: the rule's configuration (alpha or tau, tail L, window m, N_min, N_max)."""

    def __post_init__(self) -> None:
        if self.kind == "fixed":
            if not isinstance(self.n, int) or self.n < 1:
                raise ValueError(f"a fixed method needs n >= 1, got n={self.n!r}")
        elif self.kind == "dvac":
            if not isinstance(self.rule, dvac.DVACConfig):
                raise ValueError(f"a dvac method needs rule=dvac.DVACConfig(...), got rule={self.rule!r}")
        else:
            raise ValueError(f"method kind must be 'fixed' or 'dvac', got kind={self.kind!r}")

    @classmethod
    def dvac(cls, **rule: Any) -> MethodSpec:
        """A DVAC method from :class:`dvac.DVACConfig` fields, e.g. ``MethodSpec.dvac(alpha=2.0)``."""
        return cls(kind="dvac", rule=dvac.DVACConfig(**rule))

    @property
    def name(self) -> str:
        if self.kind == "fixed":
            return f"fixed-{self.n}"
        rule, default = self.rule, dvac.DVACConfig()
        base = f"dvac-alpha{_fmt_number(rule.alpha)}" if rule.adaptive else f"dvac-tau{_fmt_number(rule.tau)}"
        extras = [
            f"{key}{getattr(rule, attr)}"
            for key, attr in _NAME_SUFFIXES
            if getattr(rule, attr) != getattr(default, attr)
        ]
        return "-".join([base, *extras])

    def strategy(self, chunk_size: int) -> dict[str, Any]:
        """The JSON form recorded with every episode (alpha is null under a fixed tau; N_max resolved)."""
        if self.kind == "fixed":
            return {"kind": "fixed", "n": self.n}
        rule = self.rule.to_dict()
        if not self.rule.adaptive:
            rule["alpha"] = None
        rule["n_max"] = chunk_size if rule["n_max"] is None else rule["n_max"]
        return {"kind": "dvac", **rule}

    def check_chunk_size(self, chunk_size: int) -> None:
        """Raise when the method cannot run with chunks of ``chunk_size`` actions."""
        if self.kind == "fixed" and self.n > chunk_size:
            raise ValueError(f"method {self.name!r} executes n={self.n} > the policy's chunk size H={chunk_size}")
        if self.kind == "dvac" and self.rule.n_max is not None and self.rule.n_max > chunk_size:
            raise ValueError(
                f"method {self.name!r} has N_max={self.rule.n_max} > the policy's chunk size H={chunk_size}"
            )

    def build_executor(self, policy: dvac.ChunkPolicy, num_envs: int, *, record: bool = True) -> dvac.ChunkExecutor:
        if self.kind == "fixed":
            return dvac.FixedHorizon(policy, self.n, num_envs=num_envs, record=record)
        return dvac.DVACExecutor(policy, self.rule, num_envs=num_envs, record=record)


# Name suffix -> DVACConfig field, for the parameters that differ from the paper's defaults.
_NAME_SUFFIXES = (("L", "tail"), ("m", "window"), ("nmin", "n_min"), ("nmax", "n_max"))


def parse_method(name: str) -> MethodSpec:
    """Parse ``fixed-8``, ``dvac-alpha2``, ``dvac-tau0.01`` (optionally ``-L5 -m5 -nmin1 -nmax16`` suffixes)."""
    if not isinstance(name, str):
        raise ValueError(
            f"method must be a string such as 'fixed-8' or 'dvac-alpha2', got {name!r}"
        )
    name = name.strip()
    options: dict[str, Any] = {}
    for key, attr in _NAME_SUFFIXES:
        if match := re.search(rf"-{key}(\d+)(?=-|$)", name):
            options[attr] = int(match.group(1))
    head = re.sub(r"-(L|m|nmin|nmax)\d+(?=-|$)", "", name)
    if m := _FIXED.match(head):
        return MethodSpec(kind="fixed", n=int(m.group(1)))
    if m := _ALPHA.match(head):
        return MethodSpec.dvac(alpha=float(m.group(1)), **options)
    if m := _TAU.match(head):
        return MethodSpec.dvac(tau=float(m.group(1)), **options)
    raise ValueError(
        f"unknown method {name!r}: expected 'fixed-N' (e.g. fixed-8), 'dvac-alphaA' (e.g. dvac-alpha2) or "
        "'dvac-tauT' (e.g. dvac-tau0.01), optionally with -L<tail> -m<window> -nmin<n> -nmax<n>"
    )


def default_methods(
    fixed: tuple[int, ...] = (1, 2, 4, 8, 16),
    alphas: tuple[float, ...] = (1.0, 2.0, 3.0),
    taus: tuple[float, ...] = (),
) -> list[str]:
    """Method names: fixed horizons, DVAC with fixed tau, DVAC adaptive (the issue's defaults)."""
    return (
        [f"fixed-{n}" for n in fixed]
        + [MethodSpec.dvac(tau=t).name for t in taus]
        + [MethodSpec.dvac(alpha=a).name for a in alphas]
    )


@dataclass(frozen=True)
class EvalConfig:
    """How rollouts are run (shared by every unit of a run)."""

    num_envs: int = 8
    """B, environments stepped together per unit (batched policy calls)."""
    num_steps: int = 10
    """M, Euler steps per policy call."""
    tail: int = 5
    """L used for the variance every method records (DVAC methods use their own tail)."""
    torch_threads: int = 1
    """torch intra-op threads per worker process (1 when several workers share the cores)."""

    def __post_init__(self) -> None:
        for name in ("num_envs", "num_steps", "tail", "torch_threads"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {name}={value!r}")
        if not 2 <= self.tail <= self.num_steps:
            raise ValueError(
                f"tail must satisfy 2 <= tail <= num_steps={self.num_steps}, got tail={self.tail}"
            )


@dataclass(frozen=True)
class WorkUnit:
    """One piece of evaluation work: a method on one task and condition over a list of layout seeds.

    Plain data (picklable, JSON-able), so that a local process pool or a distributed engine can run it.
    """

    run_dir: str
    checkpoint: str
    task: str
    condition: str
    method: str
    seeds: tuple[int, ...]
    env: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`dvac.bench.envs.EnvConfig` fields (max_episode_steps, noise levels, ...)."""
    eval: dict[str, Any] = field(default_factory=dict)
    """:class:`EvalConfig` fields."""
    train_seed: int = 0
    """Training seed of the checkpoint (runs with several training seeds keep one file per seed)."""

    @property
    def key(self) -> str:
        return episodes_path("", self.task, self.condition, self.method, self.train_seed).stem

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        return d


@dataclass(frozen=True)
class UnitResult:
    key: str
    episodes_done: int
    """Episodes recorded by this call (excluding those found already recorded)."""
    episodes_total: int
    successes: int
    """Successes among all recorded episodes of the unit."""
    policy_calls: int
    inference_time_s: float


def episodes_path(
    run_dir: str | Path, task: str, condition: str, method: str, train_seed: int = 0
) -> Path:
    """``RUN_DIR/episodes/<task>__<condition>__<method>[__s<train_seed>].jsonl`` (no suffix for seed 0)."""
    suffix = f"__s{train_seed}" if train_seed else ""
    return Path(run_dir) / "episodes" / f"{task}__{condition}__{method}{suffix}.jsonl"


def _noise_for(seed: int, step: int, shape: tuple[int, int]) -> np.ndarray:
    """Flow noise of the chunk planned at ``step`` of the episode with layout ``seed``: reproducible per env."""
    return np.random.default_rng([seed, step, 0xF10]).standard_normal(shape).astype(np.float32)


def run_unit(
    unit: WorkUnit, *, on_episode: Callable[[dict[str, Any]], None] | None = None
) -> UnitResult:
    """Run (or resume) one unit; each finished episode is appended to its JSON-lines file at once."""
    import torch

    from .envs import EnvConfig, make_env
    from .policy import FlowChunkPolicy, load_checkpoint

    cfg = EvalConfig(**unit.eval)
    torch.set_num_threads(cfg.torch_threads)
    method = parse_method(unit.method)
    env_config = EnvConfig(task=unit.task, condition=unit.condition, **unit.env)
    path = episodes_path(
        unit.run_dir, env_config.task, unit.condition, method.name, unit.train_seed
    )
    recorded = read_jsonl(path)
    done = {int(r["seed"]) for r in recorded}
    todo = deque(s for s in unit.seeds if s not in done)
    successes = sum(bool(r["success"]) for r in recorded if int(r["seed"]) in set(unit.seeds))
    if not todo:
        return UnitResult(unit.key, 0, len(unit.seeds), successes, 0, 0.0)

    model = load_checkpoint(unit.checkpoint)
    policy_cfg = model.config
    method.check_chunk_size(policy_cfg.chunk_size)
    task_index = _task_index(unit.checkpoint, env_config.task, policy_cfg.num_tasks)
    # Every method records the variance; a DVAC method with its own tail L computes it over that L.
    tail = method.rule.tail if method.kind == "dvac" else cfg.tail
    policy = FlowChunkPolicy(model, num_steps=cfg.num_steps, tail=tail)
    horizon, action_dim = policy.chunk_size, policy.action_dim

    num_envs = min(cfg.num_envs, len(todo))
    executor = method.build_executor(policy, num_envs)
    envs = [make_env(env_config, seed=int(todo[0])) for _ in range(num_envs)]
    seed_of: list[int | None] = [None] * num_envs
    obs = np.zeros((num_envs, envs[0].observation_space.shape[0]))
    prev_obs = np.zeros_like(obs)
    inference_s = np.zeros(num_envs)
    sim_s = np.zeros(num_envs)
    new_records = 0
    total_calls = 0
    total_inference = 0.0

    def start(slot: int) -> None:
        seed = int(todo.popleft())
        seed_of[slot] = seed
        obs[slot], _ = envs[slot].reset(seed=seed)
        prev_obs[slot] = obs[slot]
        executor.reset([slot])
        executor.pop_records(slot)
        inference_s[slot] = sim_s[slot] = 0.0

    for slot in range(num_envs):
        start(slot)
    try:
        while any(s is not None for s in seed_of):
            active = np.array([i for i, s in enumerate(seed_of) if s is not None])
            steps = executor.steps[active]
            noise = np.zeros((len(active), horizon, action_dim), dtype=np.float32)
            for j, slot in enumerate(active):
                if executor.needs_chunk[slot]:
                    noise[j] = _noise_for(seed_of[slot], int(steps[j]), (horizon, action_dim))
            batch = {
                "observation": obs[active].astype(np.float32),
                "prev_observation": prev_obs[active].astype(np.float32),
                "noise": noise,
            }
            if task_index is not None:
                batch["task_index"] = np.full(len(active), task_index, dtype=np.int64)
            calls_before = executor.policy_calls[active].copy()
            t0 = time.perf_counter()
            actions = executor.act(batch, env_ids=active)
            elapsed = time.perf_counter() - t0
            replanned = active[executor.policy_calls[active] > calls_before]
            if replanned.size:
                inference_s[replanned] += elapsed / replanned.size
                total_calls += 1
                total_inference += elapsed
            for j, slot in enumerate(active):
                t1 = time.perf_counter()
                next_obs, _, terminated, truncated, info = envs[slot].step(actions[j])
                sim_s[slot] += time.perf_counter() - t1
                prev_obs[slot] = obs[slot]
                obs[slot] = next_obs
                if terminated or truncated:
                    rec = _episode_record(
                        unit,
                        env_config,
                        method,
                        horizon,
                        executor,
                        int(slot),
                        info["episode_summary"],
                        float(inference_s[slot]),
                        float(sim_s[slot]),
                    )
                    append_jsonl(path, [rec])
                    new_records += 1
                    successes += int(rec["success"])
                    if on_episode is not None:
                        on_episode(rec)
                    seed_of[slot] = None
                    if todo:
                        start(int(slot))
    finally:
        for env in envs:
            env.close()
    return UnitResult(
        unit.key, new_records, len(unit.seeds), successes, total_calls, total_inference
    )


def _episode_record(
    unit: WorkUnit,
    env_config: Any,
    method: MethodSpec,
    horizon: int,
    executor: dvac.ChunkExecutor,
    slot: int,
    summary: Any,
    inference_s: float,
    sim_s: float,
) -> dict[str, Any]:
    decisions = executor.pop_records(slot)
    return {
        "task": env_config.task,
        "condition": unit.condition,
        "method": method.name,
        "strategy": method.strategy(horizon),
        "seed": int(summary.seed),
        "train_seed": int(unit.train_seed),
        "success": bool(summary.success),
        "steps": int(summary.length),
        "steps_to_success": None
        if summary.first_success_step is None
        else int(summary.first_success_step) + 1,
        "policy_calls": int(executor.policy_calls[slot]),
        "nfe": int(executor.nfe[slot]),
        "exec_lengths": [int(n) for n in executor.exec_lengths[slot]],
        "inference_time_s": inference_s,
        "sim_time_s": sim_s,
        "chunk_size": horizon,
        "operating": [int(x) for x in np.asarray(summary.operating, dtype=bool)],
        "perturbation": None if summary.perturbation is None else summary.perturbation.to_dict(),
        "trace": [_trace_entry(d) for d in decisions],
    }


def _trace_entry(d: dvac.DecisionRecord) -> dict[str, Any]:
    entry = d.to_dict()
    entry["variance"] = [float(v) for v in (d.variance or [])]  # repr round-trips float64 exactly
    if entry["tau"] is not None and not math.isfinite(entry["tau"]):
        entry["tau"] = None
    return entry


def _task_index(checkpoint: str, task: str, num_tasks: int) -> int | None:
    """The task id a multi-task checkpoint was trained with (its stored task names), None if single-task."""
    if num_tasks <= 1:
        return None
    from .policy import checkpoint_tasks

    tasks = checkpoint_tasks(checkpoint)
    if not tasks or task not in tasks:
        raise ValueError(f"checkpoint {checkpoint} is multi-task but does not list task {task!r} (tasks={tasks})")
    return list(tasks).index(task)
