"""Evaluation: rollouts of a trained policy under execution strategies on identical seeded layouts.

One :class:`WorkUnit` is (task, condition, method, seeds). It runs B environments at once through the
core's batched executors (the policy runs only for the environments that need a new chunk) and appends one
JSON line per finished episode to its unit's file (named by :mod:`dvac.rundir`; fsynced, see
:mod:`dvac.records`). A unit that is run again skips the seeds already recorded, so an interrupted
evaluation resumes with no episode lost or counted twice; it reuses them only when their ``fingerprint``
(what produced them, see :mod:`dvac.bench.fingerprint`) equals its own, and refuses otherwise.

Determinism: the flow noise of every policy call is drawn from ``(layout seed, control step)`` of its own
environment, and the network always runs on blocks of :data:`POLICY_BATCH_BLOCK` rows, so an episode's
numbers (bitwise, on one machine and software stack) depend neither on which other episodes share its
batch nor on the number of environments or workers, nor on resumption.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import dvac
from dvac._validate import require_bool, require_int
from dvac.execution import BuildContext, MethodSpec, parse_method
from dvac.records import episode_record, read_jsonl, trace_entry, write_episodes
from dvac.rundir import UnitKey, episodes_path

from .fingerprint import check_recorded, checkpoint_document, episode_fingerprint, weights_sha256
from .noise import rollout_noise

__all__ = [
    "EvalConfig",
    "WorkUnit",
    "UnitResult",
    "run_unit",
    "unit_fingerprint",
    "POLICY_BATCH_BLOCK",
]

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
    env_workers: int = 0
    """Processes that step a unit's environments (:class:`~dvac.bench.envs.process_batch.ProcessEnvBatch`);
    0 steps them in the unit's own process. Episodes are bit-identical either way."""
    latency_steps: int = 0
    """d, simulated inference delay: a chunk arrives d control steps after the observation it was planned
    from and runs from its index d (see :attr:`dvac.ChunkExecutor.latency`); 0 = instantaneous inference."""
    record_hand_path: bool = False
    """Each episode record carries ``hand_path``, the end-effector position (obs[:3], millimetres) before every
    step, from which mode switches are counted; off by default (records stay as they are without it). Left out
    of a unit's ``eval`` dict when off, so the fingerprints of runs without it are unchanged."""

    def __post_init__(self) -> None:
        for name in ("num_envs", "num_steps", "tail", "torch_threads"):
            require_int(name, getattr(self, name), low=1)
        for name in ("env_workers", "latency_steps"):
            require_int(name, getattr(self, name), low=0)
        require_bool("record_hand_path", self.record_hand_path)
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
    gate: dict[str, Any] | None = None
    """The artifact document of a ``gate-<sha8>-c<C>`` method (None for other methods): carried with the unit,
    so a worker process or a Ray task on another machine builds the gate from it, with no path to read."""

    @property
    def unit_key(self) -> UnitKey:
        """The unit's key in canonical names (the task resolved, the method as the registry prints it)."""
        from .envs.config import resolve_task

        return UnitKey(resolve_task(self.task), self.condition, parse_method(self.method).name, self.train_seed)

    @property
    def key(self) -> str:
        return self.unit_key.stem

    @property
    def path(self) -> Path:
        """The unit's episode file."""
        return episodes_path(self.run_dir, self.unit_key)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        if d["gate"] is None:  # absent for other methods, so their units read as before the field
            del d["gate"]
        return d

    def method_spec(self) -> MethodSpec:
        """The unit's parsed method, the artifact it carries (a gate's) loaded into this process first, and the
        labelling oracle's family registered here when the unit is a labelling one. A leave-one-task-out gate
        (``gate-<sha8>-loto-c<C>``) runs the artifact the unit carries, which must be the one of that fit that
        never saw the unit's task (:func:`~dvac.execution.gate_store.load_carried_gate` refuses any other)."""
        carried = None
        if self.gate is not None:
            from dvac.execution.gate_store import load_carried_gate

            from .envs.config import resolve_task

            carried = load_carried_gate(self.method, self.gate, task=resolve_task(self.task))
        from dvac.execution.labelling import is_labelling_method, register_labelling

        if is_labelling_method(self.method):
            register_labelling()
        spec = parse_method(self.method)
        if getattr(spec.config, "loto", False):
            if carried is None:
                raise ValueError(f"a unit of {self.method!r} must carry the artifact it runs (WorkUnit.gate)")
            spec = dataclasses.replace(spec, config=dataclasses.replace(spec.config, artifact=carried.sha256[:8]))
        return spec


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


_TRACE_KEYS = frozenset({"step", "n_exec", "tau", "v_total", "variance"})


def _trace_extra(decision: dvac.DecisionRecord) -> dict[str, Any]:
    """A query's extra trace fields: ``adopted: false`` for a shadow query, ``offset`` under latency, and the
    strategy's signals (speeds, disagreement, spreads, ...) for the offline replay."""
    clash = _TRACE_KEYS & set(decision.signals)
    if clash:
        raise ValueError(f"strategy signals {sorted(clash)} clash with the trace's own fields {sorted(_TRACE_KEYS)}")
    extra: dict[str, Any] = {} if decision.adopted else {"adopted": False}
    if decision.offset:
        extra["offset"] = decision.offset
    return {**extra, **decision.signals}


def run_unit(
    unit: WorkUnit, *, on_episode: Callable[[dict[str, Any]], None] | None = None
) -> UnitResult:
    """Run (or resume) one unit; each finished episode is appended to its JSON-lines file at once."""
    import torch

    from .envs import EnvConfig

    cfg = EvalConfig(**unit.eval)
    torch.set_num_threads(cfg.torch_threads)
    method = unit.method_spec()
    unit = _seeds_for(method, unit)  # an expensive method may declare that it runs the first K seeds only
    env_config = EnvConfig(task=unit.task, condition=unit.condition, **unit.env)
    fingerprint = unit_fingerprint(unit)
    todo, successes = _resume(unit, fingerprint)
    if not todo:
        return UnitResult(unit.key, 0, len(unit.seeds), successes, 0, 0.0)
    policy, task_index = _load_policy(unit, cfg, method, env_config.task)
    envs, executor = _envs_and_executor(unit, cfg, method, policy, env_config, task_index, min(cfg.num_envs, len(todo)))
    try:
        done = _roll_out(unit, env_config, method, policy, envs, executor, todo, task_index, fingerprint, on_episode)
    finally:
        envs.close()
        if hasattr(executor, "close"):  # e.g. an oracle's look-ahead envs
            executor.close()
    return UnitResult(unit.key, done.episodes, len(unit.seeds), successes + done.successes, done.calls,
                      done.inference_s)


def _resume(unit: WorkUnit, fingerprint: dict[str, Any]) -> tuple[deque[int], int]:
    """The seeds still to run (in planned order) and the successes already recorded among the planned ones.

    Reuses only episodes made by exactly this unit's checkpoint, settings and versions (refuses others).
    """
    recorded = read_jsonl(unit.path)
    check_recorded(unit.path, recorded, fingerprint)
    done = {int(r["seed"]) for r in recorded}
    planned = set(unit.seeds)
    todo = deque(s for s in unit.seeds if s not in done)
    return todo, sum(bool(r["success"]) for r in recorded if int(r["seed"]) in planned)


def _load_policy(unit: WorkUnit, cfg: EvalConfig, method: MethodSpec, task: str) -> tuple[Any, int | None]:
    """The unit's chunk policy (fixed-size blocks; the variance over the method's own tail L if it has one,
    else the run's) and the task index a multi-task checkpoint needs."""
    from .policy import FlowChunkPolicy, load_checkpoint

    model = load_checkpoint(unit.checkpoint)
    method.check_chunk_size(model.config.chunk_size)
    task_index = _task_index(unit.checkpoint, task, model.config.num_tasks)
    tail = method.variance_tail or cfg.tail
    return FlowChunkPolicy(model, num_steps=cfg.num_steps, tail=tail, batch_block=POLICY_BATCH_BLOCK), task_index


def _envs_and_executor(unit: WorkUnit, cfg: EvalConfig, method: MethodSpec, policy: Any, env_config: Any,
                       task_index: int | None, num_envs: int) -> tuple[Any, dvac.ChunkExecutor]:
    """The environments and the method's executor, built with what the method declared it needs: an early
    checkpoint of the same run, the simulator's snapshots (which need the environments in this process, not
    in env worker processes)."""
    from .envs.process_batch import make_env_batch

    needs = method.needs
    weak = _weak_policy(unit.checkpoint, cfg.num_steps, policy.tail) if needs.weak_policy else None
    envs = make_env_batch(env_config, num_envs, 0 if needs.simulator else cfg.env_workers)
    try:
        simulator = None
        if needs.simulator:
            from .hindsight import rollout_simulator

            simulator = rollout_simulator(policy, envs, env_config, task_index=task_index)
        executor = method.build(policy, BuildContext(num_envs=num_envs, record=True, latency=cfg.latency_steps,
                                                     weak_policy=weak, simulator=simulator))
    except BaseException:
        envs.close()
        raise
    policy.return_estimates = executor.needs_estimates  # e.g. per-dimension variance weights
    return envs, executor


@dataclass
class _Done:
    """What one rollout loop recorded."""

    episodes: int = 0
    successes: int = 0
    calls: int = 0
    """Batched policy calls (one per step at which any environment queried)."""
    inference_s: float = 0.0


def _roll_out(unit: WorkUnit, env_config: Any, method: MethodSpec, policy: Any, envs: Any,
              executor: dvac.ChunkExecutor, todo: deque[int], task_index: int | None, fingerprint: dict[str, Any],
              on_episode: Callable[[dict[str, Any]], None] | None) -> _Done:
    """Step every environment until ``todo`` is empty and every episode has ended, appending each finished
    episode's record at once; a freed slot starts the next seed."""
    horizon, action_dim = policy.chunk_size, policy.action_dim
    num_envs = executor.num_envs
    obs = np.zeros((num_envs, envs.observation_dim))
    prev_obs = np.zeros_like(obs)
    inference_s = np.zeros(num_envs)
    record_hand_path = bool(unit.eval.get("record_hand_path", False))
    hand_paths: list[list[np.ndarray]] = [[] for _ in range(num_envs)]  # obs[:3] before each step
    done = _Done()

    def start(slot: int) -> None:
        seed = int(todo.popleft())
        obs[slot] = envs.reset_slot(slot, seed)
        prev_obs[slot] = obs[slot]
        hand_paths[slot] = []
        executor.reset([slot], seeds=[seed])  # a strategy's own randomness follows the episode, not the slot
        executor.pop_records(slot)
        inference_s[slot] = 0.0

    for slot in range(num_envs):
        start(slot)
    while (active := np.flatnonzero(envs.running)).size:
        batch = {
            "observation": obs[active].astype(np.float32),
            "prev_observation": prev_obs[active].astype(np.float32),
            "noise": rollout_noise(executor, active, envs.seeds, (horizon, action_dim)),
        }
        if task_index is not None:
            batch["task_index"] = np.full(len(active), task_index, dtype=np.int64)
        calls_before = executor.queries[active].copy()  # every query costs inference time, shadow ones too
        t0 = time.perf_counter()
        actions = executor.act(batch, env_ids=active)
        elapsed = time.perf_counter() - t0
        replanned = active[executor.queries[active] > calls_before]
        if replanned.size:
            inference_s[replanned] += elapsed / replanned.size
            done.calls += 1
            done.inference_s += elapsed
        if record_hand_path:
            for slot in active:
                hand_paths[slot].append(obs[slot, :3].copy())
        result = envs.step(actions, active)
        prev_obs[active] = obs[active]
        obs[active] = result.obs
        for j in np.flatnonzero(result.done):
            slot = int(active[j])
            rec = _episode_record(unit, env_config, method, horizon, executor, slot, result.summaries[j],
                                  float(inference_s[slot]), float(result.sim_time_s[j]), fingerprint,
                                  hand_paths[slot] if record_hand_path else None)
            _write_episode(unit.path, rec)
            done.episodes += 1
            done.successes += int(rec["success"])
            if on_episode is not None:
                on_episode(rec)
            if todo:
                start(slot)
    return done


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
    fingerprint: dict[str, Any],
    hand_path: list[np.ndarray] | None,
) -> dict[str, Any]:
    decisions = executor.pop_records(slot)
    return episode_record(
        task=env_config.task,
        condition=unit.condition,
        method=method.name,
        strategy=method.strategy(horizon),
        seed=int(summary.seed),
        train_seed=int(unit.train_seed),
        success=bool(summary.success),
        steps=int(summary.length),
        steps_to_success=None if summary.first_success_step is None else int(summary.first_success_step) + 1,
        policy_calls=int(executor.policy_calls[slot]),
        nfe=int(executor.nfe[slot]),
        queries=int(executor.queries[slot]),
        samples=int(executor.samples[slot]),
        latency_steps=int(executor.latency),
        exec_lengths=_executed_lengths(executor.exec_lengths[slot], int(summary.length)),
        inference_time_s=inference_s,
        sim_time_s=sim_s,
        chunk_size=horizon,
        operating=np.asarray(summary.operating, dtype=bool).astype(int),
        # Every displacement applied (step, scheduled_step, displacement, body, ...); [] for none.
        perturbation=[record.to_dict() for record in summary.perturbations],
        trace=[trace_entry(step=d.step, n_exec=d.n_exec, tau=d.tau, v_total=d.v_total, variance=d.variance,
                           **_trace_extra(d))
               for d in decisions],
        fingerprint=fingerprint,
        # The end-effector position (obs[:3], millimetres) before each step: mode switches are read from it.
        **({} if hand_path is None else
           {"hand_path": np.rint(np.asarray(hand_path, dtype=np.float64).reshape(-1, 3) * 1000.0).astype(int)}),
    )


def _executed_lengths(queued: list[int], steps: int) -> list[int]:
    """Actions executed from each adopted chunk (C,) of an episode of ``steps`` control steps.

    ``queued`` (C,): what each adopted chunk was queued to run (the executor's ``exec_lengths``, already
    cut where a later chunk replaced it). The chunks run back to back, so the episode's end cuts the last
    one, and under latency a chunk that had not taken over yet runs 0. A shadow query that was not adopted
    has no entry: it executes nothing and is no policy call.
    """
    executed, left = [], steps
    for n in queued:
        executed.append(min(int(n), left))
        left -= executed[-1]
    return executed


POLICY_BATCH_BLOCK = 8
BATCHING_FIELDS = ("num_envs", "env_workers")
"""EvalConfig fields that change how episodes are batched, never their numbers (tests/bench/test_reproducibility.py,
tests/bench/test_process_batch.py): left out of the fingerprint, so a resume may use another batching."""
"""Rows per network pass in an evaluation (:class:`~dvac.bench.policy.FlowChunkPolicy` ``batch_block``):
every policy call runs on blocks of exactly 8 rows, so an episode's numbers do not depend on which other
environments replanned with it, nor on ``num_envs``, the number of workers or a resume."""


def unit_fingerprint(unit: WorkUnit) -> dict[str, Any]:
    """What produces a unit's episodes, stored with each of them (see :mod:`dvac.bench.fingerprint`).

    Reads the checkpoint's config and hashes its weights (no torch). BATCHING_FIELDS are left out: batching
    does not change an episode's numbers. Raises ValueError when the method cannot run with the
    checkpoint's chunk size.
    """
    from .envs import EnvConfig

    cfg = EvalConfig(**unit.eval)
    method = unit.method_spec()
    env_config = EnvConfig(task=unit.task, condition=unit.condition, **unit.env)
    horizon = int(checkpoint_document(unit.checkpoint)["policy_config"]["chunk_size"])
    method.check_chunk_size(horizon)
    return episode_fingerprint(
        checkpoint=unit.checkpoint,
        chunk_policy={"tail": method.variance_tail or cfg.tail, "batch_block": POLICY_BATCH_BLOCK,
                      **_weak_fingerprint(method, unit.checkpoint)},
        task=env_config.task,
        condition=env_config.condition,
        method=method.name,
        strategy=method.strategy(horizon),
        eval_config={k: v for k, v in dataclasses.asdict(cfg).items() if k not in BATCHING_FIELDS},
        env_config=env_config.to_dict(),
        train_seed=unit.train_seed,
    )


def _write_episode(path: Path, record: dict[str, Any]) -> None:
    """Append one record; an OSError (disk full, permission denied) names the file it could not write."""
    try:
        write_episodes(path, [record])
    except OSError as err:
        if err.filename is not None:
            raise
        raise OSError(err.errno, err.strerror or str(err), str(path)) from err


def _seeds_for(method: MethodSpec, unit: WorkUnit) -> WorkUnit:
    """The unit restricted to the first ``Needs.max_seeds`` seeds the method declares (e.g.
    ``oracle-hindsight-k<K>``), else as is."""
    limit = method.needs.max_seeds
    if limit is None or len(unit.seeds) <= limit:
        return unit
    return dataclasses.replace(unit, seeds=tuple(unit.seeds[:limit]))


def _weak_dir(checkpoint: str) -> Path:
    """``<checkpoint>/weak``, the weak policy a method may declare (BID's forward contrast; TrainConfig.weak_checkpoint_at)."""
    weak_dir = Path(checkpoint) / "weak"  # dvac.bench.train.WEAK_CHECKPOINT_DIR (not imported: no torch here)
    if not (weak_dir / "config.json").is_file():
        raise ValueError(f"methods that need a weak policy (the forward-contrast BID) need a weak checkpoint at "
                         f"{weak_dir}: train with TrainConfig.weak_checkpoint_at (e.g. the preset's "
                         "train={'weak_checkpoint_at': 0.2})")
    return weak_dir


def _weak_fingerprint(method: MethodSpec, checkpoint: str) -> dict[str, Any]:
    """The weak weights' hash for methods that use them (the final weights do not tell which weak ones)."""
    if not method.needs.weak_policy:
        return {}
    return {"weak_weights_sha256": weights_sha256(_weak_dir(checkpoint))}


def _weak_policy(checkpoint: str, num_steps: int, tail: int) -> Any:
    """The weak chunk policy, evaluated exactly like the strong one (same M, L and batch blocks)."""
    from .policy import FlowChunkPolicy, load_checkpoint

    return FlowChunkPolicy(load_checkpoint(_weak_dir(checkpoint)), num_steps=num_steps, tail=tail,
                           batch_block=POLICY_BATCH_BLOCK)


def _task_index(checkpoint: str, task: str, num_tasks: int) -> int | None:
    """The task id a multi-task checkpoint was trained with (its stored task names), None if single-task."""
    if num_tasks <= 1:
        return None
    from .policy import checkpoint_tasks

    tasks = checkpoint_tasks(checkpoint)
    if not tasks or task not in tasks:
        raise ValueError(f"checkpoint {checkpoint} is multi-task but does not list task {task!r} (tasks={tasks})")
    return list(tasks).index(task)
