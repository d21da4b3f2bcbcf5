"""The ``dvac`` command line: collect, train, eval, bench, analyze, calibrate, report, fit-gate, label, merge-runs,
compare-trainings, import-lerobot.

Every subcommand is a thin layer over a Python function of :mod:`dvac.bench`; ``dvac SUBCOMMAND --help``
documents every flag and its default. Bad input exits with a message that names the parameter and the
value, and a non-zero status.

Length (over ~400 lines): one frozen dataclass per subcommand with a docstring per flag (tyro's help text);
the subcommands share their argument checks here. Splitting it per subcommand is the next step if it grows.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from ._validate import require_int
from .execution import method_syntaxes

try:
    import tyro

    Positional = tyro.conf.Positional
except ImportError:  # the CLI needs the bench extra; main() says so
    tyro = None
    Positional = None

__all__ = ["main"]


def _positional(tp: Any) -> Any:
    return Annotated[tp, Positional] if Positional is not None else tp


def _arg(tp: Any, *, metavar: str | None = None, hint: str | None = None, help: str | None = None,
         positional: bool = False) -> Any:
    """``tp`` with a help-text metavar, a default hint (instead of tyro's "(default: None)") and help."""
    if tyro is None:
        return tp
    marks = [Positional] if positional else []
    return Annotated[(tp, *marks, tyro.conf.arg(metavar=metavar, help_behavior_hint=hint, help=help))]


def _gates_arg() -> Any:
    """``--gates DIR``, repeatable (``--gates a --gates b``): directories of gate artifacts."""
    help = ("A directory of gate artifacts (dvac fit-gate --out); repeat the flag for several. A gate-<sha8>-c<C> "
            "method is found there by content (the artifact whose SHA-256 starts with sha8), or in RUN_DIR/gates, "
            "where each run keeps a copy of the artifacts it ran.")
    if tyro is None:
        return tuple[Path, ...]
    return Annotated[(tuple[Path, ...], tyro.conf.UseAppendAction,
                      tyro.conf.arg(metavar="DIR", help_behavior_hint="(default: none)", help=help))]


def _choices(names: Any) -> str:
    return "{" + ",".join(names) + "}"


def _task_help() -> str:
    from .bench.envs.config import TASKS

    return ("MetaWorld v3 task (the -v3 suffix is optional): "
            + ", ".join(t.removesuffix("-v3") for t in TASKS) + ".")


def _condition_metavar() -> str:
    from .bench.envs.config import CONDITIONS

    return _choices(CONDITIONS)


def _preset_metavar() -> str:
    from .bench.presets import PRESETS

    return _choices(PRESETS)


TRAIN_PRESET_NAMES = ("smoke", "default", "long")
"""dvac.bench.train.TRAIN_PRESETS's names (importing it loads torch; tests/test_cli.py checks they agree)."""


@dataclass(frozen=True)
class Collect:
    """Collect scripted-expert demonstrations of one MetaWorld task (DART-style noise, Parquet + meta.json)."""

    task: _arg(str, metavar="TASK", help=_task_help(), positional=True)
    """MetaWorld v3 task name, e.g. peg-insert-side (the -v3 suffix is optional)."""
    episodes: int = 50
    """Successful demonstrations to keep (failed ones are dropped and counted)."""
    seed: int = 0
    """First layout seed of the training range (evaluation seeds start at 1,000,000)."""
    noise: float = 0.1
    """Std of the Gaussian noise added to executed actions (labels stay the expert's clean actions)."""
    out: _arg(Path | None, metavar="PATH", hint="(default: runs/data/TASK)") = None
    """Dataset directory."""
    overwrite: bool = False
    """Collect again even if a finished dataset exists there."""
    perturb_fraction: float = 0.0
    """Share of recovery demonstrations: the object is displaced as in the perturbed condition (default window
    and magnitude) and the expert recovers; failed recoveries are dropped and counted (0: none, as before)."""
    modes: int = 1
    """K expert modes (a detour left / right / above on the task's transport leg, drawn from each layout seed;
    see dvac.bench.envs.modes); 1: MetaWorld's expert unchanged, as before."""


@dataclass(frozen=True)
class Train:
    """Train the benchmark's flow-matching policy (t=1 noise, Beta time sampling, EMA) on demonstrations."""

    data: _arg(tuple[Path, ...], metavar="DATASET [DATASET ...]", hint="(required)", positional=True)
    """One dataset directory, or several for a multi-task policy."""
    out: Path = Path("runs/checkpoints/policy")
    """Checkpoint directory (model.safetensors + config.json)."""
    preset: _arg(str, metavar=_choices(TRAIN_PRESET_NAMES)) = "default"
    """Training preset (see dvac.bench.train.TRAIN_PRESETS)."""
    steps: _arg(int | None, metavar="INT", hint="(default: the preset's)") = None
    """Optimizer steps."""
    warmup_steps: _arg(int | None, metavar="INT", hint="(default: the preset's, at most steps // 10 with --steps)") = None
    """Linear learning-rate warmup steps (<= steps)."""
    chunk_size: int = 16
    """H, actions per predicted chunk."""
    num_steps: int = 10
    """M, Euler steps at inference."""
    seed: int = 0
    """Training seed."""
    overwrite: bool = False
    """Train again even if a finished checkpoint exists there."""


@dataclass(frozen=True)
class Eval:
    """Roll out a trained policy under execution strategies on identical seeded layouts (resumable)."""

    checkpoint: Path
    """Checkpoint directory written by `dvac train`."""
    task: _arg(str, metavar="TASK", help=_task_help())
    """MetaWorld task to evaluate on."""
    run_dir: Path = Path("runs/eval")
    """Where episodes/<task>__<condition>__<method>.jsonl and the summary go."""
    condition: _arg(str, metavar=_condition_metavar()) = "clean"
    """Test condition."""
    methods: _arg(tuple[str, ...] | None, metavar="METHOD [METHOD ...]", hint="(default: the quick preset's)",
                  help="Strategies by name: " + method_syntaxes() + ".") = None
    gates: _gates_arg() = ()
    episodes: int = 50
    """Episodes per method (layout seeds 1,000,000 ...)."""
    max_episode_steps: int = 300
    """Step limit per episode (MetaWorld's own limit is 500)."""
    num_envs: int = 8
    """Environments stepped together per method."""
    num_steps: int = 10
    """M, Euler steps per policy call."""
    workers: int = 2
    """Parallel worker processes (1: in this process)."""
    redo: bool = False
    """Discard the episodes recorded for these methods in RUN_DIR and run them again."""
    allow_task_mismatch: bool = False
    """Evaluate a single-task checkpoint on a task it was not trained on."""
    progress: bool = True
    """Show a progress bar."""
    runner: _arg(str, metavar="{local,ray}") = "local"
    """local (worker processes on this machine) or ray (Ray tasks; pip install "dvac[ray]")."""
    ray_address: _arg(str | None, metavar="{auto,HOST:PORT}", hint="(default: start a local Ray instance)") = None
    """With --runner ray: join this running Ray cluster."""
    latency_steps: int = 0
    """Simulated inference delay d: each chunk arrives d control steps after its observation and runs from its index d."""


@dataclass(frozen=True)
class Bench:
    """Run the whole embedded benchmark (collect, train, eval, report) for a preset; resumable."""

    preset: _arg(str, metavar=_preset_metavar()) = "quick"
    """smoke (minutes, used by the tests), quick (`make bench`, ~25 min on 2 cores), peers, perturb or full (hours)."""
    run_dir: _arg(Path | None, metavar="PATH", hint="(default: runs/PRESET)") = None
    """Run directory."""
    workers: _arg(int | None, metavar="INT", hint="(default: the preset's)") = None
    """Parallel evaluation workers."""
    runner: _arg(str, metavar="{local,ray}") = "local"
    """local (worker processes on this machine) or ray (Ray tasks; pip install "dvac[ray]")."""
    ray_address: _arg(str | None, metavar="{auto,HOST:PORT}", hint="(default: start a local Ray instance)") = None
    """With --runner ray: join this running Ray cluster."""
    episodes: _arg(int | None, metavar="INT", hint="(default: the preset's)") = None
    """Episodes per method per case."""
    demos: _arg(int | None, metavar="INT", hint="(default: the preset's)") = None
    """Successful demonstrations per task (a reduced run of a preset's structure)."""
    train_steps: _arg(int | None, metavar="INT", hint="(default: the preset's)") = None
    """Training steps per policy (a reduced run of a preset's structure)."""
    tasks: _arg(tuple[str, ...] | None, metavar="TASK [TASK ...]", hint="(default: the preset's)") = None
    """Benchmark these MetaWorld tasks with the preset's recipe (cases: every task x condition)."""
    conditions: _arg(tuple[str, ...] | None, metavar="CONDITION [CONDITION ...]", hint="(default: the preset's)") = None
    """Test conditions (cases: every task x condition)."""
    methods: _arg(tuple[str, ...] | None, metavar="METHOD [METHOD ...]", hint="(default: the preset's)",
                  help="Strategies by name: " + method_syntaxes() + ".") = None
    gates: _gates_arg() = ()
    latency_steps: _arg(int | None, metavar="INT", hint="(default: the preset's, 0)") = None
    """Simulated inference delay d in control steps, for every method."""
    train_seeds: _arg(tuple[int, ...] | None, metavar="SEED [SEED ...]", hint="(default: the preset's)") = None
    """Training seeds: each trains its own policy per case and is evaluated on the same layouts (a second seed
    added to a finished run reuses the first seed's checkpoints and episodes)."""
    redo: bool = False
    """Redo every finished stage (datasets, checkpoints and recorded episodes) instead of reusing it."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class Analyze:
    """Offline replay of DVAC settings on a run's recorded traces, with phase statistics (analysis.json)."""

    run_dir: _positional(Path)
    """A run directory written by `dvac eval` or `dvac bench`, or a trace directory of dvac.recording.TraceRecorder."""


@dataclass(frozen=True)
class Calibrate:
    """Choose DVAC's alpha (or a fixed tau) whose offline-replayed mean executed length meets a target; write it as JSON."""

    trace_dir: _positional(Path)
    """A trace directory (dvac.recording.TraceRecorder) or a benchmark run directory."""
    target_exec_len: float | None = None
    """The mean executed length K wanted (1 <= K <= H)."""
    target_replans: float | None = None
    """The policy calls per episode wanted (> 0); give this or --target-exec-len."""
    mode: str = "alpha"
    """alpha (the scale-adaptive threshold) or tau (a fixed threshold)."""
    out: Path | None = None
    """Where the chosen config goes, JSON that dvac.DVACConfig(**json) loads (default: TRACE_DIR/dvac_config.json)."""
    methods: tuple[str, ...] | None = None
    """Whose traces to use (default: the fixed-horizon ones if any, else all)."""


@dataclass(frozen=True)
class FitGate:
    """Fit the learned replanning gate on a labelling run's oracle-labelled decisions; write it as a JSON artifact."""

    run_dir: _positional(Path)
    """A run directory with oracle-label episodes (dvac.bench.labelling.run_labelling)."""
    out: Path
    """Directory for gate.json (and gate-without-<task>.json with --leave-one-task-out)."""
    leave_one_task_out: bool = False
    """Also fit one gate per task on the other tasks' decisions only."""
    short: int = 4
    """The short arm: N executed when the gate fires; the label compares the best N <= short ..."""
    long: int = 8
    """... with the best N >= long, the N executed otherwise."""
    reward_margin: float = 0.5
    """A reward gap above this (when neither arm succeeds) makes the arms differ."""
    c: float = 1.0
    """Inverse L2 strength of the logistic regression (scikit-learn's C)."""


@dataclass(frozen=True)
class Report:
    """Write summary.json, report.md and a self-contained report.html with figures for a run."""

    run_dir: _positional(Path)
    """A run directory written by `dvac eval` or `dvac bench`."""
    latency: float = 0.1
    """Policy latency in seconds for the latency-aware task time (0.1 s: a pi0-sized model)."""


def _collect(cmd: Collect) -> None:
    from .bench.data import collect
    from .bench.envs import resolve_task
    from .bench.pipeline import check_writable

    resolve_task(cmd.task)  # an unknown task fails before anything is written
    out = cmd.out or Path("runs/data") / cmd.task
    check_writable(out, "output directory")
    collect(cmd.task, cmd.episodes, seed=cmd.seed, action_noise_std=cmd.noise, out_dir=out, overwrite=cmd.overwrite,
            perturb_fraction=cmd.perturb_fraction, modes=cmd.modes)
    print(f"[dvac] dataset: {out}")


def _train(cmd: Train) -> None:
    from .bench.data import concatenate_datasets, load_dataset
    from .bench.pipeline import check_writable
    from .bench.policy import PolicyConfig
    from .bench.train import TRAIN_PRESETS, TrainConfig, train

    if not cmd.data:
        raise ValueError("data must name at least one dataset directory")
    if cmd.preset not in TRAIN_PRESETS:
        raise ValueError(f"preset must be one of {sorted(TRAIN_PRESETS)}, got preset={cmd.preset!r}")
    overrides: dict[str, Any] = {"seed": cmd.seed}
    if cmd.steps is not None:  # a shorter run gets a proportionally shorter warmup
        overrides.update(steps=cmd.steps, warmup_steps=min(TRAIN_PRESETS[cmd.preset].warmup_steps, cmd.steps // 10))
    if cmd.warmup_steps is not None:
        overrides["warmup_steps"] = cmd.warmup_steps
    train_config = TrainConfig.preset(cmd.preset, **overrides)  # bad numbers fail before any work
    check_writable(cmd.out, "output directory")
    loaded = [load_dataset(p) for p in cmd.data]
    dataset = loaded[0] if len(loaded) == 1 else concatenate_datasets(loaded)
    policy_config = PolicyConfig(obs_dim=dataset.observations.shape[1], action_dim=dataset.actions.shape[1],
                                 chunk_size=cmd.chunk_size, num_tasks=len(dataset.tasks), num_steps=cmd.num_steps)
    result = train(dataset, policy_config, train_config, cmd.out, overwrite=cmd.overwrite)
    print(f"[dvac] checkpoint: {result.checkpoint_dir} (final loss {result.final_loss:.4f}, "
          f"{result.wall_time_s:.0f} s, {result.samples_per_s:.0f} samples/s)")


def _eval(cmd: Eval) -> None:
    from .bench.pipeline import run_eval
    from .bench.presets import get_preset
    from .bench.runner import make_runner

    runner = make_runner(cmd.workers, cmd.runner, ray_address=cmd.ray_address)  # bad flags fail now
    summary, notes = run_eval(
        cmd.run_dir, cmd.checkpoint, cmd.task, runner=runner, redo=cmd.redo, progress=cmd.progress,
        condition=cmd.condition, methods=cmd.methods if cmd.methods is not None else get_preset("quick").methods,
        episodes=cmd.episodes, max_episode_steps=cmd.max_episode_steps, num_envs=cmd.num_envs,
        num_steps=cmd.num_steps, workers=cmd.workers, allow_task_mismatch=cmd.allow_task_mismatch,
        latency_steps=cmd.latency_steps, gate_dirs=cmd.gates,
    )
    print(_table(summary))
    for note in notes:
        print(f"[dvac] note: {note}")


def _bench(cmd: Bench) -> None:
    from .bench.pipeline import run_bench
    from .bench.presets import get_preset
    from .bench.runner import make_runner
    from .bench.train.config import TRAIN_PRESETS

    preset = get_preset(cmd.preset).with_cases(cmd.tasks, cmd.conditions)  # unknown names: refused now
    train = None
    if cmd.train_steps is not None:  # the preset's recipe on fewer steps: its warmup, capped at the steps
        steps = require_int("train_steps", cmd.train_steps, low=1)
        warmup = preset.train.get("warmup_steps", TRAIN_PRESETS[preset.train_preset].warmup_steps)
        train = {**preset.train, "steps": steps, "warmup_steps": min(warmup, steps)}
    preset = preset.with_overrides(episodes=cmd.episodes, latency_steps=cmd.latency_steps, demos_per_task=cmd.demos,
                                   methods=None if cmd.methods is None else tuple(cmd.methods), train=train,
                                   gate_dirs=tuple(str(d) for d in cmd.gates) or None,
                                   train_seeds=None if cmd.train_seeds is None else tuple(cmd.train_seeds))
    run_dir = cmd.run_dir or Path("runs") / preset.name
    summary = run_bench(preset, run_dir, workers=cmd.workers, redo=cmd.redo, progress=cmd.progress,
                        runner_factory=lambda n: make_runner(n, cmd.runner, ray_address=cmd.ray_address))
    print(_table(summary))


@dataclass(frozen=True)
class ImportLerobot:
    """Join a lerobot-eval run's DVAC decisions (--policy.dvac_trace_dir) to its eval_info.json: a trace for analyze/calibrate."""

    decisions_dir: _positional(Path)
    """The --policy.dvac_trace_dir of the lerobot-eval run (decisions.jsonl, lerobot_trace.json)."""
    eval_info: _positional(Path)
    """That run's --output_dir/eval_info.json (per-task successes, in LeRobot's episode order)."""
    out: Path | None = None
    """The trace directory to write (default: DECISIONS_DIR/trace)."""


def _import_lerobot(cmd: ImportLerobot) -> None:
    from .integrations.lerobot_trace import import_lerobot_eval

    out = import_lerobot_eval(cmd.decisions_dir, cmd.eval_info, cmd.out)
    print(f"[dvac] trace: {out} (dvac analyze {out} / dvac calibrate {out} --target-exec-len K)")


def _analyze(cmd: Analyze) -> None:
    from .bench.analysis import analyze

    analyze(cmd.run_dir)
    print(f"[dvac] analysis: {cmd.run_dir / 'analysis.json'}")


def _calibrate(cmd: Calibrate) -> None:
    from .bench.analysis import load_run
    from .bench.analysis.calibrate import calibrate, format_curve
    from .records import atomic_write_json

    out = cmd.out or cmd.trace_dir / "dvac_config.json"
    if out.is_dir():
        raise ValueError(f"out must be the path of a JSON file, got out={str(out)!r}, which is a directory")
    result = calibrate(load_run(cmd.trace_dir), target_exec_len=cmd.target_exec_len,
                       target_replans=cmd.target_replans, mode=cmd.mode, methods=cmd.methods)
    atomic_write_json(out, result.config.to_dict())
    atomic_write_json(cmd.trace_dir / "calibration.json", result.to_dict())
    print(format_curve(result))
    print(f"[dvac] config: {out} (dvac.DVACConfig(**json.load(open(path))))")


@dataclass(frozen=True)
class Label:
    """Oracle-label a bench run's decisions on training layouts (its own policies and settings), for dvac fit-gate."""

    bench_dir: _positional(Path)
    """A run directory written by `dvac bench` (its checkpoints and evaluation settings are used)."""
    out: Path
    """The labelling run directory (resumable; then `dvac fit-gate OUT --out GATES`)."""
    episodes: int = 50
    """Training layouts per case (seeds below the evaluation seeds, disjoint from them)."""
    method: str = "oracle-label"
    """The labelling oracle: 'oracle-label' with oracle-hindsight's options (e.g. oracle-label-h16; oracle-label-e4:
    labels of the expected outcome over 4 fresh-noise replicates, at 4x the look-ahead's cost)."""
    tasks: tuple[str, ...] | None = None
    """Label these tasks of the bench run only (default: every case)."""
    seed_offset: int = 0
    """First labelling layout: LABEL_SEED_BASE + this (more layouts later: the next offset)."""
    workers: int = 2
    """Parallel worker processes (1: in this process)."""


def _label(cmd: Label) -> None:
    from .bench.labelling import label_bench_run

    out = label_bench_run(cmd.bench_dir, cmd.out, episodes=cmd.episodes, method=cmd.method, tasks=cmd.tasks,
                          seed_offset=cmd.seed_offset, workers=cmd.workers)
    print(f"[dvac] labelled decisions: {out} (next: dvac fit-gate {out} --out GATES)")


@dataclass(frozen=True)
class CompareTrainings:
    """A multimodal run beside its unimodal control: success, calls, frontier and null gaps, the choice window."""

    multimodal: _positional(Path)
    """The run trained on K > 1 expert modes (dvac bench --preset multimodal)."""
    control: _positional(Path)
    """Its unimodal control: the same cases, recipe, methods and layouts with K = 1 (--preset multimodal-control)."""
    out: Path | None = None
    """Where training_pair.json, .md and .html go (default: MULTIMODAL/training_pair)."""
    resamples: int = 2000
    """Bootstrap resamples of every CI."""


def _compare_trainings(cmd: CompareTrainings) -> None:
    from .bench.report.training_pair_blocks import write_training_pair

    require_int("resamples", cmd.resamples, low=1)
    for path in write_training_pair(cmd.multimodal, cmd.control, cmd.out, resamples=cmd.resamples):
        print(f"[dvac] training pair: {path}")


@dataclass(frozen=True)
class MergeRuns:
    """Merge finished bench runs of disjoint cases (slices of one preset, e.g. by --tasks) into one run directory;
    or labelling runs (dvac label) of disjoint cases, into one table of decisions."""

    out: _arg(Path, metavar="OUT", positional=True)
    """The merged run directory (must not exist): the run `dvac bench` over every slice's cases would write."""
    sources: _arg(tuple[Path, ...], metavar="RUN_DIR [RUN_DIR ...]", hint="(required)", positional=True)
    """Two or more finished `dvac bench` run directories with the same preset and recipe and disjoint cases (or
    `dvac label` runs with the same labelling method, layouts and settings)."""
    report: bool = True
    """Write the merged run's summary and report (bench runs)."""


def _merge_runs(cmd: MergeRuns) -> None:
    from .bench.merge import merge_runs
    from .bench.pipeline import finish_run
    from .rundir import read_plan

    out = merge_runs(cmd.sources, cmd.out)
    print(f"[dvac] merged {len(cmd.sources)} runs: {out}")
    if read_plan(out).kind == "bench":
        finish_run(out, report=cmd.report)
    else:  # labelling runs: their decisions are read by the signal map and the gate fit
        print(f"[dvac] next: dvac analyze {out}; dvac fit-gate {out} --out GATES")


def _report(cmd: Report) -> None:
    from .bench.report import build_report

    paths = build_report(cmd.run_dir, latency_s=cmd.latency)
    print(f"[dvac] report: {paths.html} and {paths.markdown}")


GATE_COSTS = (0.3, 0.5, 0.7)
"""The cost knobs C of the method names ``dvac fit-gate`` prints for each artifact (any C in [0, 1] runs)."""


def _fit_gate(cmd: FitGate) -> None:
    from .bench.gate_fit import write_gates
    from .execution.gate import GateModel

    names = []
    written = write_gates(cmd.run_dir, cmd.out, leave_one_task_out=cmd.leave_one_task_out, short=cmd.short,
                          long=cmd.long, reward_margin=cmd.reward_margin, c=cmd.c)
    for path in written:
        model = GateModel.load(path)
        methods = [model.method_name(c) for c in GATE_COSTS]
        names += methods
        print(f"[dvac] gate: {path} (sha256 {model.sha256}): {' '.join(methods)}")
    if cmd.leave_one_task_out:
        sha8 = GateModel.load(written[0]).sha256[:8]
        print(f"[dvac] leave-one-task-out, each task run with the artifact that left it out: "
              f"{' '.join(f'gate-{sha8}-loto-c{c}' for c in GATE_COSTS)}")
    print(f"[dvac] evaluate them with: dvac eval ... --methods fixed-4 {names[0]} --gates {cmd.out} "
          f"(or dvac bench ... --methods ... --gates {cmd.out}; any cost knob C in [0, 1] runs)")


COMMANDS: dict[str, tuple[type, Any]] = {
    "collect": (Collect, _collect), "train": (Train, _train), "eval": (Eval, _eval), "bench": (Bench, _bench),
    "analyze": (Analyze, _analyze), "report": (Report, _report), "calibrate": (Calibrate, _calibrate),
    "fit-gate": (FitGate, _fit_gate), "import-lerobot": (ImportLerobot, _import_lerobot),
    "label": (Label, _label), "compare-trainings": (CompareTrainings, _compare_trainings),
    "merge-runs": (MergeRuns, _merge_runs),
}
"""Subcommand name -> (its arguments' dataclass, the function that runs it)."""


def _run(cmd: Any) -> int:
    next(run for kind, run in COMMANDS.values() if isinstance(cmd, kind))(cmd)
    return 0


def _table(summary: dict[str, Any]) -> str:
    """A concise fixed-width table of the summary rows (the method column as wide as its longest name, 16 at least)."""
    rows = summary.get("rows", [])
    w = max([16, *(len(r["method"]) for r in rows)])
    head = f"{'task':24s} {'condition':10s} {'method':{w}s} {'n':>4s} {'success':>8s} {'95% CI':>13s} {'replans':>8s} {'exec len':>8s}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lo, hi = r["success_ci95"]
        lines.append(
            f"{r['task']:24s} {r['condition']:10s} {r['method']:{w}s} {r['episodes']:4d} {r['success_rate']:8.2f} "
            f"{f'[{lo:.2f}, {hi:.2f}]':>13s} {r['replans_mean']:8.1f} {r['exec_len_mean']:8.2f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    if tyro is None:
        print("dvac: the command line needs the benchmark extra: pip install 'dvac[bench]'", file=sys.stderr)
        return 2
    cmd = tyro.extras.subcommand_cli_from_dict(
        {name: kind for name, (kind, _) in COMMANDS.items()}, args=sys.argv[1:] if argv is None else argv, description=__doc__.split("\n\n")[0],
    )
    previous = _catch_sigterm()
    # Idle OpenMP threads sleep instead of spinning: with the default (active) policy a 2-thread torch
    # training ran 12x slower as soon as another process competed for a core (benchmarks/train_throughput.py
    # --load-compare). Set before torch is imported (the subcommands import it lazily); workers inherit it.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        return _run(cmd)
    except OSError as err:
        if err.errno is None:  # dvac's own message about a missing input (a checkpoint, a dataset, a run)
            print(f"dvac {_name(cmd)}: error: {_flags(cmd, str(err))}", file=sys.stderr)
            return 2
        print(f"dvac {_name(cmd)}: error: {_os_error(err, cmd)}", file=sys.stderr)
        return 1
    except (ValueError, RuntimeError, KeyError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"dvac {_name(cmd)}: error: {_flags(cmd, str(message))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dvac: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except _Terminated:
        print("dvac: terminated (SIGTERM); run the same command again to resume", file=sys.stderr)
        return 143
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


class _Terminated(BaseException):
    """SIGTERM, raised in the main thread so that worker processes and the run's lock are cleaned up."""


def _catch_sigterm() -> Any:
    """Turn SIGTERM into :class:`_Terminated` while a command runs; returns the previous handler (or None)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        raise _Terminated

    return signal.signal(signal.SIGTERM, handler)


def _flags(cmd: Any, message: str) -> str:
    """The library's advice in the CLI's words: ``overwrite=True`` is ``--overwrite`` (or ``--redo``)."""
    flag, place = ("--redo", "another --run-dir") if isinstance(cmd, Bench) else ("--overwrite", "another --out")
    return message.replace("pass overwrite=True", f"pass {flag}").replace("another out_dir", place)


def _os_error(err: OSError, cmd: Any) -> str:
    """One line for a failed read or write: the path (a temporary file's directory) and the system's reason."""
    reason = err.strerror or str(err)
    path = Path(err.filename) if err.filename is not None else None
    if path is not None and path.name.startswith(".") and ".tmp" in path.name:  # an atomic write's temp file
        where = f"cannot write into directory {path.parent}"
    else:
        where = f"cannot read or write {path}" if path is not None else "a read or write failed"
    resume = " (what was recorded is kept: fix that, then run the same command again to resume)" \
        if isinstance(cmd, Eval | Bench) else ""
    return f"{where}: {reason}{resume}"


def _name(cmd: Any) -> str:
    """The subcommand's name as typed (``fit-gate``, not the class name)."""
    return next((name for name, (kind, _) in COMMANDS.items() if isinstance(cmd, kind)), type(cmd).__name__.lower())


if __name__ == "__main__":
    sys.exit(main())
