"""TraceRecorder: what an executor decided, per call, written in the benchmark's episode schema and read back."""

from __future__ import annotations

import json

import numpy as np
import pytest

import dvac
from dvac.bench.analysis import analyze, load_run
from dvac.recording import TraceRecorder
from dvac.rundir import FORMAT_VERSION


class ScriptedPolicy:
    """Chunks whose variance is a known function of (environment, step): V_k = s_env * (1 + k) * g(step)."""

    chunk_size, action_dim, nfe = 8, 2, 7

    def __init__(self, variance_free: bool = False) -> None:
        self.variance_free = variance_free
        self.calls = []

    def predict_chunk(self, obs):
        env, step = obs[:, 0].astype(int), obs[:, 1]
        self.calls.append(env.tolist())
        k = np.arange(self.chunk_size)
        variance = (1.0 + env[:, None]) * 1e-3 * (1 + k[None]) * (1.5 + np.sin(0.7 * step[:, None] + k[None]))
        actions = np.stack([np.full((self.chunk_size, 2), e + 0.01 * s) for e, s in zip(env, step, strict=True)])
        return dvac.ChunkOutput(actions=actions, variance=None if self.variance_free else variance, nfe=self.nfe)


def obs_at(step: int, envs=(0, 1, 2)) -> np.ndarray:
    return np.array([[e, step] for e in envs], dtype=np.float64)


def run_episodes(executor, recorder, steps_per_env, *, operating=None):
    """Step all environments; each ends after its own number of steps (then waits for the others)."""
    b = executor.num_envs
    for t in range(max(steps_per_env)):
        active = [e for e in range(b) if t < steps_per_env[e]]
        executor.act(obs_at(t, active), env_ids=active)
    out = []
    for env in range(b):
        labels = None if operating is None else operating[env]
        out.append(recorder.end_episode(env, success=env % 2 == 0, operating=labels))
        executor.reset([env])
    return out


def test_every_call_is_written_and_read_back_exactly(tmp_path):
    recorder = TraceRecorder(tmp_path, task="pick", method="dvac-alpha1")
    policy = ScriptedPolicy()
    executor = recorder.attach(dvac.DVACExecutor(policy, dvac.DVAC(alpha=1.0, tail=3), num_envs=3, record=True))
    steps = [23, 17, 30]
    operating = [np.arange(n) % 5 == 0 for n in steps]
    written = run_episodes(executor, recorder, steps, operating=operating)

    run = load_run(tmp_path)
    (key,) = run.units
    assert (key.task, key.condition, key.method) == ("pick", "recorded", "dvac-alpha1")
    episodes = run.episodes[key]
    assert [ep.seed for ep in episodes] == [0, 1, 2]
    for env, ep in enumerate(episodes):
        own = [r for r in executor.records if r.env_id == env]
        assert ep.steps == steps[env] and ep.success == (env % 2 == 0)
        assert ep.call_steps.tolist() == [r.step for r in own]
        assert ep.n_exec.tolist() == [r.n_exec for r in own]
        np.testing.assert_array_equal(ep.variance, np.array([r.variance for r in own]))  # exact float64 round trip
        np.testing.assert_array_equal(ep.tau, np.array([r.tau for r in own]))
        np.testing.assert_array_equal(ep.v_total, np.array([r.v_total for r in own]))
        assert ep.exec_lengths.tolist() == [min(r.n_exec, steps[env] - r.step) for r in own]
        assert ep.nfe == ScriptedPolicy.nfe * len(own) and ep.policy_calls == len(own)
        assert ep.operating.tolist() == operating[env].astype(int).tolist()
        assert ep.chunk_size == 8 and ep.strategy["kind"] == "dvac" and ep.strategy["alpha"] == 1.0
        trace = written[env]["trace"]
        assert all(c["nfe"] == ScriptedPolicy.nfe and c["latency_s"] > 0 for c in trace)
        assert written[env]["phase_labelled"] is True and written[env]["env_id"] == env
        assert ep.inference_time_s == pytest.approx(sum(c["latency_s"] for c in trace))
    # the recorded calls are exactly the sub-batches the policy saw (one latency per call, shared by its rows)
    assert sum(len(c) for c in policy.calls) == sum(ep.policy_calls for ep in episodes)
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION and meta["kind"] == "trace"
    assert meta["policy_latency_s"] > 0 and meta["expected_units"] == []
    # replaying the recorded setting on its own traces reproduces every decision
    calls = sum(ep.policy_calls for ep in episodes)
    analysis = analyze(tmp_path, write=False)
    assert analysis["online_consistency"] == [{"method": "dvac-alpha1", "calls": calls, "matching_calls": calls,
                                               "episodes": 3, "matching_episodes": 3}]


def test_steps_cut_the_calls_made_after_the_episode_ended(tmp_path):
    """LeRobot's rollout keeps stepping finished environments: calls at or after ``steps`` are dropped."""
    recorder = TraceRecorder(tmp_path)
    executor = recorder.attach(dvac.FixedHorizon(ScriptedPolicy(), 3, num_envs=2))
    for t in range(20):
        executor.act(obs_at(t, (0, 1)))
    records = recorder.end_episodes(success=[True, False], steps=[7, 20])
    assert [c["step"] for c in records[0]["trace"]] == [0, 3, 6]
    assert records[0]["exec_lengths"] == [3, 3, 1] and records[0]["steps"] == 7
    assert [c["step"] for c in records[1]["trace"]] == list(range(0, 20, 3))
    assert records[0]["strategy"] == {"kind": "fixed", "n": 3}
    assert all(c["tau"] is None for c in records[0]["trace"])
    assert records[0]["phase_labelled"] is False and records[0]["operating"] == [0] * 7
    assert recorder.open_episodes() == []


def test_default_steps_come_from_the_executor(tmp_path):
    recorder = TraceRecorder(tmp_path)
    executor = recorder.attach(dvac.FixedHorizon(ScriptedPolicy(), 4, num_envs=1))
    for t in range(10):
        executor.act(obs_at(t, (0,)))
    record = recorder.end_episode(0, success=True, labels={"reward": list(range(10))})
    assert record["steps"] == 10 and record["exec_lengths"] == [4, 4, 2]
    assert record["labels"] == {"reward": list(range(10))}


def test_recording_again_appends_and_survives_a_torn_line(tmp_path):
    first = TraceRecorder(tmp_path, task="t")
    executor = first.attach(dvac.DVACExecutor(ScriptedPolicy(), dvac.DVAC(tail=3), num_envs=3))
    run_episodes(executor, first, [10, 10, 10])
    with open(first.path, "a") as f:
        f.write('{"task": "t", "cut off by a crash')  # an interrupted write
    assert len(load_run(tmp_path).all_episodes) == 3  # readers skip the torn line
    first.close()  # one recorder on a directory at a time
    second = TraceRecorder(tmp_path, task="t")
    executor = second.attach(dvac.DVACExecutor(ScriptedPolicy(), dvac.DVAC(tail=3), num_envs=3))
    run_episodes(executor, second, [12, 5, 8])
    run = load_run(tmp_path)
    assert [ep.seed for ep in run.all_episodes] == list(range(6)) and not run.notes


def test_a_broker_records_through_the_same_recorder(tmp_path):
    from dvac.integrations import DVACActionChunkBroker

    class Server:
        def infer(self, obs):
            rng = np.random.default_rng(int(obs["seed"]))
            return {"actions": rng.normal(size=(6, 2)), "dvac_variance": rng.uniform(1e-3, 1e-2, size=6)}

    recorder = TraceRecorder(tmp_path, task="server", method="broker")
    broker = DVACActionChunkBroker(Server(), dvac.DVAC(tail=3), num_envs=2, recorder=recorder)
    for step in range(9):
        broker.infer([{"seed": step}, {"seed": 50 + step}])
    recorder.end_episodes(success=[True, True])
    episodes = load_run(tmp_path).all_episodes
    assert [ep.steps for ep in episodes] == [9, 9] and all(ep.policy_calls >= 2 for ep in episodes)


def test_bad_input_is_refused_by_name(tmp_path):
    with pytest.raises(ValueError, match="task must be a non-empty string without '__'"):
        TraceRecorder(tmp_path, task="a__b")
    with pytest.raises(ValueError, match="strategy must carry a non-empty string 'kind'"):
        TraceRecorder(tmp_path, strategy={"alpha": 2})
    recorder = TraceRecorder(tmp_path)
    executor = recorder.attach(dvac.FixedHorizon(ScriptedPolicy(), 2, num_envs=1))
    for t in range(4):
        executor.act(obs_at(t, (0,)))
    with pytest.raises(ValueError, match="operating must hold 4 labels"):
        recorder.end_episode(0, success=True, steps=4, operating=[0, 1])
    with pytest.raises(ValueError, match="success must be True or False"):
        recorder.end_episode(0, success="yes")
    with pytest.raises(ValueError, match="one value per open episode"):
        recorder.end_episodes(success=[True, False])
    with pytest.raises(ValueError, match="executor must be a dvac.ChunkExecutor"):
        recorder.attach(object())
    silent = TraceRecorder(tmp_path / "none")
    executor = silent.attach(dvac.FixedHorizon(ScriptedPolicy(variance_free=True), 2, num_envs=1))
    with pytest.raises(ValueError, match="needs the denoising variance"):
        executor.act(obs_at(0, (0,)))


def test_an_existing_hook_still_runs_and_attaching_twice_is_harmless(tmp_path):
    seen = []
    executor = dvac.DVACExecutor(ScriptedPolicy(), dvac.DVAC(tail=3), num_envs=1, on_decision=seen.append)
    recorder = TraceRecorder(tmp_path)
    recorder.attach(executor)
    recorder.attach(executor)
    for t in range(6):
        executor.act(obs_at(t, (0,)))
    record = recorder.end_episode(0, success=True)
    assert len(seen) == record["policy_calls"] > 0


def test_discard_rest_drops_the_surplus_open_episodes(tmp_path):
    """LeRobot's eval_policy runs whole batches and keeps only n_episodes: the rest are dropped, not written."""
    recorder = TraceRecorder(tmp_path)
    executor = recorder.attach(dvac.FixedHorizon(ScriptedPolicy(), 4, num_envs=2))
    for _batch in range(2):
        for t in range(8):
            executor.act(obs_at(t, (0, 1)))
        executor.reset()
    assert recorder.open_episodes() == [0, 1, 0, 1]
    with pytest.raises(ValueError, match="one value per open episode \\(4\\), got 3"):
        recorder.end_episodes(success=[True, False, True])
    written = recorder.end_episodes(success=[True, False, True], discard_rest=True)
    assert [r["env_id"] for r in written] == [0, 1, 0] and recorder.open_episodes() == []
    assert [ep.seed for ep in load_run(tmp_path).all_episodes] == [0, 1, 2]


# ---------------------------------------------------------------------------------- what is refused
def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _record_fixed(recorder, n=2, policy=None, steps=6, envs=1):
    """Record ``envs`` episodes of ``steps`` steps under fixed-``n``."""
    executor = recorder.attach(dvac.FixedHorizon(policy or ScriptedPolicy(), n, num_envs=envs))
    for t in range(steps):
        executor.act(obs_at(t, tuple(range(envs))))
    return recorder.end_episodes(success=[True] * envs)


@pytest.mark.parametrize("kind", ["eval", "bench", "old-bench", "no-run-json"])
def test_a_directory_of_another_kind_is_refused_and_left_unchanged(tmp_path, kind):
    """An eval or bench run (or an old run.json without ``kind``, told apart by its preset) is not a trace."""
    from dvac.records import append_jsonl
    from dvac.rundir import PlannedUnit, UnitKey, episodes_path, write_plan

    key = UnitKey("task", "recorded", "recorded")  # the recorder's default unit: it would append there
    if kind in ("eval", "bench"):
        write_plan(tmp_path, kind=kind, preset=kind, config={"episodes": 1}, versions={"dvac": "x"},
                   units=[PlannedUnit(key, (0,))])
    elif kind == "old-bench":
        (tmp_path / "run.json").write_text(json.dumps({"format_version": FORMAT_VERSION, "preset": "quick",
                                                       "config": {}, "versions": {}, "expected_units": []}))
    append_jsonl(episodes_path(tmp_path, key), [{"seed": 0, "success": True, "steps": 3}])
    before = _files(tmp_path)
    message = ("holds episode files but no run.json" if kind == "no-run-json"
               else f"holds a {kind.removeprefix('old-')} run .*not a trace run")
    with pytest.raises(ValueError, match=f"{message}.*record into another trace_dir"):
        TraceRecorder(tmp_path)
    assert _files(tmp_path) == before  # run.json, the episode file and no new .lock: untouched


def test_another_strategy_under_the_same_unit_is_refused(tmp_path):
    """Learnt on attach: checked at attach; given at construction: checked at construction."""
    with TraceRecorder(tmp_path) as first:
        executor = first.attach(dvac.DVACExecutor(ScriptedPolicy(), dvac.DVAC(alpha=2.0, tail=3), num_envs=2))
        run_episodes(executor, first, [9, 9])
    before = _files(tmp_path)
    (record,) = {json.dumps(r["fingerprint"]) for r in map(json.loads, first.path.read_text().splitlines())}
    fingerprint = json.loads(record)
    assert fingerprint["strategy"]["alpha"] == 2.0 and fingerprint["chunk_size"] == 8
    assert fingerprint["versions"]["dvac"] == dvac.records.package_versions(["dvac"])["dvac"]

    message = r"recorded\.jsonl holds 2 episode\(s\) recorded with a different strategy\.alpha \(recorded 2\.0, now 3\.0\)"
    with TraceRecorder(tmp_path) as second:
        with pytest.raises(ValueError, match=message):
            second.attach(dvac.DVACExecutor(ScriptedPolicy(), dvac.DVAC(alpha=3.0, tail=3), num_envs=2))
    with pytest.raises(ValueError, match=message):
        TraceRecorder(tmp_path, strategy=dvac.DVACConfig(alpha=3.0, tail=3))
    with pytest.raises(ValueError, match=r"different config\.checkpoint \(recorded null, now \"b\"\)"):
        TraceRecorder(tmp_path, config={"checkpoint": "b"})
    assert _files(tmp_path) == {**before, ".lock": _files(tmp_path)[".lock"]}  # no episode, no run.json change
    with TraceRecorder(tmp_path) as same:  # the same strategy appends
        executor = same.attach(dvac.DVACExecutor(ScriptedPolicy(), dvac.DVAC(alpha=2.0, tail=3), num_envs=2))
        run_episodes(executor, same, [5, 5])
    assert [ep.seed for ep in load_run(tmp_path).all_episodes] == [0, 1, 2, 3]


def test_another_chunk_size_or_a_second_strategy_in_one_recorder_is_refused(tmp_path):
    class Short(ScriptedPolicy):
        chunk_size = 4

    with TraceRecorder(tmp_path, strategy={"kind": "fixed", "n": 2}) as first:
        _record_fixed(first)
    with TraceRecorder(tmp_path, strategy={"kind": "fixed", "n": 2}) as second:
        executor = second.attach(dvac.FixedHorizon(Short(), 2, num_envs=1))
        with pytest.raises(ValueError, match=r"different chunk_size \(recorded 8, now 4\)"):
            executor.act(obs_at(0, (0,)))
        assert second.open_episodes() == []
    with TraceRecorder(tmp_path / "two") as recorder:
        recorder.attach(dvac.FixedHorizon(ScriptedPolicy(), 2, num_envs=1))
        with pytest.raises(ValueError, match=r"different strategy\.n \(before 2, now 3\)"):
            recorder.attach(dvac.FixedHorizon(ScriptedPolicy(), 3, num_envs=1))


def test_episodes_without_a_fingerprint_are_not_appended_to(tmp_path):
    with TraceRecorder(tmp_path) as first:
        (record,) = _record_fixed(first)
    del record["fingerprint"]
    first.path.write_text(json.dumps(record) + "\n")  # as an older dvac wrote it
    with pytest.raises(ValueError, match=r"holds 1 episode\(s\) without a fingerprint"):
        TraceRecorder(tmp_path)


def test_one_recorder_per_directory_at_a_time(tmp_path):
    """Two recorders of one unit would both number their episodes from 0: the second is refused until the
    first is closed (close(), a with block, or garbage collection)."""
    import gc
    import subprocess
    import sys
    from pathlib import Path

    from dvac.rundir import RunDirLocked

    first = TraceRecorder(tmp_path)
    with pytest.raises(RunDirLocked, match="held by another TraceRecorder of this process.*close\\(\\) it"):
        TraceRecorder(tmp_path)
    with pytest.raises(RunDirLocked, match="held by another TraceRecorder of this process"):
        TraceRecorder(tmp_path, method="other")  # a directory, not a unit, has one writer
    src = str(Path(dvac.__file__).resolve().parents[1])
    child = subprocess.run(
        [sys.executable, "-c", "import sys; from dvac.recording import TraceRecorder; TraceRecorder(sys.argv[1])",
         str(tmp_path)], capture_output=True, text=True, timeout=120,
        env={**__import__("os").environ, "PYTHONPATH": src})
    assert child.returncode != 0 and "RunDirLocked" in child.stderr and "in use by another dvac process" in child.stderr
    _record_fixed(first, envs=2)
    first.close()
    with pytest.raises(ValueError, match="is closed"):
        first.end_episode(0, success=True)

    with TraceRecorder(tmp_path) as second:
        _record_fixed(second)
    third = TraceRecorder(tmp_path)
    _record_fixed(third)  # attached: it and its executor refer to each other
    del third
    gc.collect()
    fourth = TraceRecorder(tmp_path)
    _record_fixed(fourth)
    fourth.close()
    assert [ep.seed for ep in load_run(tmp_path).all_episodes] == [0, 1, 2, 3, 4]


def test_no_phantom_episode_for_an_environment_without_one(tmp_path):
    """end_episode(7) on a 2-env executor, or ending one episode twice, would add a 0-step episode."""
    recorder = TraceRecorder(tmp_path)
    executor = recorder.attach(dvac.FixedHorizon(ScriptedPolicy(), 4, num_envs=2))
    for t in range(6):
        executor.act(obs_at(t, (0, 1)))
    with pytest.raises(ValueError, match=r"env_id=7 has no open episode \(open episodes: env_ids \[0, 1\]\)"):
        recorder.end_episode(7, success=True)
    with pytest.raises(ValueError, match="operating must hold 6 labels"):
        recorder.end_episode(1, success=True, operating=[1])
    written = recorder.end_episode(1, success=True)  # a refused call leaves the episode open
    assert written["steps"] == 6 and written["policy_calls"] == 2
    with pytest.raises(ValueError, match=r"env_id=1 has no open episode \(open episodes: env_ids \[0\]\)"):
        recorder.end_episode(1, success=True)
    zero = recorder.end_episode(0, success=False, steps=0)  # the one episode written without a call
    assert zero["policy_calls"] == 0 and zero["trace"] == []
    run = load_run(tmp_path)
    assert [(ep.steps, ep.policy_calls) for ep in run.all_episodes] == [(6, 2), (0, 0)]
    recorder.close()


def test_exec_lengths_count_adopted_chunks_and_what_they_ran(tmp_path):
    """A shadow oracle's non-adopted queries are no policy calls and execute nothing; a replan or, under
    latency, the next chunk taking over cuts a chunk: the executed lengths sum to the steps taken."""
    from dvac.execution import ShadowOracle

    with TraceRecorder(tmp_path / "shadow", strategy={"kind": "oracle-shadow", "eps": 0.035}) as recorder:
        # both action dimensions grow by 0.01 per step: the shadow plan departs by 0.01 sqrt(2) per step
        executor = recorder.attach(ShadowOracle(ScriptedPolicy(), 0.035, num_envs=1))
        for t in range(10):
            executor.act(obs_at(t, (0,)))
        record = recorder.end_episode(0, success=True)
    assert record["steps"] == 10 and len(record["trace"]) == 10  # every query is in the trace
    assert [c["step"] for c in record["trace"] if c.get("adopted", True)] == [0, 3, 6, 9]
    assert record["policy_calls"] == 4 and record["exec_lengths"] == [3, 3, 3, 1]
    assert [c["n_exec"] for c in record["trace"] if c.get("adopted", True)] == [8, 8, 8, 8]  # what it decided

    with TraceRecorder(tmp_path / "latency") as recorder:
        executor = recorder.attach(dvac.FixedHorizon(ScriptedPolicy(), 4, num_envs=1))
        executor.latency = 2  # a chunk planned at step t takes over at t + 2
        for t in range(10):
            executor.act(obs_at(t, (0,)))
        record = recorder.end_episode(0, success=True)
    assert [(c["step"], c.get("offset", 0)) for c in record["trace"]] == [(0, 0), (2, 2), (6, 2)]
    assert record["exec_lengths"] == [4, 4, 2] and sum(record["exec_lengths"]) == record["steps"] == 10
    assert len(load_run(tmp_path / "latency").all_episodes) == 1
