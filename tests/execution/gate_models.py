"""Hand-built gate artifacts for tests: a plausible one, and two different ones whose SHA-256 share 8 hex digits."""

from __future__ import annotations

import functools
import hashlib
import json

from dvac.execution.gate import GateModel


def plausible_gate(coef_step: float = -1.0) -> GateModel:
    """A gate over three features, as a fit might give: short N early in the episode, after a long N, or when
    the chunk's peak variance stands out of the window; arms 4 and 8 (the README's)."""
    return GateModel(feature_names=("step", "v_max_z", "prev_n_exec"), mean=[40.0, 0.0, 6.0], scale=[30.0, 1.0, 2.0],
                     coef=[coef_step, 0.8, 0.5], intercept=0.2, short_n=4, long_n=8,
                     provenance={"fit": "hand-built for tests", "tasks": ["reach-v3"]})


@functools.cache
def colliding_gates() -> tuple[GateModel, GateModel]:
    """Two different artifacts whose SHA-256 start with the same 8 hex digits (a birthday search over a
    provenance nonce: about 80,000 hashes, deterministic). The search hashes the artifact's canonical JSON
    with the nonce spliced in; the models' own :attr:`GateModel.sha256` is what the caller checks."""
    document = plausible_gate().to_document()
    document["provenance"] = {"nonce": 999_999_999}
    text = json.dumps(document, sort_keys=True, separators=(",", ":"))
    head, tail = text.split("999999999")
    prefix = hashlib.sha256(head.encode())
    seen: dict[str, int] = {}
    nonce = 0
    while True:
        h = prefix.copy()
        h.update(f"{nonce}{tail}".encode())
        sha8 = h.hexdigest()[:8]
        if sha8 in seen:
            break
        seen[sha8] = nonce
        nonce += 1
    base = plausible_gate().to_document()
    a, b = ({**base, "provenance": {"nonce": n}} for n in (seen[sha8], nonce))
    return GateModel.from_document(a), GateModel.from_document(b)
