"""The Ray runner on a real local Ray instance: faults (kill -9 of a worker, of the driver, a failing unit), load.

One Ray instance (2 CPUs) serves the whole module; a driver started as a subprocess joins it by address.
Skipped with the reason when Ray is not installed or cannot start here.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.faults import HANG_S, interrupted_run, skip_unless_landed
from dvac.records import read_jsonl
from dvac.rundir import UnitKey, episodes_path

pytest.importorskip("metaworld")
torch = pytest.importorskip("torch")
ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'dvac[ray]')")

from dvac.bench.evaluate import WorkUnit, run_unit  # noqa: E402
from dvac.bench.pipeline import evaluate_units, plan_eval, write_run_manifest  # noqa: E402
from dvac.bench.ray_runner import LOCAL_SYSTEM_CONFIG, RayRunner  # noqa: E402
from dvac.bench.runner import SerialRunner  # noqa: E402

pytestmark = pytest.mark.slow

CLI_S = 180
"""A bound on a CLI command that must fail at once (it imports torch and MetaWorld, slow on a loaded machine)."""


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray instance for the module; yields its address (for drivers in other processes).

    With the runner's settings of a local instance (LOCAL_SYSTEM_CONFIG). Ray's defaults start workers
    at niceness 15, so beside other work each gets ~3 % of a core and the module crawls until an outer
    timeout's SIGTERM, which Ray turns into ``SystemExit: 1`` inside ``ray.wait``; and they declare a
    starved raylet dead after 5 missed health checks 3 s apart, after which the driver waits for ever.
    """
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        ctx = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                       _system_config=dict(LOCAL_SYSTEM_CONFIG))
    except Exception as err:  # noqa: BLE001 - any failure to start is a reason to skip, stated
        pytest.skip(f"Ray cannot start on this machine: {err!r}")
    try:
        yield ctx.address_info["gcs_address"]
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny untrained policy of the MetaWorld shapes, H = 8 (evaluation plumbing needs no skill)."""
    from bench.policies import TINY, make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy", random_weights=False, **TINY)


METHODS = ["fixed-1", "fixed-2", "fixed-4", "dvac-alpha2-L3"]
EPISODES = 8


@pytest.fixture(scope="module")
def reference(checkpoint, tmp_path_factory):
    """The fault tests' units run in this process, one after another: what every run must reproduce."""
    run_dir = tmp_path_factory.mktemp("reference")
    evaluate_units(_units(run_dir, checkpoint, METHODS, EPISODES), SerialRunner(), progress=False)
    return run_dir


def _units(run_dir: Path, checkpoint: Path, methods, episodes: int, *, steps: int = 10, num_envs: int = 4):
    units, preset = plan_eval(run_dir, checkpoint, "reach", methods=methods, episodes=episodes,
                              max_episode_steps=steps, num_envs=num_envs, num_steps=4, workers=2)
    write_run_manifest(Path(run_dir), "eval", preset, units)
    return units


def _files(run_dir: Path) -> dict[str, list[dict]]:
    folder = run_dir / "episodes"
    return {p.name: read_jsonl(p) for p in sorted(folder.glob("*.jsonl"))} if folder.is_dir() else {}


def _outcomes(recs: list[dict]) -> list[tuple]:
    return sorted((r["seed"], r["success"], r["steps"], tuple(r["exec_lengths"])) for r in recs)


def _assert_same_episodes(got: Path, want: Path, per_file: int) -> None:
    a, b = _files(got), _files(want)
    assert a.keys() == b.keys()
    for name in b:
        seeds = [r["seed"] for r in a[name]]
        assert len(seeds) == len(set(seeds)) == per_file, name  # none lost, none written twice
        assert _outcomes(a[name]) == _outcomes(b[name]), name


def _processes() -> dict[int, tuple[int, int, bytes]]:
    """``pid -> (parent pid, start time, title)`` of every live process (zombies are dead)."""
    table = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rpartition(")")[2].split()
                title = (entry / "cmdline").read_bytes().split(b"\0")[0]
            except OSError:
                continue
            if fields[0] != "Z":
                table[int(entry.name)] = (int(fields[1]), int(fields[19]), title)
    return table


def _descendants(pid: int, table: dict[int, tuple[int, int, bytes]]) -> set[int]:
    found, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        for child, (ppid, _, _) in table.items():
            if ppid == parent and child not in found:
                found.add(child)
                todo.append(child)
    return found


def _unit_workers() -> list[int]:
    """PIDs of this module's Ray workers running an evaluation unit now (Ray titles a busy worker
    ray::<function>); only those under this process's raylet, as other Ray instances may be running here."""
    table = _processes()
    mine = _descendants(os.getpid(), table)
    return [pid for pid in mine if table[pid][2].startswith(b"ray::_remote_unit")]


class _KillsItsWorker(RayRunner):
    """Kills the worker running the unit from the driver, right after the driver wrote episode ``at``.

    The task may run at most one item ahead of the driver (Ray's generator backpressure), so at the kill
    it is still running with most of its episodes to go: the kill lands mid-unit on any machine.
    """

    def __init__(self, at: int, **kwargs):
        super().__init__(**kwargs)
        self.at = at
        self.killed: list[tuple[int, int]] = []  # (pid, episodes on disk at the kill)

    def _options(self):
        return {**super()._options(), "_generator_backpressure_num_objects": 1}

    def _write(self, unit, part, records, recorded):
        super()._write(unit, part, records, recorded)
        on_disk = len(recorded[unit.path])
        if not self.killed and on_disk >= self.at:
            busy = _unit_workers()
            assert len(busy) == 1, f"expected the one worker running the unit, found {busy}"
            os.kill(busy[0], signal.SIGKILL)
            self.killed.append((busy[0], on_disk))


def test_worker_killed_mid_unit_is_retried_nothing_lost_or_doubled(ray_cluster, checkpoint, tmp_path):
    # One unit of 6 rounds of 4 episodes: the kill lands after some of its episodes reached the driver, so
    # the retried task runs the unit again and the driver must not write the episodes it has twice.
    reference = tmp_path / "reference"
    evaluate_units(_units(reference, checkpoint, ["fixed-2"], 24), SerialRunner(), progress=False)
    run_dir = tmp_path / "ray"
    runner = _KillsItsWorker(at=4, max_retries=3)
    evaluate_units(_units(run_dir, checkpoint, ["fixed-2"], 24), runner, progress=False)
    assert len(runner.killed) == 1 and 4 <= runner.killed[0][1] < 24, runner.killed  # mid-unit
    _assert_same_episodes(run_dir, reference, 24)


def _eval_cmd(checkpoint: Path, run_dir: Path, address: str, methods) -> list[str]:
    return [sys.executable, "-m", "dvac.cli", "eval", "--checkpoint", str(checkpoint), "--task", "reach",
            "--run-dir", str(run_dir), "--episodes", str(EPISODES), "--max-episode-steps", "10", "--num-envs", "4",
            "--num-steps", "4", "--workers", "2", "--runner", "ray", "--ray-address", address,
            "--methods", *methods]


def test_driver_killed_then_restarted_resumes_from_the_records(ray_cluster, checkpoint, reference, tmp_path):
    methods = METHODS
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def start(attempt: int):
        run_dir = tmp_path / f"ray{attempt}"
        proc = subprocess.Popen(_eval_cmd(checkpoint, run_dir, ray_cluster, methods), env=env,
                                start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # the driver, without warning (its workers belong to the cluster)
        return proc, lambda: sum(map(len, _files(run_dir).values())), lambda: os.killpg(proc.pid, signal.SIGKILL)

    total = len(methods) * EPISODES
    attempt, partial, landed = interrupted_run(start, at_least=4, total=total)
    run_dir = tmp_path / f"ray{attempt}"

    done = subprocess.run(_eval_cmd(checkpoint, run_dir, ray_cluster, methods), env=env, capture_output=True,
                          text=True, timeout=HANG_S)
    assert done.returncode == 0, done.stderr[-2000:]
    _assert_same_episodes(run_dir, reference, EPISODES)
    rows = json.loads((run_dir / "summary.json").read_text())["rows"]
    assert sorted(r["method"] for r in rows) == sorted(methods) and all(r["episodes"] == EPISODES for r in rows)
    skip_unless_landed(landed, f"resume after a killed Ray driver ({partial} of {total} episodes at the kill)")


def test_an_address_with_no_cluster_fails_fast_in_one_line_naming_it(checkpoint, tmp_path):
    # Nothing listens on port 1 of the loopback: Ray itself would retry for minutes, or fail on an
    # authentication message that does not name the address.
    cmd = _eval_cmd(checkpoint, tmp_path / "run", "127.0.0.1:1", ["fixed-1"])
    done = subprocess.run([*cmd, "--no-progress"], capture_output=True, text=True, timeout=CLI_S)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode != 0 and len(lines) == 1, done.stderr[-2000:]
    assert "'127.0.0.1:1'" in lines[0] and "no Ray cluster answers" in lines[0], lines[0]
    assert not (tmp_path / "run").exists()  # refused when the runner is made: nothing written


def test_a_killed_driver_leaves_no_process_of_its_ray_instance_behind(tmp_path):
    # A driver that starts its own instance (no address) is killed with SIGKILL while a task runs. Ray's
    # agents would outlive it by a minute; the runner's watchdog kills the instance as soon as it is gone.
    script = ("import time\nfrom dvac.bench.ray_runner import RayRunner\n"
              "for _ in RayRunner(1).run(time.sleep, [600]):\n    pass\n")
    proc = subprocess.Popen([sys.executable, "-c", script], env={**os.environ, "OMP_NUM_THREADS": "1"},
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + HANG_S
        while True:  # until a worker of this driver's own instance runs the task
            table = _processes()
            family = _descendants(proc.pid, table)
            if any(table[pid][2] == b"ray::_remote_call" for pid in family):
                break
            assert proc.poll() is None, proc.stderr.read()[-2000:]
            assert time.monotonic() < deadline, f"the Ray task did not start in {HANG_S:.0f} s"
            time.sleep(0.1)
        titles = {pid: table[pid][2] for pid in family}
        watchdogs = [pid for pid in family if b"processes.py" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        assert len(watchdogs) == 1, titles
        assert {b"ray::DashboardAgent", b"ray::RuntimeEnvAgent"} <= set(titles.values()), titles  # Ray's agents
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + HANG_S
    while _alive(watchdogs[0], table[watchdogs[0]][1]):  # the watchdog exits once it has killed the rest
        assert time.monotonic() < deadline, "the watchdog is still running"
        time.sleep(0.1)
    left = {pid: titles[pid] for pid in family if _alive(pid, table[pid][1])}
    assert not left, f"outlived their driver: {left}"


def test_a_local_instance_runs_its_workers_at_the_driver_s_priority():
    # os.nice(0) returns the niceness of the process it runs in: here, the Ray worker's.
    script = "import os\nfrom dvac.bench.ray_runner import RayRunner\nprint(dict(RayRunner(1).run(os.nice, [0])))\n"
    done = subprocess.run([sys.executable, "-c", script], env={**os.environ, "OMP_NUM_THREADS": "1"},
                          capture_output=True, text=True, timeout=CLI_S)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[-2:] == ["{0:", f"{os.nice(0)}}}"], done.stdout


def _alive(pid: int, started: int) -> bool:
    """Whether the process ``pid`` that started at ``started`` still runs (not a zombie, not a reused pid)."""
    now = _processes().get(pid)
    return now is not None and now[1] == started


def test_failing_units_are_named_and_the_cli_exits_non_zero(ray_cluster, checkpoint, tmp_path, capsys):
    import shutil

    import numpy as np
    from safetensors.numpy import save_file

    from dvac.cli import main

    # Weights that pass every check before the run (config, a readable safetensors header, hash) but are not
    # this model's tensors, so they cannot be loaded inside the tasks.
    broken = tmp_path / "broken"
    shutil.copytree(checkpoint, broken)
    save_file({"not_a_weight": np.zeros(3, dtype=np.float32)}, str(broken / "model.safetensors"))
    argv = _eval_cmd(broken, tmp_path / "run", ray_cluster, ["fixed-1", "fixed-2"])[3:]
    assert main(argv) != 0
    err = capsys.readouterr().err
    assert "2 work unit(s) failed" in err, err
    assert "reach-v3__clean__fixed-1" in err and "reach-v3__clean__fixed-2" in err, err
    assert not _files(tmp_path / "run")  # nothing recorded for units that never ran


def test_a_failing_unit_is_named_and_the_others_finish(ray_cluster, checkpoint, tmp_path):
    good = _units(tmp_path, checkpoint, ["fixed-4"], 4)[0]
    bad = WorkUnit(**{**good.to_dict(), "seeds": good.seeds, "method": "fixed-1",
                      "checkpoint": str(tmp_path / "no-such-checkpoint")})
    with pytest.raises(RuntimeError, match=r"(?s)1 work unit\(s\) failed.*reach-v3__clean__fixed-1.*no-such-checkpoint"):
        list(RayRunner().run(run_unit, [bad, good]))
    assert len(read_jsonl(episodes_path(tmp_path, UnitKey("reach-v3", "clean", "fixed-4")))) == 4


def test_load_1000_episodes_each_exactly_once_on_disk_and_in_summary(ray_cluster, checkpoint, tmp_path):
    from dvac.bench.analysis import load_run, summarize

    methods = ["fixed-1", "fixed-4", "fixed-8", "dvac-alpha2-L3"]
    units = _units(tmp_path, checkpoint, methods, 250, steps=5, num_envs=8)
    t0 = time.perf_counter()
    results = {u.key: r for u, r in RayRunner().run(
        run_unit, units)}
    wall = time.perf_counter() - t0
    assert sorted(results) == sorted(u.key for u in units)
    assert all(r.episodes_done == r.episodes_total == 250 for r in results.values())
    keys = []
    for recs in _files(tmp_path).values():
        keys += [(r["task"], r["condition"], r["method"], r["seed"]) for r in recs]
    assert len(keys) == len(set(keys)) == 1000
    run = load_run(tmp_path)
    assert not run.missing and not run.notes
    rows = summarize(run)["rows"]
    assert sorted(r["method"] for r in rows) == sorted(methods) and all(r["episodes"] == 250 for r in rows)
    print(f"1000 episodes through Ray in {wall:.1f} s")


def test_training_jobs_run_as_ray_tasks_and_match_in_process_training(ray_cluster, tmp_path):
    from safetensors.numpy import load_file

    from dvac.bench.data import collect
    from dvac.bench.pipeline import train_policies
    from dvac.bench.presets import BenchPreset
    from dvac.bench.train.jobs import TrainJob, run_train_job

    data = collect("reach", 2, seed=0, out_dir=tmp_path / "data" / "reach-v3")
    preset = BenchPreset(name="t", cases=(("reach-v3", "clean"),), demos_per_task=2, train_seeds=(0, 1),
                         policy={"width": 32, "depth": 1, "num_heads": 2, "chunk_size": 8}, num_steps=4,
                         train_preset="smoke", train={"steps": 10, "warmup_steps": 2, "log_every": 5})
    checkpoints = train_policies(preset, tmp_path / "ray", {"reach-v3": data}, progress=False, runner=RayRunner())
    assert sorted(checkpoints) == [("reach-v3", 0), ("reach-v3", 1)]
    here = run_train_job(TrainJob(name="here", datasets=(str(data),), out_dir=str(tmp_path / "here"), num_steps=4,
                                  policy=preset.policy, train_preset="smoke", train={**preset.train, "seed": 1}))
    assert not here["reused"] and here["num_threads"] == 1
    remote = load_file(str(checkpoints[("reach-v3", 1)] / "model.safetensors"))
    local = load_file(str(tmp_path / "here" / "model.safetensors"))
    assert remote.keys() == local.keys() and all((remote[k] == local[k]).all() for k in local)  # bit for bit


def test_a_job_graph_runs_training_then_its_units_streamed_and_skips_what_needs_a_failure(
        ray_cluster, checkpoint, reference, tmp_path):
    """``RayRunner.run_graph``: plain jobs as tasks, units as streaming tasks (records written by the driver,
    the same episodes as in-process), each unit after the job it needs; a unit that needs a failed job is
    skipped, and the failure is named."""
    from dvac.bench.runner import JobGraph

    def _stand_in_training(name: str) -> str:  # local: Ray pickles it by value (workers cannot import tests)
        return name

    def _failing_training(name: str) -> str:
        raise ValueError(f"{name} has no data")

    units = _units(tmp_path, checkpoint, METHODS, EPISODES)
    graph = JobGraph()
    train = graph.add("train", _stand_in_training, "train")
    bad = graph.add("bad", _failing_training, "bad")
    for unit in units:
        graph.add(unit.key, run_unit, unit, needs=(train,), rank=1)
    orphan = dataclasses.replace(units[0], method="fixed-8")
    graph.add(orphan.key, run_unit, orphan, needs=(bad,), rank=1)
    done = []
    with pytest.raises(RuntimeError, match=r"1 work unit\(s\) failed; first: bad: .*bad has no data.*1 job\(s\) that "
                                           r"need a failed one did not run \(first: reach-v3__clean__fixed-8\)"):
        for job, result in RayRunner(seeds_per_task=3).run_graph(graph):
            done.append(job.name)
            if job.name != "train":
                assert result.episodes_done == result.episodes_total == EPISODES
    assert done[0] == "train" and sorted(done[1:]) == sorted(u.key for u in units)
    assert all(job.start_s >= train.end_s for job in graph.jobs if job.item in units)
    _assert_same_episodes(tmp_path, reference, EPISODES)
