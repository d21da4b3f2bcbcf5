"""Named benchmark configurations: smoke (the tests' end-to-end run), quick (`make bench`), peers, perturb, full.

A :class:`BenchPreset` is the whole recipe of a run (cases, demonstrations, policy and training overrides,
episodes, methods, step limits); every field is recorded in ``run.json``.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field
from typing import Any

from dvac._validate import require_bool, require_float, require_int
from dvac.execution import default_methods, parse_method

__all__ = ["BenchPreset", "PRESETS", "get_preset", "DENSE_FIXED", "PEER_METHODS", "SAMPLING_PEER_METHODS"]

DENSE_FIXED = (1, 2, 3, 4, 5, 6, 8, 10, 12, 14, 16)
"""The dense fixed-horizon frontier: a sparse one (powers of two) manufactures gaps (fixed-10/12 fall well off
the line between fixed-8 and fixed-16)."""

PEER_METHODS = (
    "te-m0.01",  # temporal ensembling, LeRobot's ACT coefficient
    "te-m0",
    # the null model at several means, and a range of lengths
    "random-mean2", "random-mean4", "random-mean6", "random-mean8", "random-mean10", "random-mean12", "random-6-16",
    # the plan's own geometry: MetaWorld actions are end-effector displacements, so ||a_k[:3]|| is the speed
    "speed-min", "speed-thr0.1", "speed-thr0.3",
    "disagree-eps0.1", "disagree-eps0.3", "disagree-s4-eps0.1", "disagree-s4-eps0.3",
    "dvac-alpha2-hyst2", "dvac-alpha2-smooth3", "dvac-q0.9", "dvac-z2", "dvac-alpha2-grip", "dvac-alpha2-nogrip",
)
"""The single-sample peers of DVAC (families in :data:`dvac.execution.registry.FAMILIES`): no extra NFE."""

SAMPLING_PEER_METHODS = (
    "spread-S4-tau0.01", "spread-S4-alpha2", "spread-S4-elbow", "bid-N4-n4", "bid-N4-n4-fwd",
    "oracle-shadow-eps0.05", "oracle-hindsight-k10",
)
"""Multi-sample peers and the oracles (S x NFE, a query every step, or simulated look-aheads). bid-N4-n4-fwd
needs the weak checkpoint (``train={"weak_checkpoint_at": ...}``); oracle-hindsight-k10 runs on the first 10
layout seeds of each case only, as its simulated look-aheads make an episode several times dearer than fixed-4's."""

SMOKE_PEERS = (
    "te-m0.01", "random-mean4", "speed-min", "disagree-s4-eps0.1", "dvac-alpha2-hyst2", "spread-S4-alpha2",
    "bid-N4-n4-fwd", "oracle-shadow-eps0.05", "oracle-hindsight-h16-k1",
)
"""One method of each peer family, for the smoke preset."""

DEMO_SEED_STRIDE = 1000
"""The layout seeds of two tasks' demonstrations are this far apart (the attempts of one task stay below it)."""


def named_demo_seed(task: str) -> int:
    """The demonstrations' first layout seed of a task outside a preset: fixed by the task's name alone, in
    [100,000, 400,000) on the stride (above any position's seed, below the labelling and evaluation seeds)."""
    return DEMO_SEED_STRIDE * (100 + zlib.crc32(task.encode()) % 300)


MULTIMODAL_TASKS = ("push-v3", "pick-place-v3", "reach-v3", "assembly-v3", "sweep-into-v3")
"""The multimodal presets' tasks: those of the quick tasks and of the tasks where a route is chosen on a transport
leg (a free reach; carrying the wrench to the peg; sweeping the puck into the hole) on which every mode of K = 2
and K = 3 succeeds on >= 90 % of 30 layouts under the collection's DART noise. Left out, measured: peg-insert-side
(right detour 22/30), hammer (left detour 18/30), basketball (left 22/30, right 18/30), bin-picking (left 24/30,
right 19/30) and push-back (left 20/30, right 22/30) (README, "Multimodal demonstrations")."""

MULTIMODAL_METHODS = (
    *(f"fixed-{n}" for n in DENSE_FIXED),
    "dvac-alpha2", "dvac-alpha3",
    "random-mean4", "random-mean12",
    "speed-thr0.3", "dvac-alpha2-smooth3", "spread-S4-elbow", "te-m0.01",
    "oracle-hindsight-k10",
    "bid-N4-n4",
    "disagree-eps0.1", "disagree-eps0.3", "disagree-s4-eps0.1", "disagree-s4-eps0.3",
)
"""Every quick strategy, BID (commit to a coherent mode) and the disagreement rules."""


def _multimodal(name: str, demo_modes: int) -> BenchPreset:
    """The multimodal recipe (the quick recipe on :data:`MULTIMODAL_TASKS`, every case clean) with K modes."""
    return BenchPreset(
        name=name,
        cases=tuple((task, "clean") for task in MULTIMODAL_TASKS),
        demos_per_task=40,
        demo_modes=demo_modes,
        record_hand_path=True,
        train={"steps": 2500},
        episodes=50,
        methods=MULTIMODAL_METHODS,
        max_episode_steps=300,
    )


@dataclass(frozen=True)
class BenchPreset:
    """A whole benchmark configuration. Every field is recorded in ``run.json``."""

    name: str
    """Preset name (smoke, quick, full)."""
    cases: tuple[tuple[str, str], ...]
    """(task, condition) pairs to evaluate; each task gets one policy trained on its demonstrations."""
    demos_per_task: int
    """Successful scripted demonstrations collected per task (failed ones are dropped and counted)."""
    demo_action_noise: float = 0.1
    """DART-style noise std on executed demonstration actions (labels stay clean)."""
    demo_perturb_fraction: float = 0.0
    """Share of recovery demonstrations, ``collect(..., perturb_fraction=...)``: the object displaced as in the
    ``perturbed`` condition (default window and magnitude) and the expert recovering; 0 = none."""
    demo_seeds: tuple[tuple[str, int], ...] = ()
    """(task, seed) pairs: the layout seed of each listed task's first demonstration attempt. A task not listed
    gets 1000 x its position among the cases' tasks, the rule every preset's own runs use; :meth:`with_cases`
    lists every task it keeps, so a run of some of the tasks (``--tasks``) collects the demonstrations the
    whole preset would (see :meth:`demo_seed`)."""
    demo_modes: int = 1
    """K, the expert's modes in the demonstrations, ``collect(..., modes=K)`` (:mod:`dvac.bench.envs.modes`: a
    detour left / right / above on the task's transport leg, drawn per layout seed); 1 = MetaWorld's expert."""
    multitask: bool = False
    """Train one policy over all tasks (conditioned on the task) instead of one per task."""
    policy: dict[str, Any] = field(default_factory=dict)
    """:class:`dvac.bench.policy.PolicyConfig` overrides (chunk_size, width, depth, ...)."""
    train: dict[str, Any] = field(default_factory=dict)
    """:class:`dvac.bench.train.TrainConfig` overrides (steps, batch_size, ...)."""
    train_preset: str = "default"
    """Named TrainConfig preset the overrides apply to."""
    train_seeds: tuple[int, ...] = (0,)
    """Training seeds; each gives its own policy and evaluation (the full preset uses 3)."""
    episodes: int = 50
    """Evaluation episodes per method per case (identical layout seeds for every method)."""
    methods: tuple[str, ...] = tuple(default_methods())
    """Execution strategies (see :func:`dvac.bench.evaluate.parse_method`)."""
    gate_dirs: tuple[str, ...] = ()
    """Directories of gate artifacts (``dvac fit-gate --out``) where ``gate-<sha8>-c<C>`` methods are found by
    content, besides the run directory's own ``gates/`` (:func:`dvac.execution.gate_store.resolve_gates`)."""
    max_episode_steps: int = 300
    """Evaluation step limit (< MetaWorld's 500)."""
    num_envs: int = 8
    """Environments stepped together per work unit."""
    num_steps: int = 10
    """M, Euler steps per policy call."""
    workers: int = 2
    """Parallel evaluation worker processes (the machine has 2 cores)."""
    latency_steps: int = 0
    """d, simulated inference delay in control steps for every method (see ``EvalConfig.latency_steps``)."""
    record_hand_path: bool = False
    """Episode records carry the end-effector path (``EvalConfig.record_hand_path``), from which mode switches
    are counted: on for the multimodal presets and their control, off elsewhere (records stay as they were)."""

    def __post_init__(self) -> None:
        if not self.cases:
            raise ValueError("cases must name at least one (task, condition) pair")
        for name in ("demos_per_task", "episodes", "max_episode_steps", "num_envs", "num_steps"):
            require_int(name, getattr(self, name), low=1)
        require_int("latency_steps", self.latency_steps, low=0)
        require_float("demo_perturb_fraction", self.demo_perturb_fraction, low=0.0, high=1.0)
        self._check_demo_modes()
        self._check_demo_seeds()
        require_bool("record_hand_path", self.record_hand_path)
        for method in self.methods:
            parse_method(method)  # a gate's name by its syntax: its artifact is resolved when a run starts
        if isinstance(self.gate_dirs, str) or not all(isinstance(d, str) and d for d in self.gate_dirs):
            raise ValueError(f"gate_dirs must be a tuple of directory paths, got gate_dirs={self.gate_dirs!r}")
        object.__setattr__(self, "gate_dirs", tuple(self.gate_dirs))
        if not isinstance(self.train_seeds, tuple) or not self.train_seeds:
            raise ValueError(f"train_seeds must be a non-empty tuple of seeds, got train_seeds={self.train_seeds!r}")
        for seed in self.train_seeds:
            require_int("train_seeds", seed, low=0)
        if len(set(self.train_seeds)) != len(self.train_seeds):
            raise ValueError(f"train_seeds must be distinct, got train_seeds={list(self.train_seeds)}")

    def _check_demo_modes(self) -> None:
        from .envs.config import resolve_task
        from .envs.modes import MAX_MODES, MODE_TASKS

        require_int("demo_modes", self.demo_modes, low=1, high=MAX_MODES)
        if self.demo_modes > 1:
            without = [t for t, _ in self.cases if resolve_task(t) not in MODE_TASKS]
            if without:
                raise ValueError(f"demo_modes={self.demo_modes} needs tasks with modes ({sorted(MODE_TASKS)}); "
                                 f"these have none: {without}")

    def _check_demo_seeds(self) -> None:
        if isinstance(self.demo_seeds, str) or not all(
                isinstance(pair, tuple | list) and len(pair) == 2 for pair in self.demo_seeds):
            raise ValueError(f"demo_seeds must be (task, seed) pairs, got demo_seeds={self.demo_seeds!r}")
        pairs = tuple((task, require_int(f"demo_seeds[{task!r}]", seed, low=0)) for task, seed in self.demo_seeds)
        names = [task for task, _ in pairs]
        stray = sorted(set(names) - set(self.tasks))
        if stray or len(set(names)) != len(names):
            raise ValueError(f"demo_seeds must name each of the cases' tasks {list(self.tasks)} at most once, "
                             f"got demo_seeds={[list(p) for p in pairs]}")
        object.__setattr__(self, "demo_seeds", pairs)

    def demo_seed(self, task: str) -> int:
        """The layout seed of ``task``'s first demonstration attempt (``collect(..., seed=...)``): its entry in
        :attr:`demo_seeds`, else 1000 x the task's position among :attr:`tasks`."""
        listed = dict(self.demo_seeds)
        if task in listed:
            return listed[task]
        if task not in self.tasks:
            raise ValueError(f"task={task!r} is not one of the preset's tasks {list(self.tasks)}")
        return DEMO_SEED_STRIDE * self.tasks.index(task)

    @property
    def tasks(self) -> tuple[str, ...]:
        seen: dict[str, None] = {}
        for task, _ in self.cases:
            seen.setdefault(task, None)
        return tuple(seen)

    @property
    def conditions(self) -> tuple[str, ...]:
        seen: dict[str, None] = {}
        for _, condition in self.cases:
            seen.setdefault(condition, None)
        return tuple(seen)

    def with_overrides(self, **changes: Any) -> BenchPreset:
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    def with_cases(self, tasks: Any = None, conditions: Any = None) -> BenchPreset:
        """The preset on other cases: every (task, condition) pair of ``tasks`` x ``conditions``, either
        defaulting to the preset's own (in order). Unknown names raise ValueError listing the valid ones."""
        from .envs.config import CONDITIONS, TASKS, resolve_task

        if tasks is None and conditions is None:
            return self
        if tasks is not None:
            tasks = tuple(tasks)
            if not tasks:
                raise ValueError("tasks must name at least one MetaWorld task")
            unknown = []
            for t in tasks:
                try:
                    resolve_task(t)
                except ValueError:
                    unknown.append(t)
            if unknown:
                raise ValueError(f"unknown MetaWorld task(s) {unknown}; valid tasks: {', '.join(TASKS)}")
            tasks = tuple(dict.fromkeys(resolve_task(t) for t in tasks))
        if conditions is not None:
            conditions = tuple(dict.fromkeys(conditions))
            unknown = [c for c in conditions if c not in CONDITIONS]
            if unknown or not conditions:
                raise ValueError(f"unknown condition(s) {unknown}; valid conditions: {', '.join(CONDITIONS)}")
        tasks = tasks or self.tasks
        conditions = conditions or self.conditions
        # Each task keeps the demonstrations it has in the whole preset; one from outside gets a seed of its name.
        seeds = tuple((t, self.demo_seed(t) if t in self.tasks else named_demo_seed(t)) for t in tasks)
        return dataclasses.replace(self, cases=tuple((t, c) for t in tasks for c in conditions), demo_seeds=seeds)

    @classmethod
    def from_dict(cls, data: Any) -> BenchPreset:
        """The inverse of :meth:`to_dict` (a run's ``run.json`` config): lists back to tuples, every field
        validated again; an unknown field is refused, naming it."""
        if not isinstance(data, dict):
            raise ValueError(f"a preset config must be a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown preset fields {unknown} (known: {sorted(names)})")
        values = dict(data)
        if "cases" in values:
            values["cases"] = tuple(tuple(c) for c in values["cases"])
        for name in ("train_seeds", "methods", "gate_dirs"):
            if name in values:
                values[name] = tuple(values[name])
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["cases"] = [list(c) for c in self.cases]
        if self.demo_modes == 1:  # absent at 1, so the run.json of a unimodal run reads as before the field
            del d["demo_modes"]
        if not self.record_hand_path:  # likewise absent when off
            del d["record_hand_path"]
        if not self.gate_dirs:  # likewise absent when none
            del d["gate_dirs"]
        if self.demo_seeds:
            d["demo_seeds"] = [list(pair) for pair in self.demo_seeds]
        else:  # likewise absent when every task's seed is its position's
            del d["demo_seeds"]
        return d


PRESETS: dict[str, BenchPreset] = {
    # The test suite's end-to-end run: every stage on tiny budgets (minutes on 2 cores).
    "smoke": BenchPreset(
        name="smoke",
        cases=(("button-press-topdown-v3", "clean"),),
        demos_per_task=4,
        policy={"width": 64, "depth": 1, "num_heads": 2},
        train={"steps": 60, "batch_size": 32, "warmup_steps": 10, "log_every": 10, "weak_checkpoint_at": 0.5},
        train_preset="default",
        episodes=3,
        # the paper's rule and one method of every peer family, so each family runs end to end
        methods=("fixed-4", "fixed-16", "dvac-tau0.01", "dvac-alpha2", *SMOKE_PEERS),
        max_episode_steps=60,
        num_envs=3,
        num_steps=6,
        workers=1,
    ),
    # `make bench`: three contact-rich cases where fixed horizons differ in success (insertion, pushing, noisy grasping).
    "quick": BenchPreset(
        name="quick",
        cases=(
            ("peg-insert-side-v3", "clean"),
            ("push-v3", "clean"),
            ("pick-place-v3", "actuation_noise"),
        ),
        demos_per_task=40,
        train={"steps": 2500},
        episodes=50,
        # the dense fixed frontier, DVAC's two best alphas, the null model, each family's best peer and the oracle (README)
        methods=(
            *(f"fixed-{n}" for n in DENSE_FIXED),
            "dvac-alpha2", "dvac-alpha3",
            "random-mean4", "random-mean12",
            "speed-thr0.3", "dvac-alpha2-smooth3", "spread-S4-elbow", "te-m0.01",
            "oracle-hindsight-k10",
        ),
        max_episode_steps=300,
    ),
    # Every peer against DVAC on the quick cases and recipe: fixed frontier, DVAC variants, null model, samplers, oracles.
    "peers": BenchPreset(
        name="peers",
        cases=(
            ("peg-insert-side-v3", "clean"),
            ("push-v3", "clean"),
            ("pick-place-v3", "actuation_noise"),
        ),
        demos_per_task=40,
        # BID's weak policy: the EMA after 20% of the same run (final weights unchanged)
        train={"steps": 2500, "weak_checkpoint_at": 0.2},
        episodes=50,
        methods=(
            *(f"fixed-{n}" for n in DENSE_FIXED),
            "dvac-tau0.001", "dvac-tau0.01", "dvac-tau0.1", "dvac-alpha1", "dvac-alpha2", "dvac-alpha3",
            *PEER_METHODS,
            *SAMPLING_PEER_METHODS,
        ),
        max_episode_steps=300,
    ),
    # Reaction to perturbations: pick-place perturbed beside its clean twin (same seeds), on 50% recovery demonstrations.
    "perturb": BenchPreset(
        name="perturb",
        cases=(("pick-place-v3", "perturbed"), ("pick-place-v3", "clean")),
        demos_per_task=40,
        demo_perturb_fraction=0.5,
        train={"steps": 2500},
        episodes=100,
        methods=(
            "fixed-1", "fixed-2", "fixed-4", "fixed-8", "fixed-16",
            "dvac-tau0.01", "dvac-alpha1", "dvac-alpha2", "dvac-alpha3",
        ),
        max_episode_steps=300,
    ),
    # Policies trained on two-mode demonstrations, and their unimodal control: the same tasks, recipe, methods and
    # evaluation layouts, each in its own run directory (a case is (task, condition, train seed), so the two
    # trainings of one case cannot share a run); pair them by method and layout seed (README).
    "multimodal": _multimodal("multimodal", 2),
    "multimodal-k3": _multimodal("multimodal-k3", 3),
    "multimodal-control": _multimodal("multimodal-control", 1),
    # Hours: MT10 plus harder tasks, clean and perturbed, a multi-task policy, 3 training seeds.
    "full": BenchPreset(
        name="full",
        cases=tuple(
            (task, condition)
            for task in (
                "reach-v3",
                "push-v3",
                "pick-place-v3",
                "door-open-v3",
                "drawer-open-v3",
                "drawer-close-v3",
                "button-press-topdown-v3",
                "peg-insert-side-v3",
                "window-open-v3",
                "window-close-v3",
                "assembly-v3",
                "hammer-v3",
                "disassemble-v3",
                "pick-out-of-hole-v3",
            )
            for condition in ("clean", "perturbed")
        ),
        demos_per_task=60,
        multitask=True,
        train={"steps": 30000},
        train_seeds=(0, 1, 2),
        # >= 200 per cell, so a paired gap of about 0.05-0.06 is resolvable (benchmarks/power.py)
        episodes=200,
        methods=tuple(default_methods(taus=(0.001, 0.01, 0.1))),
    ),
}


def get_preset(name: str) -> BenchPreset:
    """The preset called ``name``; raises ValueError naming the known presets otherwise."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got preset={name!r}")
    return PRESETS[name]
