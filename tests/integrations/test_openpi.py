"""openpi-style policy servers: the NumPy-only broker, per environment, and the server-side fields."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import dvac
from dvac.integrations import DVACActionChunkBroker, dvac_server_outputs

H, A = 8, 3


class FakeServer:
    """An openpi-like per-observation server: actions[k] = [obs id, k, 0]; scripted variance per call."""

    def __init__(self, send: str = "variance", tail: int = 4) -> None:
        self.send = send
        self.tail = tail
        self.calls: list[int] = []
        self.resets = 0

    def infer(self, obs: dict) -> dict:
        env, step = int(obs["env"]), int(obs["step"])
        self.calls.append(env)
        actions = np.stack([np.full(H, env + 100.0 * step), np.arange(H, dtype=float), np.zeros(H)], axis=-1)
        rng = np.random.default_rng(env * 1000 + step)
        # estimates whose spread grows along the chunk, differently per environment and step
        spread = np.linspace(0.01, 1.0, H) * (1 + env) * (1 + (step % 3))
        z = actions[None] + rng.normal(size=(6, H, A)) * spread[None, :, None] * np.linspace(0, 1, 6)[:, None, None]
        out = {"actions": actions, "state": np.zeros(2), "policy_timing": {"infer_ms": 1.0}}
        out.update(dvac_server_outputs(z, tail=self.tail, send=self.send))
        return out

    def reset(self) -> None:
        self.resets += 1


def obs_for(env: int, step: int) -> dict:
    return {"env": np.asarray(env), "step": np.asarray(step), "image": np.zeros((4, 4, 3), dtype=np.uint8)}


def test_server_outputs_are_the_tail_variance():
    z = np.random.default_rng(0).normal(size=(6, H, A))
    out = dvac_server_outputs(z, tail=4)
    np.testing.assert_allclose(out["dvac_variance"], z[-4:].var(axis=0).sum(-1), rtol=1e-6)
    assert out["dvac_variance"].dtype == np.float32 and out["dvac_variance"].shape == (H,)
    assert dvac_server_outputs(z, tail=4, send="estimates")["dvac_estimates"].shape == (4, H, A)
    with pytest.raises(ValueError, match="send must be"):
        dvac_server_outputs(z, send="both")
    with pytest.raises(ValueError, match="tail must be"):
        dvac_server_outputs(z, tail=7)


def test_single_env_broker_returns_one_action_and_replans_after_n_exec():
    server = FakeServer()
    broker = DVACActionChunkBroker(server, dvac.DVAC(alpha=0.5, tail=4), record=True)
    plan_step = 0
    for step in range(20):
        action = broker.infer(obs_for(0, step))["actions"]
        assert action.shape == (A,)
        rec = broker.records[-1]
        if rec.step == step:
            plan_step = step
        # the action is index (step - plan_step) of the chunk planned at plan_step
        np.testing.assert_array_equal(action, [100.0 * plan_step, step - plan_step, 0.0])
    lengths = [r.n_exec for r in broker.records]
    assert len(server.calls) == len(lengths) and len(set(lengths)) > 1
    broker.reset()
    assert server.resets == 1
    broker.infer(obs_for(0, 50))
    assert broker.records[-1].step == 0  # a new episode replans at once


@pytest.mark.parametrize("send", ["variance", "estimates"])
def test_multi_env_broker_decides_per_env_and_calls_only_empty_queues(send):
    b = 3
    server = FakeServer(send=send)
    rule = dvac.DVAC(alpha=0.5, tail=4)
    broker = DVACActionChunkBroker(server, rule, num_envs=b, record=True)
    for step in range(24):
        actions = broker.infer([obs_for(e, step) for e in range(b)])["actions"]
        assert actions.shape == (b, A)
    records = broker.records
    for env in range(b):
        own = [r for r in records if r.env_id == env]
        solo = dvac.DVAC(alpha=0.5, tail=4)
        assert [r.n_exec for r in own] == [int(solo.decide(np.asarray([r.variance]))[0]) for r in own]
    assert sorted(server.calls) == sorted(r.env_id for r in records)
    per_step = {}
    for r in records:
        per_step.setdefault(r.step, []).append(r.env_id)
    assert any(0 < len(v) < b for v in per_step.values()), "decisions never diverged: vacuous test"


def test_bad_servers_and_observations_are_refused():
    class NoVariance:
        def infer(self, obs):
            return {"actions": np.zeros((H, A)), "state": np.zeros(2)}

    with pytest.raises(ValueError, match=r"'dvac_variance' \(H,\) or 'dvac_estimates'.*got keys \['actions', 'state'\]"):
        DVACActionChunkBroker(NoVariance()).infer(obs_for(0, 0))
    with pytest.raises(ValueError, match="infer"):
        DVACActionChunkBroker(object())
    with pytest.raises(ValueError, match="list of 2 observation dicts"):
        DVACActionChunkBroker(FakeServer(), num_envs=2).infer(obs_for(0, 0))

    class WrongShape(FakeServer):
        def infer(self, obs):
            out = super().infer(obs)
            out["dvac_variance"] = out["dvac_variance"][:-1]
            return out

    with pytest.raises(ValueError, match=r"'dvac_variance' must have shape \(H,\)"):
        DVACActionChunkBroker(WrongShape()).infer(obs_for(0, 0))


def test_the_broker_imports_no_framework():
    code = (
        "import sys; import dvac.integrations.openpi as o; import dvac; "
        "bad = [m for m in ('torch', 'jax', 'diffusers') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
