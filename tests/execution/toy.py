"""A strategy family from outside the package, for the registry tests: ``every-N``, a fixed horizon by another name.

Import as ``from execution.toy import EveryFamily``; register it only for a block (``dvac.execution.registered``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from dvac.execution import DEPLOYABLE, FixedHorizon, Needs


@dataclass(frozen=True)
class Every:
    n: int

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"every-N needs n >= 1, got n={self.n}")


class EveryFamily:
    """``every-N``: N actions per chunk, exactly fixed-N (so its episodes equal fixed-N's, noise and all)."""

    kind = "test-every"
    role = DEPLOYABLE
    syntax = "'every-N' (e.g. every-3)"
    examples = ("every-3",)
    _pattern = re.compile(r"^every-(\d+)$")

    def __init__(self, *, also_claims: str | None = None, examples: tuple[str, ...] | None = None, kind=None, role=None):
        self.also_claims = also_claims  # a name another family owns: the registry must refuse it at parse time
        if examples is not None:
            self.examples = examples
        if kind is not None:
            self.kind = kind
        if role is not None:
            self.role = role

    def parse(self, name):
        if name == self.also_claims:
            return Every(99)
        m = self._pattern.match(name)
        return Every(int(m.group(1))) if m else None

    def name(self, config):
        return f"every-{config.n}"

    def strategy(self, config, chunk_size):
        return {"kind": self.kind, "n": config.n}

    def check(self, config, chunk_size):
        if config.n > chunk_size:
            raise ValueError(f"every-{config.n} executes n={config.n} > the policy's chunk size H={chunk_size}")

    def needs(self, config):
        return Needs()

    def build(self, config, policy, context):
        return FixedHorizon(policy, config.n, num_envs=context.num_envs, record=context.record)
