"""The analysis asks a strategy's registered role, never its kind string: a family registered with a role is
treated as that role (the fixed frontier, the null curve, the oracles) by the frontier and the headlines."""

from __future__ import annotations

from types import SimpleNamespace

from dvac.bench.analysis.frontier import case_data, case_frontier
from dvac.bench.report.frontier_figures import KIND_COLORS, kind_color
from dvac.execution import FIXED, NULL_MODEL, ORACLE, registered
from execution.toy import EveryFamily


def _episodes(kind, success, calls, n_exec):
    return [SimpleNamespace(seed=s, kind=kind, success=bool(ok), policy_calls=calls, nfe=10 * calls, steps=100,
                            exec_lengths=[n_exec] * calls) for s, ok in zip([1, 2, 3, 4], success, strict=True)]


def _case():
    return case_data("task", "clean", {
        "fixed-2": _episodes("fixed", [1, 1, 1, 1], 20, 2),
        "fixed-8": _episodes("fixed", [1, 0, 0, 0], 5, 8),
        "every-4": _episodes("test-every", [1, 1, 0, 0], 10, 4),
        "random-2-6": _episodes("random", [1, 1, 1, 0], 10, 4),
        "random-6-10": _episodes("random", [1, 0, 0, 0], 5, 8),
    })


def test_a_registered_fixed_role_joins_the_frontier_and_a_null_role_the_null_curve():
    with registered(EveryFamily(role=FIXED)):
        case = case_frontier(_case(), resamples=50, seed=0)
    assert [p["method"] for p in case["curves"]["calls"]["fixed_points"]] == ["fixed-2", "fixed-8", "every-4"]
    assert case["methods"]["every-4"]["frontier"]["calls"]["gap"] == 0.0  # a fixed point on its own frontier
    with registered(EveryFamily(role=NULL_MODEL)):
        case = case_frontier(_case(), resamples=50, seed=0)
    assert [p["method"] for p in case["curves"]["calls"]["fixed_points"]] == ["fixed-2", "fixed-8"]
    assert {p["method"] for p in case["curves"]["null"]["random_points"]} == {"every-4", "random-2-6", "random-6-10"}
    assert case["methods"]["every-4"]["null"] is None  # a null-model point is not judged by the null curve
    # the same records without the family registered: a deployable rule, judged by both curves
    case = case_frontier(_case(), resamples=50, seed=0)
    assert case["methods"]["every-4"]["null"] is not None
    assert "every-4" not in {p["method"] for p in case["curves"]["null"]["random_points"]}


def test_the_oracle_colour_follows_the_role():
    with registered(EveryFamily(kind="oracle-every", role=ORACLE)):
        assert kind_color("oracle-every") == KIND_COLORS["oracle"]
    assert kind_color("oracle-phase") == KIND_COLORS["oracle"]  # unregistered: an oracle by its kind's prefix
    assert kind_color("fixed") == KIND_COLORS["fixed"] and kind_color("test-every") == KIND_COLORS["other"]
