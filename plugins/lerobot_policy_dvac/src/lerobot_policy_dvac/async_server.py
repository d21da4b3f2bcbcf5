"""LeRobot's async policy server, serving the plugin's types: ``python -m lerobot_policy_dvac.async_server``.

LeRobot 0.6.1's ``PolicyServer`` refuses any ``policy_type`` outside its fixed ``SUPPORTED_POLICIES`` list
and never calls ``register_third_party_plugins``, so ``--policy_type=dvac_smolvla`` is refused by
``python -m lerobot.async_inference.policy_server``. :class:`DVACPolicyServer` is that server, unchanged
except that it imports this plugin (registering ``dvac_pi0``, ``dvac_pi05``, ``dvac_smolvla``,
``dvac_diffusion``) and accepts those types too. Same flags as LeRobot's server::

    python -m lerobot_policy_dvac.async_server --host=127.0.0.1 --port=8080 --fps=30 \\
        --inference_latency=0 --obs_queue_timeout=1

and the client is LeRobot's own ``python -m lerobot.async_inference.robot_client`` with
``--policy_type=dvac_smolvla --pretrained_name_or_path=CKPT`` (a checkpoint whose ``config.json`` says
``"type": "dvac_smolvla"``; an upstream checkpoint with its ``"type"`` changed, as for ``lerobot-eval``).

What the client receives: per observation, ONE chunk holding DVAC's trusted prefix, N = the rule's N_exec
actions (capped at the client's ``actions_per_chunk``, so set ``actions_per_chunk`` >= the chunk size H
to leave the cut to DVAC), postprocessed like the upstream chunk. The rule keeps one rolling window for
the server's single stream of observations; it restarts when a client sends its policy instructions.

Sizing the client. With d = ceil(latency_s * fps) control steps between sending an observation and
receiving its chunk, the client asks for the next chunk once ``queue / longest_chunk_received <=
chunk_size_threshold``; the longest chunk received is at least ``dvac_n_min``. Its queue does not run dry
while the server thinks when ``dvac_n_min >= d`` (a chunk is at least d actions long) and
``chunk_size_threshold >= d / dvac_n_min`` (it asks while at least d actions are left). A larger
threshold asks more often; the server then skips observations too close to the last one it ran
(LeRobot's own ``observations_similar`` filter), as for any policy.
"""

# No ``from __future__ import annotations``: draccus reads serve()'s annotation as a class, not a string.
import logging
import pickle  # nosec: the upstream server's own wire format
from dataclasses import asdict
from pprint import pformat
from typing import Any
from unittest import mock

import draccus
import grpc
from lerobot.async_inference import policy_server as _upstream
from lerobot.async_inference.configs import PolicyServerConfig

from dvac.integrations.lerobot_policy import DVACConfigFields

from . import UPSTREAM

__all__ = ["DVACPolicyServer", "SUPPORTED_POLICIES", "serve", "start"]

SUPPORTED_POLICIES = (*_upstream.SUPPORTED_POLICIES, *UPSTREAM)
"""LeRobot's served policy types and the plugin's."""


class DVACPolicyServer(_upstream.PolicyServer):
    """LeRobot's ``PolicyServer`` that also serves ``dvac_*`` types and returns DVAC's trusted prefix per chunk.

    After each served chunk of a DVAC policy, :attr:`chunk_lengths` holds the length of every chunk sent
    since the client's policy instructions and :attr:`last_n_exec` the rule's N_exec of the last one.
    """

    def __init__(self, config: PolicyServerConfig) -> None:
        super().__init__(config)
        self.chunk_lengths: list[int] = []
        self.last_n_exec: int | None = None

    def SendPolicyInstructions(self, request: Any, context: Any) -> Any:  # noqa: N802 (gRPC's name)
        specs = pickle.loads(request.data)  # nosec: as the upstream server does
        policy_type = getattr(specs, "policy_type", None)
        if policy_type not in SUPPORTED_POLICIES:
            raise ValueError(f"policy_type={policy_type!r} is not served; served types: {list(SUPPORTED_POLICIES)}")
        # The upstream method checks its module's list by name at call time: extended for this call only.
        with mock.patch.object(_upstream, "SUPPORTED_POLICIES", list(SUPPORTED_POLICIES)):
            reply = super().SendPolicyInstructions(request, context)
        if policy_type in UPSTREAM and self.policy is not None and not isinstance(self.policy.config, DVACConfigFields):
            loaded = getattr(self.policy.config, "type", type(self.policy.config).__name__)
            self.policy = None
            raise ValueError(f"policy_type={policy_type!r} but {specs.pretrained_name_or_path} is a {loaded!r} "
                             f"checkpoint: set \"type\": \"{policy_type}\" in its config.json (the weights load "
                             f"unchanged), or ask for policy_type={UPSTREAM[policy_type]!r} to serve it without DVAC")
        self.chunk_lengths = []
        self.last_n_exec = None
        if hasattr(self.policy, "dvac"):
            self.policy.reset()  # a new client: a fresh rolling window
        return reply

    def _get_action_chunk(self, observation: dict[str, Any]) -> Any:
        """(1, N, A): the policy's chunk (DVAC's trusted prefix for a dvac_* type), at most actions_per_chunk long."""
        chunk = super()._get_action_chunk(observation)
        driver = getattr(self.policy, "dvac", None)
        if driver is not None and driver.last_n_exec is not None:
            self.last_n_exec = int(driver.last_n_exec.min())
            self.chunk_lengths.append(int(chunk.shape[1]))
        return chunk


def start(config: PolicyServerConfig, *, max_workers: int = 4) -> tuple[DVACPolicyServer, grpc.Server, int]:
    """Start a :class:`DVACPolicyServer` on ``config.host:config.port`` (returns at once; it serves in threads).

    Returns (servicer, gRPC server, bound port); stop with ``server.stop(grace)`` and ``servicer.stop()``.
    """
    from concurrent import futures

    from lerobot.transport import services_pb2_grpc  # type: ignore[attr-defined]

    servicer = DVACPolicyServer(config)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    port = server.add_insecure_port(f"{config.host}:{config.port}")
    if port == 0:
        raise ValueError(f"could not bind the policy server to host={config.host!r} port={config.port}")
    server.start()
    servicer.logger.info(f"DVAC PolicyServer started on {config.host}:{port}")
    return servicer, server, port


@draccus.wrap()
def serve(cfg: PolicyServerConfig) -> None:
    """``python -m lerobot_policy_dvac.async_server``: LeRobot's ``serve`` with :class:`DVACPolicyServer`."""
    logging.info(pformat(asdict(cfg)))
    servicer, server, _ = start(cfg)
    server.wait_for_termination()
    servicer.logger.info("Server terminated")


if __name__ == "__main__":
    serve()
