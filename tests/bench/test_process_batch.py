"""ProcessEnvBatch: the SeededEnvBatch interface in worker processes, bit-identical episodes, no orphans."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

pytest.importorskip("metaworld")
torch = pytest.importorskip("torch")

from bench.faults import HANG_S  # noqa: E402
from dvac.bench.envs import EnvConfig, SeededEnvBatch  # noqa: E402
from dvac.bench.envs.process_batch import ProcessEnvBatch, make_env_batch  # noqa: E402
from dvac.bench.evaluate import EvalConfig, WorkUnit, run_unit  # noqa: E402
from dvac.records import read_jsonl  # noqa: E402
from dvac.rundir import UnitKey, episodes_path  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny untrained policy of the MetaWorld shapes, H = 8 (evaluation plumbing needs no skill)."""
    from bench.policies import TINY, make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy", random_weights=False, **TINY)


def _records(run_dir, condition, method):
    recs = read_jsonl(episodes_path(run_dir, UnitKey("reach-v3", condition, method)))
    # Wall times differ from run to run; the fingerprint names the settings, env_workers among them.
    return sorted(({k: v for k, v in r.items() if not k.endswith("time_s") and k != "fingerprint"} for r in recs),
                  key=lambda r: r["seed"])


def test_episodes_bit_identical_to_the_in_process_batch(checkpoint, tmp_path):
    # perturbed: the condition with the most per-episode state (schedule, RNG, displaced bodies, labels)
    condition, method = "perturbed", "dvac-alpha2-L3"
    seeds = tuple(1_000_000 + i for i in range(5))
    out = {}
    for workers in (0, 2):
        unit = WorkUnit(run_dir=str(tmp_path / f"w{workers}"), checkpoint=str(checkpoint), task="reach-v3",
                        condition=condition, method=method, seeds=seeds,
                        env={"max_episode_steps": 40}, eval={"num_envs": 3, "num_steps": 4, "tail": 3,
                                                             "env_workers": workers})
        run_unit(unit)
        out[workers] = _records(tmp_path / f"w{workers}", condition, method)
    assert len(out[0]) == 5 and [r["seed"] for r in out[0]] == list(seeds)
    assert any(r["perturbation"] for r in out[0]), "no displacement happened: the comparison would miss them"
    assert out[2] == out[0]  # every field of every record, bit for bit (JSON floats round-trip exactly)


def test_same_interface_and_errors_as_seeded_env_batch():
    cfg = EnvConfig(task="reach-v3", condition="clean", max_episode_steps=3)
    with SeededEnvBatch(cfg, 3) as local, ProcessEnvBatch(cfg, 3, workers=2) as remote:
        assert remote.num_slots == 3 and remote.num_workers == 2
        assert (remote.observation_dim, remote.action_dim) == (local.observation_dim, local.action_dim)
        for slot, seed in enumerate((1_000_000, 1_000_001, 1_000_002)):
            np.testing.assert_array_equal(remote.reset_slot(slot, seed), local.reset_slot(slot, seed))
        assert remote.seeds == local.seeds and remote.running.all()
        rng = np.random.default_rng(0)
        for _ in range(3):
            actions = rng.uniform(-1, 1, (2, 4))
            a, b = local.step(actions, [2, 0]), remote.step(actions, [2, 0])
            np.testing.assert_array_equal(a.obs, b.obs)
            np.testing.assert_array_equal(a.done, b.done)
            assert [s is None for s in a.summaries] == [s is None for s in b.summaries]
        assert remote.seeds == local.seeds == (None, 1_000_001, None)
        with pytest.raises(RuntimeError, match=r"slots \[0\] have no running episode"):
            remote.step(np.zeros((1, 4)), [0])
        with pytest.raises(ValueError, match=r"actions must have shape \(1, 4\)"):
            remote.step(np.zeros((2, 4)), [1])
        with pytest.raises(ValueError, match="env_ids must not repeat"):
            remote.step(np.zeros((2, 4)), [1, 1])
        with pytest.raises(ValueError, match="slot must be an integer <= 2"):
            remote.reset_slot(3, 1)
    with pytest.raises(RuntimeError, match="closed"):
        remote.reset_slot(0, 1)
    with pytest.raises(ValueError, match="workers must be an integer >= 0"):
        make_env_batch(cfg, 2, workers=-1)
    with pytest.raises(ValueError, match="env_workers must be an integer >= 0"):
        EvalConfig(env_workers=-1)
    assert isinstance(make_env_batch(cfg, 1, workers=0), SeededEnvBatch)


def test_dead_worker_is_an_error_not_a_hang():
    cfg = EnvConfig(task="reach-v3", condition="clean", max_episode_steps=50)
    batch = ProcessEnvBatch(cfg, 2, workers=2)
    try:
        batch.reset_slot(0, 1_000_000)
        batch.reset_slot(1, 1_000_001)
        os.kill(batch._procs[1].pid, signal.SIGKILL)
        with pytest.raises(RuntimeError, match="environment worker 1 of reach-v3 died"):
            batch.step(np.zeros((2, 4)), [0, 1])
    finally:
        batch.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by its parent) counts as dead
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_workers_die_with_a_killed_parent(tmp_path):
    script = textwrap.dedent("""
        import sys, time
        from dvac.bench.envs import EnvConfig
        from dvac.bench.envs.process_batch import ProcessEnvBatch
        if __name__ == "__main__":
            batch = ProcessEnvBatch(EnvConfig(task="reach-v3", condition="clean"), 2, workers=2)
            print(*[p.pid for p in batch._procs], flush=True)
            time.sleep(600)
    """)
    path = tmp_path / "parent.py"
    path.write_text(script)
    proc = subprocess.Popen([sys.executable, str(path)], stdout=subprocess.PIPE, text=True)
    pids = [int(p) for p in proc.stdout.readline().split()]
    assert len(pids) == 2 and all(_alive(p) for p in pids)
    proc.kill()  # SIGKILL: no atexit, no finally, no close()
    proc.wait()
    deadline = time.monotonic() + HANG_S  # the kernel kills them at once; this only bounds a failure
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.05)
    assert not any(_alive(p) for p in pids), "environment workers outlived their killed parent"
