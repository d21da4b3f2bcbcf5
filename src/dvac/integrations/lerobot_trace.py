"""Traces of ``lerobot-eval`` runs: decisions logged by the policy, joined afterwards to LeRobot's per-episode results.

Under ``lerobot-eval`` the policy never learns whether an episode succeeded (LeRobot computes success from
the env's ``info`` after the rollout and keeps it to itself), and :class:`dvac.recording.TraceRecorder`
needs it for every episode. Success values are never guessed, so recording takes two steps:

1. ``--policy.dvac_trace_dir=DIR`` (a ``lerobot_policy_dvac`` config field): the policy writes every
   DVAC decision to ``DIR/decisions.jsonl`` as it happens (appended, fsynced), numbered by rollout
   (one ``rollout()`` = one batch of environments, started by LeRobot's ``policy.reset()``), plus the
   number of control steps each environment took when the rollout ends (at the next ``reset()``, or at
   the process's normal exit for the last one). ``DIR/lerobot_trace.json`` says what was recorded.
2. ``dvac import-lerobot DIR OUTPUT_DIR/eval_info.json`` (:func:`import_lerobot_eval`): joins the decisions
   to the successes of ``lerobot-eval``'s own ``eval_info.json`` and writes a TraceRecorder trace
   (default ``DIR/trace``) that ``dvac analyze`` / ``dvac calibrate`` read.

How episodes are matched, and what is refused. ``eval_policy`` runs ``ceil(n_episodes / B)`` rollouts of B
environments per task and numbers episodes batch by batch (episode i = rollout i // B, environment i % B;
the surplus of the last batch is discarded, as LeRobot does). ``lerobot-eval``'s ``eval_info.json`` keeps
per task, in order, the list ``metrics.successes`` (and sum/max rewards), without seeds or episode ids;
``eval_policy``'s own return value (``per_episode`` with ``episode_ix``, ``seed``, ``success``) is read too.
The join refuses (ValueError naming the counts): a rollout whose end was not logged (the run did not end
normally), rollouts that do not all have the same B environments each with its own decisions, a number
of rollouts other than the tasks' ``ceil(n / B)`` sum, ``per_episode`` ids out of order, and an output unit
that already holds episodes. Seeds cannot be checked against ``lerobot-eval``'s file, which has none;
they are kept (``lerobot_seed``) when ``per_episode`` gives them.

Episode length: LeRobot steps every environment of a rollout until all are done (``rollout()``), and
``eval_info.json`` does not say when each one finished; an episode's ``steps`` is therefore the number of
control steps its environment was stepped in its rollout (the policy's own count), and its calls include
those made after the environment was done (``steps_counted: "rollout"`` in each record).

NumPy and the standard library only (``dvac import-lerobot`` runs without LeRobot).
"""

from __future__ import annotations

import atexit
import json
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..execution.protocol import DecisionRecord
from ..records import append_jsonl, atomic_write_json, file_sha256, package_versions, read_jsonl
from ..rule import DVACConfig

__all__ = ["DecisionLog", "import_lerobot_eval", "DECISIONS_FILE", "HEADER_FILE"]

DECISIONS_FILE = "decisions.jsonl"
HEADER_FILE = "lerobot_trace.json"
_KIND = "lerobot-decisions"
_VERSION = 1


class _TimedPolicy:
    """The executor's chunk policy, timed: the latency and NFE of each ``predict_chunk``."""

    def __init__(self, policy: Any, log: DecisionLog) -> None:
        self.policy = policy
        self._log = log

    def predict_chunk(self, obs: Any) -> Any:
        start = time.perf_counter()
        output = self.policy.predict_chunk(obs)
        self._log._call = (int(getattr(output, "nfe", 0) or 0), start)
        return output

    def __getattr__(self, name: str) -> Any:  # chunk_size, action_dim, static, ...
        if name.startswith("__") or name in ("policy", "_log"):
            raise AttributeError(name)
        return getattr(self.policy, name)


class DecisionLog:
    """Append each DVAC decision of a LeRobot policy to ``directory``, success unknown (see the module doc).

    ``attach(executor)`` (what :class:`dvac.integrations.DVACLeRobotPolicy` does with its ``recorder``)
    hooks the executor's decisions; :meth:`end_rollout` closes a rollout with each environment's steps.
    One run per directory: a directory that already holds decisions is refused.
    """

    def __init__(self, directory: str | os.PathLike[str], *, policy_type: str, rule: DVACConfig,
                 config: Mapping[str, Any] | None = None) -> None:
        """
        Args:
            directory: where ``decisions.jsonl`` and ``lerobot_trace.json`` go (created).
            policy_type: the LeRobot policy type (``dvac_smolvla`` ...): the imported unit's method name.
            rule: the DVAC rule deciding N_exec online (its config is the trace's strategy).
            config: other JSON values to keep (checkpoint, chunk size ...).
        """
        self.directory = Path(directory)
        if not isinstance(rule, DVACConfig):
            raise ValueError(f"rule must be a dvac.DVACConfig, got {type(rule).__name__}")
        if not isinstance(policy_type, str) or not policy_type:
            raise ValueError(f"policy_type must be a non-empty string, got policy_type={policy_type!r}")
        self.path = self.directory / DECISIONS_FILE
        if self.path.exists() and self.path.stat().st_size > 0:
            raise ValueError(f"dvac_trace_dir={str(self.directory)!r} already holds the decisions of a run "
                             f"({self.path}): give each lerobot-eval run its own dvac_trace_dir")
        self.directory.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.directory / HEADER_FILE, {
            "kind": _KIND, "version": _VERSION, "policy_type": policy_type,
            "strategy": {"kind": "dvac", **rule.to_dict()}, "config": dict(config or {}),
            "versions": package_versions(["dvac"]),
        })
        self.rollout = 0
        self._decisions = 0  # in the current rollout
        self._executor: Any = None
        self._call: tuple[int, float] | None = None
        self._latency: float | None = None
        self._exit_hook = False

    def attach(self, executor: Any) -> Any:
        """Log every decision of ``executor`` (its ``on_decision`` hook; an existing hook still runs)."""
        if not isinstance(executor.policy, _TimedPolicy):
            executor.policy = _TimedPolicy(executor.policy, self)
        previous = executor.on_decision

        def on_decision(record: DecisionRecord) -> None:
            self.on_decision(record)
            if previous is not None:
                previous(record)

        executor.on_decision = on_decision
        self._executor = executor
        if not self._exit_hook:
            atexit.register(self._at_exit)  # lerobot-eval never resets the policy after its last rollout
            self._exit_hook = True
        return executor

    def on_decision(self, record: DecisionRecord) -> None:
        if record.variance is None or record.v_total is None:
            raise ValueError("a trace needs the denoising variance of every call: the policy returned none")
        nfe, started = self._call if self._call is not None else (0, None)
        if started is not None:  # one latency per policy call, measured at its first decision
            self._latency = time.perf_counter() - started
            self._call = (nfe, None)
        append_jsonl(self.path, [{
            "rollout": self.rollout, "env_id": int(record.env_id), "call_index": int(record.call_index),
            "step": int(record.step), "n_exec": int(record.n_exec), "tau": record.tau,
            "v_total": float(record.v_total), "variance": [float(v) for v in record.variance],
            "adopted": bool(record.adopted), "offset": int(record.offset), "nfe": nfe, "latency_s": self._latency,
        }])
        self._decisions += 1

    def _at_exit(self) -> None:
        if self.directory.is_dir():  # a directory removed meanwhile (a test's) is not recreated
            self.end_rollout()

    def end_rollout(self) -> None:
        """Close the current rollout (no-op when it made no decision): log each environment's step count."""
        if self._decisions == 0 or self._executor is None:
            return
        append_jsonl(self.path, [{"end_rollout": self.rollout,
                                  "steps": [int(s) for s in self._executor.steps]}])
        self.rollout += 1
        self._decisions = 0


# ----------------------------------------------------------------------------------------------- the join
def _eval_tasks(info: Any, source: str) -> list[dict[str, Any]]:
    """[{name, successes, seeds}] per task, in eval order, from eval_info.json or eval_policy's return."""
    if not isinstance(info, Mapping):
        raise ValueError(f"{source}: expected a JSON object (lerobot-eval's eval_info.json), got {type(info).__name__}")
    if "per_episode" in info:  # eval_policy's own return value
        episodes = info["per_episode"]
        ids = [e.get("episode_ix") for e in episodes]
        if ids != list(range(len(episodes))):
            raise ValueError(f"{source}: per_episode's episode_ix must be 0..{len(episodes) - 1} in order, got {ids[:10]}")
        return [{"name": "task", "successes": [e["success"] for e in episodes],
                 "seeds": [e.get("seed") for e in episodes]}]
    tasks = info.get("per_task")
    if not isinstance(tasks, list) or not tasks:
        raise ValueError(f"{source}: no 'per_task' list (nor 'per_episode'): not an eval_info.json of lerobot-eval")
    out = []
    for i, task in enumerate(tasks):
        successes = task.get("metrics", {}).get("successes") if isinstance(task, Mapping) else None
        if not isinstance(successes, list):
            raise ValueError(f"{source}: per_task[{i}] has no metrics.successes list")
        name = f"{task.get('task_group', 'task')}-{task.get('task_id', i)}".replace("/", "-").replace("__", "_")
        out.append({"name": name, "successes": successes, "seeds": [None] * len(successes)})
    return out


def _rollouts(lines: list[dict[str, Any]], source: Path) -> list[dict[str, Any]]:
    """[{steps: [B], calls: {env_id: [decision lines]}}] per rollout, checked complete and of one B."""
    rollouts: dict[int, dict[str, Any]] = {}
    for line in lines:
        if "end_rollout" in line:
            rollouts.setdefault(int(line["end_rollout"]), {"calls": {}})["steps"] = line["steps"]
        else:
            entry = rollouts.setdefault(int(line["rollout"]), {"calls": {}})
            entry["calls"].setdefault(int(line["env_id"]), []).append(line)
    if sorted(rollouts) != list(range(len(rollouts))):
        raise ValueError(f"{source}: rollouts {sorted(rollouts)} are not numbered 0..{len(rollouts) - 1}")
    ordered = [rollouts[r] for r in range(len(rollouts))]
    for r, rollout in enumerate(ordered):
        if "steps" not in rollout:
            raise ValueError(f"{source}: rollout {r} has decisions but no end (the run did not end normally): "
                             f"its episode lengths are unknown; run lerobot-eval again into a fresh dvac_trace_dir")
    sizes = {len(rollout["steps"]) for rollout in ordered}
    if len(sizes) > 1:
        raise ValueError(f"{source}: the rollouts have different numbers of environments {sorted(sizes)}; "
                         f"lerobot-eval runs every batch with --eval.batch_size environments")
    for r, rollout in enumerate(ordered):
        b = len(rollout["steps"])
        if sorted(rollout["calls"]) != list(range(b)):
            raise ValueError(f"{source}: rollout {r} has decisions of environments {sorted(rollout['calls'])}, "
                             f"expected every one of 0..{b - 1} (each queries the policy at its first step)")
    return ordered


def import_lerobot_eval(decisions_dir: str | os.PathLike[str], eval_info: str | os.PathLike[str],
                        out_dir: str | os.PathLike[str] | None = None, *, condition: str = "lerobot-eval") -> Path:
    """Join a ``dvac_trace_dir`` to ``lerobot-eval``'s ``eval_info.json``; write a TraceRecorder trace.

    One unit per task of the eval, named ``(task, condition, policy type)``; each episode's ``success`` is
    LeRobot's, its decisions the policy's (see the module doc for the matching and what is refused).

    Returns:
        The trace directory written (default ``decisions_dir/trace``).
    """
    from ..recording import TraceRecorder
    from ..rundir import UnitKey, episodes_path

    decisions_dir, eval_info = Path(decisions_dir), Path(eval_info)
    out = decisions_dir / "trace" if out_dir is None else Path(out_dir)
    try:
        header = json.loads((decisions_dir / HEADER_FILE).read_text())
    except FileNotFoundError:
        raise ValueError(f"{decisions_dir} holds no {HEADER_FILE}: not a dvac_trace_dir of a lerobot_policy_dvac "
                         f"policy") from None
    if header.get("kind") != _KIND or header.get("version") != _VERSION:
        raise ValueError(f"{decisions_dir / HEADER_FILE}: kind {header.get('kind')!r} version {header.get('version')!r}, "
                         f"expected {_KIND!r} version {_VERSION}")
    tasks = _eval_tasks(json.loads(eval_info.read_text()), str(eval_info))
    rollouts = _rollouts(read_jsonl(decisions_dir / DECISIONS_FILE), decisions_dir / DECISIONS_FILE)
    if not rollouts:
        raise ValueError(f"{decisions_dir / DECISIONS_FILE} holds no decision: did the policy run with dvac_trace_dir?")
    b = len(rollouts[0]["steps"])
    needed = [math.ceil(len(t["successes"]) / b) for t in tasks]
    if sum(needed) != len(rollouts):
        counts = [len(t["successes"]) for t in tasks]
        raise ValueError(f"{eval_info} holds {counts} episode(s) per task, which batches of B={b} environments run "
                         f"in {sum(needed)} rollout(s), but {decisions_dir / DECISIONS_FILE} holds {len(rollouts)}: "
                         f"these are not the same run")
    for task in tasks:  # all checked before anything is written
        for i, success in enumerate(task["successes"]):
            if not isinstance(success, bool):
                raise ValueError(f"{eval_info}: task {task['name']!r} episode {i} has success={success!r}, "
                                 f"expected true or false")
    method = str(header["policy_type"])
    config = {"source": "lerobot-eval", "policy_type": method, "eval_info_sha256": file_sha256(eval_info),
              **header.get("config", {})}
    for task in tasks:
        path = episodes_path(out, UnitKey(task["name"], condition, method))
        if path.exists() and path.stat().st_size > 0:
            raise ValueError(f"{path} already holds episodes: this run was imported already (import into another out_dir)")
    first = 0
    for task, count in zip(tasks, needed, strict=True):
        with TraceRecorder(out, task=task["name"], condition=condition, method=method, strategy=header["strategy"],
                           config=config) as recorder:
            for i, success in enumerate(task["successes"]):
                r, env = first + i // b, i % b
                rollout = rollouts[r]
                for line in rollout["calls"][env]:
                    # The recorder's per-call timing, as its own timed policy would have noted it.
                    recorder._call_started, recorder._call_latency = None, line["latency_s"]
                    recorder._call_nfe = int(line["nfe"])
                    recorder.on_decision(DecisionRecord(
                        env_id=env, episode=r, call_index=int(line["call_index"]), step=int(line["step"]),
                        n_exec=int(line["n_exec"]), tau=line["tau"], v_total=float(line["v_total"]),
                        variance=list(line["variance"]), adopted=bool(line["adopted"]), offset=int(line["offset"])))
                seed = task["seeds"][i]
                recorder.end_episode(env, success=success, steps=int(rollout["steps"][env]),
                                     lerobot_episode_ix=i, lerobot_rollout=r, steps_counted="rollout",
                                     **({} if seed is None else {"lerobot_seed": seed}))
        first += count
    return out
