"""Training and evaluation in one pool: a case's units start when its checkpoint is done, trainings first."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from dvac.bench.fingerprint import StaleEpisodesError
from dvac.bench.runner import JobGraph, LocalProcessRunner, SerialRunner, simulate


def _note(log: str, line: str) -> None:
    with open(log, "a") as f:  # one short append per line: whole lines even from several processes
        f.write(line + "\n")


def _lines(log: str) -> list[str]:
    return Path(log).read_text().splitlines() if Path(log).exists() else []


def _fake_train(item: dict) -> bool | None:
    """A stand-in for a training job (in a worker process): notes its start and end; with ``wait_for_eval``
    it runs until some evaluation unit has started and returns whether one did (False only after
    ``timeout_s``, which bounds a failing test; a passing one never waits for it)."""
    _note(item["log"], f"start {item['name']}")
    saw = None
    if item.get("wait_for_eval"):
        deadline = time.monotonic() + item["timeout_s"]
        saw = False
        while time.monotonic() < deadline:
            if any(line.startswith("start E") for line in _lines(item["log"])):
                saw = True
                break
            time.sleep(0.02)
    _note(item["log"], f"end {item['name']}")
    return saw


def _fake_unit(item: dict) -> str:
    _note(item["log"], f"start {item['name']}")
    return item["name"]


def _three_cases(log: str, *, t3: dict | None = None) -> JobGraph:
    """T1..T3 (rank 0), then each case's unit E1..E3 (rank 1), E_i needing T_i."""
    graph = JobGraph()
    trainings = [graph.add(f"T{i}", _fake_train, {"log": log, "name": f"T{i}", **(t3 if i == 3 and t3 else {})})
                 for i in (1, 2, 3)]
    for i, t in enumerate(trainings, start=1):
        graph.add(f"E{i}", _fake_unit, {"log": log, "name": f"E{i}"}, needs=(t,), rank=1)
    return graph


def test_local_runner_evaluates_a_finished_case_while_the_third_training_runs(tmp_path):
    """3 trainings on 2 workers: the worker freed by the first two trainings evaluates a finished case while
    the third trains (T3 runs until an evaluation unit has started: it returns True only if one did)."""
    log = str(tmp_path / "log")
    graph = _three_cases(log, t3={"wait_for_eval": True, "timeout_s": 120.0})
    results = {job.name: result for job, result in LocalProcessRunner(2).run_graph(graph)}
    assert set(results) == {"T1", "T2", "T3", "E1", "E2", "E3"}
    assert results["T3"] is True  # an evaluation started while T3 was still training
    lines = _lines(log)
    starts = [line.split()[1] for line in lines if line.startswith("start")]
    assert sorted(starts[:3]) == ["T1", "T2", "T3"]  # a ready training goes before any ready unit
    assert lines.index("start E3") > lines.index("end T3")  # a case waits for its own checkpoint
    assert all(job.state == "done" for job in graph.jobs)


def test_the_schedule_on_simulated_workers_trainings_first_then_the_dearest_ready_unit():
    graph = JobGraph()
    trainings = [graph.add(f"T{i}", None, None) for i in (1, 2, 3)]
    for i, t in enumerate(trainings, start=1):  # added dearest first, as pipeline.schedule orders them
        for j in ("dear", "cheap"):
            graph.add(f"E{i}-{j}", None, None, needs=(t,), rank=1)
    seconds = {"dear": 3.0, "cheap": 1.0}
    makespan = simulate(graph, 2, lambda job: 10.0 if job.name[0] == "T" else seconds[job.name.split("-")[1]])
    start = {job.name: job.start_s for job in graph.jobs}
    assert (start["T1"], start["T2"], start["T3"]) == (0.0, 0.0, 10.0)  # T3 before the units ready at 10
    assert (start["E1-dear"], start["E1-cheap"], start["E2-dear"], start["E2-cheap"]) == (10.0, 13.0, 14.0, 17.0)
    assert (start["E3-dear"], start["E3-cheap"]) == (20.0, 20.0)
    assert makespan == 23.0
    # the same durations with every unit after every training (the stages one after the other): the units
    # start at 20, when both workers are free, E1-dear/E1-cheap, E2-dear at 21, E2-cheap at 23, E3 at 24
    staged = JobGraph()
    trainings = [staged.add(f"T{i}", None, None) for i in (1, 2, 3)]
    for i in (1, 2, 3):
        for j in ("dear", "cheap"):
            staged.add(f"E{i}-{j}", None, None, needs=tuple(trainings), rank=1)
    assert simulate(staged, 2, lambda job: 10.0 if job.name[0] == "T" else seconds[job.name.split("-")[1]]) == 27.0


def test_a_failed_training_skips_its_case_names_itself_and_the_rest_runs(tmp_path):
    log = str(tmp_path / "log")
    graph = JobGraph()
    t1 = graph.add("T1", _fake_train, {"log": log, "name": "T1"})
    t2 = graph.add("T2", _raise, "no data")
    graph.add("E1", _fake_unit, {"log": log, "name": "E1"}, needs=(t1,), rank=1)
    graph.add("E2", _fake_unit, {"log": log, "name": "E2"}, needs=(t2,), rank=1)
    done = []
    with pytest.raises(RuntimeError, match=r"1 work unit\(s\) failed; first: T2: no data\. 1 job\(s\) that need a "
                                           r"failed one did not run \(first: E2\)\. Run the same command again"):
        for job, _ in SerialRunner().run_graph(graph):
            done.append(job.name)
    assert done == ["T1", "E1"]
    assert [job.state for job in graph.jobs] == ["done", "failed", "done", "skipped"]


def _raise(message: str) -> None:
    raise ValueError(message)


def test_a_refused_unit_is_raised_as_it_is_after_the_others_run(tmp_path):
    """A unit's check (its stale episodes, read once its checkpoint exists) refuses it: it never runs, the
    other jobs do, and the refusal itself is raised (one line naming the file), not a generic failure."""
    log = str(tmp_path / "log")
    graph = JobGraph()
    t1 = graph.add("T1", _fake_train, {"log": log, "name": "T1"})

    def stale() -> None:
        raise StaleEpisodesError("episodes/x.jsonl was made by another checkpoint")

    graph.add("E1", _fake_unit, {"log": log, "name": "E1"}, needs=(t1,), rank=1, check=stale)
    graph.add("E2", _fake_unit, {"log": log, "name": "E2"}, needs=(t1,), rank=1)
    with pytest.raises(StaleEpisodesError, match="episodes/x.jsonl"):
        list(SerialRunner().run_graph(graph))
    assert _lines(log) == ["start T1", "end T1", "start E2"]
    assert [job.state for job in graph.jobs] == ["done", "refused", "done"]


def test_a_job_can_only_need_a_job_of_its_graph():
    other = JobGraph().add("T", None, None)
    with pytest.raises(ValueError, match="job 'E' needs 'T', which is not in this graph"):
        JobGraph().add("E", None, None, needs=(other,))
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got workers=0"):
        simulate(JobGraph(), 0, lambda job: 1.0)


def test_bench_wires_each_case_s_units_to_its_own_training(tmp_path, monkeypatch):
    """``train_and_evaluate`` on the quick preset, played on 2 simulated workers: every unit needs exactly
    its case's training job, trainings go first, and the first two cases' units start while the third
    policy trains; the plan (run.json) is written before any job."""
    import dvac.bench.pipeline as pipeline
    import dvac.bench.train.jobs as jobs
    from dvac.bench.pipeline import get_preset, train_and_evaluate

    checked: list[str] = []
    monkeypatch.setattr(jobs, "run_train_job", _fake_train)
    monkeypatch.setattr(pipeline, "prepare_units", lambda units, redo=False: checked.extend(u.key for u in units))

    class _Simulated:
        num_workers = 2

        def run_graph(self, graph):
            assert json.loads((tmp_path / "run.json").read_text())["status"] == "running"
            self.graph = graph
            simulate(graph, 2, lambda job: 100.0 if job.fn is _fake_train else 1.0)
            return iter(())

    preset = get_preset("quick")
    runner = _Simulated()
    units, timings = train_and_evaluate(preset, tmp_path, {t: tmp_path / "data" / t for t in preset.tasks}, runner,
                                        progress=False)
    trainings = [job for job in runner.graph.jobs if job.fn is _fake_train]
    assert [job.item.name for job in trainings] == [f"{t}-s0" for t in preset.tasks]
    for job in runner.graph.jobs:
        if job.fn is not _fake_train:
            assert job.needs == (next(t for t in trainings if t.item.out_dir == job.item.checkpoint),)
    assert sorted(checked) == sorted(u.key for u in units)  # every unit checked once, when it was taken
    by_name = {t["name"]: t for t in timings}
    third = by_name[f"{preset.tasks[2]}-s0"]
    assert (third["kind"], third["start_s"], third["end_s"]) == ("train", 100.0, 200.0)
    during = [t for t in timings if t["kind"] == "eval" and t["start_s"] < third["end_s"]]
    first_two = {u.key for u in units if u.task in preset.tasks[:2]}
    assert len(first_two) == 2 * len(units) // 3 and {t["name"] for t in during} == first_two


@pytest.mark.slow
def test_bench_on_two_workers_trains_and_evaluates_in_one_pool_and_a_rerun_reuses_everything(tmp_path):
    """The smoke recipe on 3 tasks (tiny budgets) through ``run_bench`` with 2 workers: every unit starts
    only after its own checkpoint's job ended (measured timings in run.json), and the same command again
    reuses every checkpoint and episode, leaving the episode files as they were."""
    from dvac.bench.pipeline import run_bench
    from dvac.bench.presets import get_preset

    preset = get_preset("smoke").with_cases(tasks=["button-press-topdown-v3", "reach-v3", "drawer-close-v3"])
    preset = preset.with_overrides(demos_per_task=2, episodes=1, methods=("fixed-4",),
                                   train={**preset.train, "steps": 15, "weak_checkpoint_at": None})
    run_dir = tmp_path / "run"
    summary = run_bench(preset, run_dir, workers=2, progress=False, report=False)
    assert sum(row["episodes"] for row in summary["rows"]) == 3
    manifest = json.loads((run_dir / "run.json").read_text())
    assert manifest["status"] == "complete" and manifest["stage_s"]["overlapped"] is True
    timings = {t["name"]: t for t in manifest["job_s"]}
    for task in preset.tasks:
        unit, training = timings[f"{task}__clean__fixed-4"], timings[f"{task}-s0"]
        assert (unit["kind"], training["kind"]) == ("eval", "train")
        assert unit["start_s"] >= training["end_s"]
    episodes = {p.name: p.read_bytes() for p in (run_dir / "episodes").glob("*.jsonl")}
    assert len(episodes) == 3
    run_bench(preset, run_dir, workers=2, progress=False, report=False)
    assert {p.name: p.read_bytes() for p in (run_dir / "episodes").glob("*.jsonl")} == episodes
