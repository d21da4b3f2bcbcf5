"""The contact rules of the phase labeler (rules 1 and 2) against a NumPy reference implementation, on random
contact sets over a real MetaWorld model's geoms: the labeler reads them with plain Python indexing (a step has
a handful of contacts), and must give the same booleans."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dvac.bench.phases import ROLE_CONSTRAINED_OBJECT, ROLE_FREE_OBJECT, ROLE_GRIPPER, PhaseLabeler


def reference_rules(geom_role: np.ndarray, geom_free_owner: np.ndarray, pairs: np.ndarray) -> tuple[bool, bool]:
    """Rule 1 and rule 2 on (ncon, 2) geom pairs, with whole-array NumPy operations."""
    if pairs.shape[0] == 0:
        return False, False
    gripper = geom_role[pairs] == ROLE_GRIPPER
    with_gripper = gripper[:, 0] ^ gripper[:, 1]
    if not with_gripper.any():
        return False, False
    partners = np.where(gripper[:, 0], pairs[:, 1], pairs[:, 0])[with_gripper]
    partner_roles = geom_role[partners]
    touching_constrained = bool(np.any(partner_roles == ROLE_CONSTRAINED_OBJECT))
    owners = geom_free_owner[pairs]
    for owner in np.unique(geom_free_owner[partners[partner_roles == ROLE_FREE_OBJECT]]):
        in_object = owners == owner
        crossing = in_object[:, 0] ^ in_object[:, 1]
        outside = np.where(in_object[:, 0], pairs[:, 1], pairs[:, 0])[crossing]
        if np.any(geom_role[outside] != ROLE_GRIPPER):
            return touching_constrained, True
    return touching_constrained, False


@pytest.mark.parametrize("task", ["pick-place", "drawer-open", "assembly"])
def test_contact_rules_match_the_numpy_reference_on_random_contacts(task):
    from dvac.bench.envs import EnvConfig, make_env

    model = make_env(EnvConfig(task), seed=0).metaworld_env.model
    labeler = PhaseLabeler(model)
    role, owner = labeler.geom_role, labeler.geom_free_owner
    by_role = {r: np.flatnonzero(role == r) for r in np.unique(role)}
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(3000):
        ncon = int(rng.integers(0, 7))
        # draw geoms role-first, so that gripper, free and constrained contacts all occur often
        kinds = rng.choice(sorted(by_role), size=(ncon, 2))
        pairs = np.array([[rng.choice(by_role[k]) for k in row] for row in kinds], dtype=np.int64).reshape(-1, 2)
        data = SimpleNamespace(ncon=ncon, contact=SimpleNamespace(geom=np.vstack([pairs, np.zeros((3, 2), int)])
                                                                  .astype(np.int32)))
        got = labeler._contact_rules(data)
        assert got == reference_rules(role, owner, pairs), pairs.tolist()
        seen.add(got)
    # every branch was reached: each rule fired wherever the model has its kind of object, and stayed off too
    assert (False, False) in seen
    assert any(rule1 for rule1, _ in seen) == (ROLE_CONSTRAINED_OBJECT in by_role)
    assert any(rule2 for _, rule2 in seen) == (ROLE_FREE_OBJECT in by_role)
