"""LeRobot's async inference serving a DVAC policy: ``lerobot_policy_dvac.async_server`` over real gRPC on 127.0.0.1.

Runs where lerobot with its async extra (grpcio) is installed (``make test-lerobot``); skipped elsewhere.
The client side is LeRobot's own stub and messages (``RemotePolicyConfig``, ``TimedObservation``, the
chunked ``Observation`` stream, ``GetActions``), driven directly: ``RobotClient`` insists on connecting a
real robot from a ``RobotConfig``, so the test plays its part with a fake robot whose
``observation_features`` give the client's ``lerobot_features`` exactly as ``RobotClient`` computes them.
Every gRPC call has a deadline and the server is stopped in ``finally``: the test cannot hang.
"""

from __future__ import annotations

import json
import pickle  # nosec: LeRobot's own wire format
import shutil
import socket
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip(
    "lerobot",
    reason="lerobot is not installed here (it needs Python >= 3.12 and torch < 2.12): run `make test-lerobot`",
)
pytest.importorskip("grpc", reason="LeRobot's async extra (grpcio) is not installed")

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402

from integrations import _lerobot_tiny as tiny  # noqa: E402

DEADLINE_S = 120.0  # per gRPC call: generous for a loaded machine, finite so a broken server fails the test
STEPS = 8
INPUTS = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(tiny.STATE_DIM,)),
          "observation.images.cam": PolicyFeature(type=FeatureType.VISUAL, shape=(3, tiny.IMAGE, tiny.IMAGE))}


class FakeRobot:
    """What the async client reads from a robot: its observation features and observations (no hardware)."""

    observation_features = {**{f"j{i}.pos": float for i in range(tiny.STATE_DIM)}, "cam": (tiny.IMAGE, tiny.IMAGE, 3)}

    def get_observation(self, step: int) -> dict:
        rng = np.random.default_rng(step)
        joints = {f"j{i}.pos": float(np.sin(0.37 * step + i)) for i in range(tiny.STATE_DIM)}
        return {**joints, "cam": rng.integers(0, 256, (tiny.IMAGE, tiny.IMAGE, 3), dtype=np.uint8)}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """A tiny upstream SmolVLA checkpoint (camera key observation.images.cam) and two dvac_smolvla copies."""
    root = tmp_path_factory.mktemp("lerobot-async")
    policy = tiny.build("smolvla", input_features=INPUTS)
    upstream = root / "smolvla"
    policy.save_pretrained(upstream)
    for pipeline in tiny.processors(policy):
        pipeline.save_pretrained(upstream)
    paths = {"smolvla": upstream}
    for name, fields in {"dvac": {"dvac_alpha": 0.5, "dvac_tail": 5}, "forced": {"dvac_tau": 1e30}}.items():
        shutil.copytree(upstream, root / name)
        config = json.loads((root / name / "config.json").read_text())
        (root / name / "config.json").write_text(json.dumps({**config, "type": "dvac_smolvla", **fields}))
        paths[name] = root / name
    return paths


def test_the_async_server_serves_a_dvac_type_with_the_trusted_prefix_and_forced_n_exec_is_vanilla(
        checkpoints, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # LeRobot's async loggers write a logs/ folder in the working directory
    import grpc
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.async_inference.helpers import (
        RemotePolicyConfig,
        TimedObservation,
        map_robot_keys_to_lerobot_features,
    )
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks
    from lerobot_policy_dvac.async_server import start

    robot = FakeRobot()
    features = map_robot_keys_to_lerobot_features(robot)  # what RobotClient sends as lerobot_features
    config = PolicyServerConfig(host="127.0.0.1", port=free_port(), fps=10, inference_latency=0.0,
                                obs_queue_timeout=30.0)
    servicer, server, port = start(config)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    try:
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        grpc.channel_ready_future(channel).result(timeout=DEADLINE_S)

        def instruct(policy_type: str, path) -> None:
            stub.Ready(services_pb2.Empty(), timeout=DEADLINE_S)
            specs = RemotePolicyConfig(policy_type, str(path), features, actions_per_chunk=tiny.CHUNK)
            stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(specs)), timeout=DEADLINE_S)

        def episode(policy_type: str, path) -> tuple[list, list]:
            """STEPS observations, one chunk each: (chunks as (N, A) arrays, the server's N_exec per chunk)."""
            instruct(policy_type, path)
            chunks, n_exec = [], []
            for step in range(STEPS):
                raw = {**robot.get_observation(step), "task": "reach the origin"}
                obs = TimedObservation(timestamp=time.time(), timestep=step, observation=raw, must_go=True)
                stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation),
                                      timeout=DEADLINE_S)
                torch.manual_seed(step)  # the server samples on this process's global generator
                reply = stub.GetActions(services_pb2.Empty(), timeout=DEADLINE_S)
                assert reply.data, f"no chunk for observation {step} ({policy_type})"
                timed = pickle.loads(reply.data)  # nosec
                assert [a.get_timestep() for a in timed] == list(range(step, step + len(timed)))
                chunks.append(torch.stack([a.get_action() for a in timed]).numpy())
                n_exec.append(servicer.last_n_exec)
            return chunks, n_exec

        vanilla, _ = episode("smolvla", checkpoints["smolvla"])
        assert all(c.shape == (tiny.CHUNK, tiny.ACTION_DIM) for c in vanilla)
        forced, forced_n = episode("dvac_smolvla", checkpoints["forced"])
        assert forced_n == [tiny.CHUNK] * STEPS
        assert all(np.array_equal(f, v) for f, v in zip(forced, vanilla, strict=True))  # bit for bit

        chunks, n_exec = episode("dvac_smolvla", checkpoints["dvac"])
        lengths = [len(c) for c in chunks]
        assert lengths == n_exec == servicer.chunk_lengths  # each chunk is the rule's N_exec long
        assert len(set(lengths)) > 1 and min(lengths) < tiny.CHUNK  # DVAC active: the chunks vary
        assert all(np.array_equal(c, v[: len(c)]) for c, v in zip(chunks, vanilla, strict=True))  # vanilla's prefix

        with pytest.raises(grpc.RpcError):  # a dvac_* type on an upstream checkpoint is refused
            instruct("dvac_smolvla", checkpoints["smolvla"])
        with pytest.raises(grpc.RpcError):
            instruct("no_such_policy", checkpoints["smolvla"])
    finally:
        channel.close()
        server.stop(grace=None).wait(timeout=30)
        servicer.stop()


def test_the_server_refuses_a_dvac_type_on_an_upstream_checkpoint_naming_the_fix(checkpoints, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.async_inference.helpers import (
        RemotePolicyConfig,
        map_robot_keys_to_lerobot_features,
    )
    from lerobot.transport import services_pb2
    from lerobot_policy_dvac.async_server import DVACPolicyServer

    servicer = DVACPolicyServer(PolicyServerConfig(host="127.0.0.1", port=free_port()))
    servicer.shutdown_event.clear()

    class Context:
        def peer(self) -> str:
            return "test"

    def instructions(policy_type: str, path) -> object:
        specs = RemotePolicyConfig(policy_type, str(path), map_robot_keys_to_lerobot_features(FakeRobot()), 8)
        return services_pb2.PolicySetup(data=pickle.dumps(specs))

    with pytest.raises(ValueError, match=r"policy_type='dvac_smolvla' but .* is a 'smolvla' checkpoint: set \"type\""):
        servicer.SendPolicyInstructions(instructions("dvac_smolvla", checkpoints["smolvla"]), Context())
    with pytest.raises(ValueError, match=r"policy_type='no_such_policy' is not served; served types: \[.*'dvac_pi05'"):
        servicer.SendPolicyInstructions(instructions("no_such_policy", checkpoints["smolvla"]), Context())


def test_the_entry_point_mirrors_lerobots_server_flags(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(repo / "plugins" / "lerobot_policy_dvac" / "src"),
                                                         str(repo / "src")])}
    done = subprocess.run([sys.executable, "-m", "lerobot_policy_dvac.async_server", "--help"], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert all(flag in done.stdout for flag in ("--host", "--port", "--fps", "--inference_latency", "--obs_queue_timeout"))
