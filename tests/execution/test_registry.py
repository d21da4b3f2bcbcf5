"""The method registry: names round-trip, defaults, bad names, chunk-size checks, roles, needs, custom families."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from dvac.execution import (
    ARTIFACT_FAMILIES,
    DEPLOYABLE,
    FAMILIES,
    FIXED,
    NULL_MODEL,
    ORACLE,
    FixedHorizon,
    MethodSpec,
    Needs,
    default_methods,
    families,
    kind_role,
    method_syntaxes,
    parse_method,
    register,
    registered,
    unregister,
)
from dvac.execution.dvac_variants import DVACVariantFamily
from execution.scripted import ScriptedPlan, index_plan, step_obs
from execution.toy import EveryFamily

README = Path(__file__).resolve().parents[2] / "README.md"


@pytest.mark.parametrize(
    ("name", "spec"),
    [
        ("fixed-8", MethodSpec.fixed(8)),
        ("dvac-alpha2", MethodSpec.dvac(alpha=2.0)),
        ("dvac-alpha1.5", MethodSpec.dvac(alpha=1.5)),
        ("dvac-tau0.01", MethodSpec.dvac(tau=0.01)),
        ("dvac-alpha2-L3-m10-nmax8", MethodSpec.dvac(alpha=2.0, tail=3, window=10, n_max=8)),
    ],
)
def test_method_names_round_trip(name, spec):
    assert parse_method(name) == spec
    assert spec.name == name
    assert parse_method("dvac-tau1e-3").name == "dvac-tau0.001"


def test_default_methods():
    assert default_methods(taus=(0.01,)) == [
        "fixed-1", "fixed-2", "fixed-4", "fixed-8", "fixed-16", "dvac-tau0.01", "dvac-alpha1", "dvac-alpha2", "dvac-alpha3",
    ]


@pytest.mark.parametrize(
    ("name", "match"),
    [("fixed-0", "n >= 1"), ("dvac-beta2", "unknown method 'dvac-beta2'"), ("dvac-tau0", "tau must be a finite number > 0"),
     ("greedy", "unknown method 'greedy'")],
)
def test_bad_methods(name, match):
    with pytest.raises(ValueError, match=match):
        parse_method(name)


def test_method_larger_than_chunk():
    with pytest.raises(ValueError, match=r"fixed-32.*n=32 > the policy's chunk size H=16"):
        parse_method("fixed-32").check_chunk_size(16)
    with pytest.raises(ValueError, match=r"N_max=20 > the policy's chunk size H=16"):
        parse_method("dvac-alpha2-nmax20").check_chunk_size(16)


def test_variance_tail():
    assert parse_method("dvac-alpha2-L3").variance_tail == 3
    assert parse_method("fixed-4").variance_tail is None


def test_an_exponent_in_alpha_parses_to_its_canonical_name():
    spec = parse_method("dvac-alpha1e-3")
    assert spec == MethodSpec.dvac(alpha=0.001) and spec.name == "dvac-alpha0.001"
    assert parse_method("dvac-alpha2.5e-1-L3").name == "dvac-alpha0.25-L3"
    # a value the canonical name cannot carry (10 decimals) is refused, not filed under another config's name
    with pytest.raises(ValueError, match=r"'dvac-alpha1e-12' has no exact canonical name: it would be filed as 'dvac-alpha0'"):
        parse_method("dvac-alpha1e-12")


def test_the_variant_family_leaves_the_papers_rule_to_the_dvac_family():
    variants = DVACVariantFamily()
    for name in ("dvac-alpha2", "dvac-tau0.01", "dvac-alpha2-L3", "dvac-tau0", "fixed-4"):
        assert variants.parse(name) is None, name
    assert variants.parse("dvac-alpha2-hyst2").hysteresis == 2
    assert parse_method("dvac-alpha2").kind == "dvac" and parse_method("dvac-alpha2-hyst2").kind == "dvac-variant"
    with pytest.raises(ValueError, match="the paper's rule"):
        parse_method("dvac-alpha2-hyst1")  # a modifier that modifies nothing


def test_every_built_in_family_has_a_role_and_examples_owned_by_it_alone():
    expected = {"fixed": FIXED, "dvac": DEPLOYABLE, "dvac-variant": DEPLOYABLE, "te": DEPLOYABLE, "random": NULL_MODEL,
                "speed": DEPLOYABLE, "disagree": DEPLOYABLE, "spread": DEPLOYABLE, "bid": DEPLOYABLE,
                "oracle-shadow": ORACLE, "oracle-hindsight": ORACLE}
    assert {f.kind: f.role for f in FAMILIES} == expected
    assert {k: kind_role(k) for k in expected} == expected
    for family in FAMILIES:
        for example in family.examples:
            assert parse_method(example).kind == family.kind and parse_method(example).name == example


def test_records_of_unregistered_kinds_read_by_their_prefix():
    assert kind_role("oracle-phase") == ORACLE  # e.g. the synthetic run's scripted oracle
    assert kind_role("temporal-ensembling") == DEPLOYABLE


@pytest.mark.parametrize(("name", "needs"), [
    ("fixed-4", Needs()),
    ("dvac-alpha2", Needs()),
    ("spread-S4-elbow", Needs(samples=4)),
    ("bid-N8-n2", Needs(samples=8)),
    ("bid-N4-n4-fwd", Needs(samples=4, weak_policy=True)),
    ("oracle-shadow-eps0.05", Needs()),
    ("oracle-hindsight", Needs(simulator=True)),
    ("oracle-hindsight-k10", Needs(simulator=True, max_seeds=10)),
])
def test_declared_needs(name, needs):
    assert parse_method(name).needs == needs


def test_a_family_registered_for_a_block_is_parsed_there_only():
    with registered(EveryFamily()) as family:
        spec = parse_method("every-3")
        assert spec.kind == "test-every" and spec.name == "every-3" and spec.role == DEPLOYABLE
        assert spec.strategy(16) == {"kind": "test-every", "n": 3} and families()[-1] is family
        assert "'every-N' (e.g. every-3)" in method_syntaxes()
        ex = spec.build_executor(ScriptedPlan(index_plan(8)), 2)
        assert isinstance(ex, FixedHorizon) and ex.n == 3 and ex.num_envs == 2
        ex.act(step_obs(2, 0))
        assert ex.exec_lengths == [[3], [3]]
        with pytest.raises(ValueError, match="already registered"):
            register(EveryFamily())
        with pytest.raises(ValueError, match="unknown method 'every-x'.*'every-N'"):
            parse_method("every-x")
    with pytest.raises(ValueError, match="unknown method 'every-3'"):
        parse_method("every-3")
    assert "test-every" not in {f.kind for f in families()} and "every-N" not in method_syntaxes()
    with pytest.raises(RuntimeError), registered(EveryFamily()):
        raise RuntimeError("a failing block")
    assert "test-every" not in {f.kind for f in families()}  # gone on an error too


def test_a_name_two_families_claim_is_refused_naming_both():
    with registered(EveryFamily(also_claims="fixed-99")):
        with pytest.raises(ValueError, match=r"'fixed-99' is claimed by the strategy families \['fixed', 'test-every'\]"):
            parse_method("fixed-99")
        assert parse_method("fixed-98").kind == "fixed"


@pytest.mark.parametrize(("family", "message"), [
    (EveryFamily(examples=("fixed-8",)), "example 'fixed-8' must parse to a config whose canonical name is itself"),
    (EveryFamily(also_claims="fixed-8"), "claims 'fixed-8', a name of family 'fixed'"),
    (EveryFamily(examples=("every-03",)), "example 'every-03' must parse to a config whose canonical name is itself, got 'every-3'"),
    (EveryFamily(examples=()), "needs examples"),
    (EveryFamily(role="sometimes"), "needs a role in"),
    (EveryFamily(kind="oracle-every"), "a kind starts with 'oracle' exactly when the role is 'oracle'"),
    (EveryFamily(kind="fixed"), "already registered"),
    (EveryFamily(kind=""), "non-empty string kind"),
])
def test_a_family_that_breaks_the_contract_is_refused(family, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        register(family)
    assert len(families()) == len(FAMILIES) + len(ARTIFACT_FAMILIES)


def test_built_in_families_stay():
    with pytest.raises(ValueError, match="built-in strategy family 'fixed' cannot be unregistered"):
        unregister("fixed")
    with pytest.raises(ValueError, match="no strategy family of kind 'test-none' is registered"):
        unregister("test-none")


def test_the_readme_strategy_table_lists_every_family():
    """README.md's "Execution strategies" table covers every built-in family, and every name in it is either a
    method that parses or a pattern of a family's ``syntax`` (``fixed-N``); suffix fragments (``-grip``) aside.
    So a family added to the registry, or renamed, must be added to the table."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Execution strategies"):]
    table = [line for line in section.split("\n\n")[2].splitlines() if line.startswith("| ")][1:]  # no header
    assert table, "README has no strategy table under 'Execution strategies'"
    kinds = set()
    for row in table:
        names = [n for n in re.findall(r"`([^`]+)`", row.split("|")[2]) if not n.startswith("-")]
        assert names, f"README row {row!r} names no method"
        for name in names:
            try:
                kinds.add(parse_method(name.replace("[", "").replace("]", "")).kind)  # oracle-hindsight[-k10]
            except ValueError:
                pattern = [f.kind for f in FAMILIES if f"'{name}'" in f.syntax]
                assert pattern, f"README's {name!r} is neither a method name nor a pattern of a family's syntax"
                kinds.update(pattern)
    assert kinds == {f.kind for f in FAMILIES}
