"""The learned replanning gate: a fitted model maps a decision's zero-extra-NFE features to a short or long N.

``gate-<sha8>-c<C>`` (:class:`GateExecutor`): at each query, the features of the new chunk
(:mod:`dvac.execution.features`: its own V(k) profile and planned motion, the executor's own window, the
previous plan's remainder, the step, the previous N_exec) go through a logistic model, p = P("a short N beats
a long one"); the executor runs ``short_n`` actions when p > C, else ``long_n``. C is the cost knob: a higher
C replans less often (C = 1 never takes the short arm, C = 0 almost always), so sweeping it draws the gate's
own cost curve, as alpha does for DVAC.

The gate sees only what a deployed policy has: its ``act`` gets observations, its ``_plan`` the policy's
chunk output, and its state is the executor's own (no simulator handle, no look-ahead, no future). The
fitted model is an *artifact* of plain numbers (:class:`GateModel`: feature names, scaling, coefficients,
intercept, the two arms, the provenance of its fit; JSON, no pickle), so deploying it needs NumPy only. The
artifact's SHA-256 names the method (its first 8 hex digits) and goes, whole, into every episode's strategy
and so into its fingerprint.

``gate-<sha8>-loto-c<C>`` is the *leave-one-task-out* form: sha8 names the artifact fitted on every labelled
task (``dvac fit-gate --leave-one-task-out`` writes it beside one artifact per left-out task, each recording
the all-task artifact's SHA-256); on a case of task T it runs the artifact of that fit that never saw T: the
one fitted without T, or the all-task artifact itself where T was never labelled
(:func:`held_out_artifact`). One method name spans the cases, so a run reports and pools it like any method,
while each unit carries, runs and fingerprints its own case's artifact (``GateConfig.artifact``).

One :class:`GateFamily` is registered (``dvac.execution.registry.ARTIFACT_FAMILIES``): it parses any
``gate-<sha8>-c<C>`` name by its syntax alone (a preset, a unit key, a recorded run need no artifact), and
looks the artifact up among those *loaded* into the process only when it describes, checks or builds the
strategy. Artifacts are loaded by content: :func:`register_gate` (a file, in-process), the gate store
(:mod:`dvac.execution.gate_store`: ``--gates DIR`` and ``RUN_DIR/gates``), or the document a work unit
carries to its worker. Two different artifacts under the same 8 hex digits are refused, so a method name
means one artifact in a process. ``dvac fit-gate`` (:mod:`dvac.bench.gate_fit`) writes the artifacts.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._array import to_numpy
from .._validate import require_float, require_int
from .base import ChunkExecutor, ChunkOutput, ChunkPolicy, DecisionRecord, Plan
from .context import DEPLOYABLE, BuildContext, Needs
from .features import FEATURE_NAMES, FeatureConfig, FeatureTracker, previous_remainders
from .naming import NUMBER, format_number

__all__ = ["GATE_FORMAT", "GATE_NAME", "GATES", "GateModel", "GateConfig", "GateExecutor", "GateFamily", "gate_family",
           "register_gate", "artifact_sha256", "held_out_artifact", "holds_out", "ALL_TASKS_KEY"]

GATE_FORMAT = "dvac-gate/1"
"""The artifact's ``format`` field (the loader refuses any other)."""

GATE_NAME = re.compile(rf"^gate-([0-9a-f]{{8}})(-loto)?-c({NUMBER})$")
"""A gate method's name: ``gate-<the artifact's first 8 hex digits of SHA-256>[-loto]-c<C>`` (groups: sha8,
the leave-one-task-out marker or None, C)."""

ALL_TASKS_KEY = "all_tasks_artifact_sha256"
"""The provenance field of a leave-one-task-out artifact: the SHA-256 of the all-task artifact of its fit."""


def artifact_sha256(document: Mapping[str, Any]) -> str:
    """Hex SHA-256 of an artifact document's canonical JSON (sorted keys, no whitespace)."""
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True, eq=False)
class GateModel:
    """A fitted gate: p = sigmoid(intercept + coef . (x - mean) / scale) over the named features."""

    feature_names: tuple[str, ...]
    """The features it reads, each one of :data:`~dvac.execution.features.FEATURE_NAMES` (F of them)."""
    mean: np.ndarray
    """float64 (F,) feature centring."""
    scale: np.ndarray
    """float64 (F,) feature scaling (> 0)."""
    coef: np.ndarray
    """float64 (F,) logistic coefficients on the scaled features."""
    intercept: float
    """Logistic intercept."""
    short_n: int
    """N executed when the gate fires (p > C)."""
    long_n: int
    """N executed otherwise (> short_n)."""
    feature_config: FeatureConfig = field(default_factory=FeatureConfig)
    """How the features read a chunk (the labelling run's)."""
    provenance: Mapping[str, Any] = field(default_factory=dict)
    """Training run fingerprint, decisions, tasks (left-out task), library and version, label definition."""

    def __post_init__(self) -> None:
        names = tuple(self.feature_names)
        unknown = [n for n in names if n not in FEATURE_NAMES]
        if not names or unknown or len(set(names)) != len(names):
            raise ValueError(f"feature_names must be distinct names from {FEATURE_NAMES}, got {list(names)}")
        object.__setattr__(self, "feature_names", names)
        for name in ("mean", "scale", "coef"):
            value = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if value.shape != (len(names),) or not np.isfinite(value).all():
                raise ValueError(f"{name} must be {len(names)} finite numbers (one per feature), got {value.tolist()}")
            object.__setattr__(self, name, value)
        if (self.scale <= 0).any():
            raise ValueError(f"scale must be > 0, got scale={self.scale.tolist()}")
        object.__setattr__(self, "intercept", require_float("intercept", self.intercept))
        require_int("short_n", self.short_n, low=1)
        require_int("long_n", self.long_n, low=self.short_n + 1)
        if not isinstance(self.feature_config, FeatureConfig):
            raise ValueError(f"feature_config must be a FeatureConfig, got {type(self.feature_config).__name__}")
        object.__setattr__(self, "_columns", np.array([FEATURE_NAMES.index(n) for n in names]))

    def probability(self, features: np.ndarray) -> np.ndarray:
        """(b,) p for features (b, len(FEATURE_NAMES)) in :data:`FEATURE_NAMES` order."""
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != len(FEATURE_NAMES):
            raise ValueError(f"features must be (b, {len(FEATURE_NAMES)}), got {x.shape}")
        z = self.intercept + ((x[:, self._columns] - self.mean) / self.scale) @ self.coef
        return 1.0 / (1.0 + np.exp(-np.clip(z, -500.0, 500.0)))

    def to_document(self) -> dict[str, Any]:
        """The artifact's JSON form (what :meth:`from_document` reads and :func:`artifact_sha256` hashes)."""
        return {"format": GATE_FORMAT, "feature_names": list(self.feature_names), "mean": self.mean.tolist(),
                "scale": self.scale.tolist(), "coef": self.coef.tolist(), "intercept": self.intercept,
                "short_n": int(self.short_n), "long_n": int(self.long_n),
                "feature_config": self.feature_config.to_dict(), "provenance": dict(self.provenance)}

    @property
    def sha256(self) -> str:
        """Hex SHA-256 of :meth:`to_document` (the canonical form: what names the method)."""
        return artifact_sha256(self.to_document())

    def method_name(self, cost: float) -> str:
        """The method that runs this artifact with cost knob C = ``cost``: ``gate-<sha8>-c<C>``."""
        return f"gate-{self.sha256[:8]}-c{format_number(require_float('cost', cost, low=0.0, high=1.0))}"

    @classmethod
    def from_document(cls, document: Mapping[str, Any], *, where: str = "gate artifact") -> GateModel:
        if not isinstance(document, Mapping) or document.get("format") != GATE_FORMAT:
            got = document.get("format") if isinstance(document, Mapping) else type(document).__name__
            raise ValueError(f"{where}: format must be {GATE_FORMAT!r}, got {got!r}")
        keys = ("feature_names", "mean", "scale", "coef", "intercept", "short_n", "long_n", "feature_config")
        missing = [k for k in keys if k not in document]
        if missing:
            raise ValueError(f"{where}: lacks field(s) {missing}")
        return cls(feature_names=tuple(document["feature_names"]), mean=document["mean"], scale=document["scale"],
                   coef=document["coef"], intercept=document["intercept"], short_n=document["short_n"],
                   long_n=document["long_n"], feature_config=FeatureConfig(**document["feature_config"]),
                   provenance=dict(document.get("provenance") or {}))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> GateModel:
        """Read an artifact written by ``dvac fit-gate`` (JSON; ValueError naming the file when it is not one)."""
        path = Path(path)
        try:
            document = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"gate artifact {str(path)!r} cannot be read as JSON: {err}") from err
        return cls.from_document(document, where=str(path))


class GateExecutor(ChunkExecutor):
    """Run ``short_n`` actions when the gate's p > cost, else ``long_n`` (see the module docstring)."""

    counts_actions = True

    def __init__(self, policy: ChunkPolicy, model: GateModel, cost: float, *, num_envs: int = 1, record: bool = False,
                 on_decision: Callable[[DecisionRecord], None] | None = None) -> None:
        if not isinstance(model, GateModel):
            raise ValueError(f"model must be a GateModel, got {type(model).__name__}")
        super().__init__(policy, num_envs=num_envs, record=record, on_decision=on_decision)
        self.model = model
        self.cost = require_float("cost", cost, low=0.0, high=1.0)
        self.tracker = FeatureTracker(num_envs, model.feature_config)

    def _check_latency(self, d: int, horizon: int | None) -> None:
        if d:
            raise ValueError(f"the gate was fitted on decisions without inference delay, got latency={d}")

    def _plan(self, output: ChunkOutput, variance: Any, env_ids: np.ndarray) -> Plan:
        if variance is None:
            raise ValueError("the gate needs the policy's denoising variance (ChunkOutput.variance or estimates)")
        actions = np.asarray(to_numpy(output.actions))
        horizon = actions.shape[1]
        if self.model.long_n > horizon:
            raise ValueError(f"the gate's long_n={self.model.long_n} exceeds the chunk size H={horizon}")
        features = self.tracker.features(actions, np.asarray(to_numpy(variance)), env_ids,
                                         previous_remainders(self, env_ids), self.steps[env_ids])
        p = self.model.probability(features)
        n_exec = np.where(p > self.cost, self.model.short_n, self.model.long_n).astype(np.int64)
        self.tracker.commit(env_ids, n_exec)
        return Plan(n_exec=n_exec, signals={"gate_p": p.tolist()})

    def _reset_strategy(self, env_ids: np.ndarray) -> None:
        self.tracker.reset(env_ids)

    def __repr__(self) -> str:
        return f"GateExecutor(gate {self.model.sha256[:8]}, cost={self.cost}, num_envs={self.num_envs})"


@dataclass(frozen=True)
class GateConfig:
    """One gate method: the artifact (by its hash) and the cost knob."""

    sha8: str
    """The artifact's first 8 hex digits of SHA-256 (lower case); with ``loto``, the all-task artifact's."""
    cost: float
    """C in [0, 1]: the short arm runs when p > C."""
    loto: bool = False
    """Leave-one-task-out (``-loto``): run, on each case, the artifact of sha8's fit that never saw its task."""
    artifact: str | None = None
    """With ``loto``: the first 8 hex digits of the artifact this unit runs (its case's held-out one), set per
    unit from what it carries (``WorkUnit.method_spec``); not part of the name. None: not resolved yet (such a
    config names the method but neither describes nor builds it)."""

    def __post_init__(self) -> None:
        for name in ("sha8", "artifact"):
            value = getattr(self, name)
            if (name == "sha8" or value is not None) and (
                    not isinstance(value, str) or not re.fullmatch(r"[0-9a-f]{8}", value)):
                raise ValueError(f"{name} must be 8 lower-case hex digits, got {name}={value!r}")
        require_float("cost", self.cost, low=0.0, high=1.0)
        if not isinstance(self.loto, bool):
            raise ValueError(f"loto must be a bool, got loto={self.loto!r}")
        if self.artifact is not None and not self.loto:
            raise ValueError(f"artifact is set only for a -loto gate, got artifact={self.artifact!r} with loto=False")

    def run_sha8(self) -> str:
        """The 8 hex digits of the artifact the method runs; ValueError for a -loto gate not yet resolved."""
        if not self.loto:
            return self.sha8
        if self.artifact is None:
            raise ValueError(f"gate-{self.sha8}-loto runs a different artifact on each task: resolve it for the "
                             "unit's task first (dvac.execution.gate.held_out_artifact; WorkUnit.method_spec does)")
        return self.artifact


def holds_out(model: GateModel, task: str) -> bool:
    """Whether ``model`` is the artifact a ``-loto`` gate runs on ``task`` within its fit: the one fitted without
    ``task``, or, where ``task`` was never labelled, the all-task artifact."""
    left_out = model.provenance.get("left_out_task")
    return left_out == task if left_out is not None else task not in list(model.provenance.get("tasks") or [])


def held_out_artifact(all_tasks: GateModel, task: str, loaded: Iterable[GateModel]) -> GateModel:
    """The artifact of ``all_tasks``'s fit that never saw ``task``: ``all_tasks`` itself when ``task`` is not
    among its training tasks, else the one of ``loaded`` whose provenance names ``all_tasks``
    (:data:`ALL_TASKS_KEY`) and leaves out ``task``.

    Raises ValueError, naming the task and the fit, when it is a training task and no such artifact is loaded,
    or when ``all_tasks`` is itself a leave-one-task-out artifact.
    """
    if all_tasks.provenance.get("left_out_task") is not None:
        raise ValueError(f"gate {all_tasks.sha256[:8]} leaves out task {all_tasks.provenance['left_out_task']!r}: "
                         "a -loto method names the artifact fitted on every task (dvac fit-gate's gate.json)")
    if holds_out(all_tasks, task):
        return all_tasks
    for model in loaded:
        if model.provenance.get(ALL_TASKS_KEY) == all_tasks.sha256 and holds_out(model, task):
            return model
    raise ValueError(f"no leave-one-task-out artifact of gate {all_tasks.sha256[:8]} leaves out task {task!r} "
                     f"(its tasks: {list(all_tasks.provenance.get('tasks') or [])}): fit with dvac fit-gate "
                     "--leave-one-task-out and give its directory with --gates DIR")


class GateFamily:
    """``gate-<sha8>-c<C>``: names parse by their syntax; the artifacts are those :meth:`add` loaded.

    ``GateFamily(model, ...)`` holds the given artifacts (a family of one's own, e.g. in a test); the
    registered one (:func:`gate_family`) holds what the process loaded.
    """

    kind = "gate"
    role = DEPLOYABLE
    examples = ("gate-1a2b3c4d-c0.5", "gate-1a2b3c4d-loto-c0.5")
    syntax = ("'gate-<sha8>-c<C>' (a learned gate: the artifact whose SHA-256 starts with sha8, found by content "
              "with --gates DIR or in RUN_DIR/gates; cost knob C in [0, 1]; 'gate-<sha8>-loto-c<C>': on each "
              "task, the artifact of sha8's fit that left that task out)")

    def __init__(self, *models: GateModel) -> None:
        self._models: dict[str, GateModel] = {}
        for model in models:
            self.add(model)

    def add(self, model: GateModel) -> GateModel:
        """Load ``model``; returns the loaded artifact (the same one if it was loaded already).

        Raises ValueError when a different artifact with the same first 8 hex digits is loaded: a method
        name must mean one artifact.
        """
        if not isinstance(model, GateModel):
            raise ValueError(f"model must be a GateModel, got {type(model).__name__}")
        sha256 = model.sha256
        known = self._models.get(sha256[:8])
        if known is None:
            self._models[sha256[:8]] = model
            return model
        if known.sha256 != sha256:
            raise ValueError(f"two different gate artifacts share the first 8 hex digits {sha256[:8]}: "
                             f"sha256 {known.sha256} (loaded) and {sha256}; a method name must mean one artifact")
        return known

    def model(self, sha8: str) -> GateModel:
        """The loaded artifact whose SHA-256 starts with ``sha8``; ValueError naming it when none is."""
        model = self._models.get(sha8)
        if model is None:
            loaded = sorted(self._models) or "none"
            raise ValueError(f"gate artifact {sha8} is not loaded in this process (loaded: {loaded}): give the "
                             "directory that holds it with --gates DIR (dvac.execution.gate_store.resolve_gates), "
                             "or load it with dvac.execution.gate.register_gate(path)")
        return model

    @property
    def models(self) -> dict[str, GateModel]:
        """sha8 -> the loaded artifact (a copy)."""
        return dict(self._models)

    def parse(self, name: str) -> GateConfig | None:
        m = GATE_NAME.match(name)
        if not m:
            return None
        return GateConfig(sha8=m.group(1), cost=float(m.group(3)), loto=m.group(2) is not None)

    def name(self, config: GateConfig) -> str:
        return f"gate-{config.sha8}{'-loto' if config.loto else ''}-c{format_number(config.cost)}"

    def strategy(self, config: GateConfig, chunk_size: int) -> dict[str, Any]:
        """The whole artifact the unit runs goes into the record (and so into the episode fingerprint), with its
        hash; a -loto gate's also names the all-task artifact and the task left out."""
        model = self.model(config.run_sha8())
        strategy = {"kind": self.kind, "cost": config.cost, "artifact_sha256": model.sha256,
                    "artifact": model.to_document()}
        if config.loto:  # read from the artifact itself: a worker loads only what its unit carries
            strategy["loto"] = {"all_tasks_artifact_sha256": model.provenance.get(ALL_TASKS_KEY, model.sha256),
                                "left_out_task": model.provenance.get("left_out_task")}
        return strategy

    def check(self, config: GateConfig, chunk_size: int) -> None:
        model = self.model(config.sha8 if config.artifact is None else config.artifact)
        if model.long_n > chunk_size:
            raise ValueError(f"method {self.name(config)!r} runs long_n={model.long_n} > the policy's chunk "
                             f"size H={chunk_size}")

    def needs(self, config: GateConfig) -> Needs:
        """Nothing beyond the policy: no simulator, no extra samples."""
        return Needs()

    def build(self, config: GateConfig, policy: ChunkPolicy, context: BuildContext) -> ChunkExecutor:
        return GateExecutor(policy, self.model(config.run_sha8()), config.cost, num_envs=context.num_envs,
                            record=context.record)


GATES = GateFamily()
"""The registered gate family (``dvac.execution.registry.ARTIFACT_FAMILIES``): what the process loaded."""


def gate_family() -> GateFamily:
    """The registered gate family (the one :func:`dvac.execution.parse_method` hands ``gate-...`` names to)."""
    return GATES


def register_gate(path: str | os.PathLike[str] | GateModel) -> GateModel:
    """Load the artifact at ``path`` (or a :class:`GateModel`) into the process, so that its
    ``gate-<sha8>-c<C>`` methods run here; returns the loaded model. Raises ValueError for a file that is
    not an artifact, or a different artifact under the same 8 hex digits already loaded."""
    model = path if isinstance(path, GateModel) else GateModel.load(path)
    return gate_family().add(model)
