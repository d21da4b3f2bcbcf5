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
