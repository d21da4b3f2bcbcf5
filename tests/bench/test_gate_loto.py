"""Leave-one-task-out gates (``gate-<sha8>-loto-c<C>``): one method name across the cases, each case's unit
carrying, running and fingerprinting the artifact of the fit that never saw its task."""

from __future__ import annotations

import pytest

from dvac.bench.evaluate import WorkUnit, run_unit, unit_fingerprint
from dvac.bench.gate_fit import write_gates
from dvac.bench.pipeline import evaluation_units
from dvac.bench.presets import BenchPreset
from dvac.execution import parse_method
from dvac.execution.features import FEATURE_NAMES
from dvac.execution.gate import ALL_TASKS_KEY, GateConfig, GateModel, held_out_artifact
from dvac.execution.gate_store import (
    gate_document,
    load_carried_gate,
    resolve_gates,
    stored_documents,
)
from dvac.records import read_jsonl

COL = {n: i for i, n in enumerate(FEATURE_NAMES)}
LABELLED = ("push-v3", "reach-v3")


@pytest.fixture(scope="module")
def gates(tmp_path_factory):
    """gate.json fitted on push and reach labels, and one artifact without each (test_gate_fit's labelling run)."""
    from bench.test_gate_fit import _labelling_run

    run_dir, out = tmp_path_factory.mktemp("label"), tmp_path_factory.mktemp("gates")
    paths = write_gates(_labelling_run(run_dir, tasks=LABELLED, episodes=8), out, leave_one_task_out=True)
    models = {p.name: GateModel.load(p) for p in paths}
    return out, models


def test_held_out_artifacts_record_their_fit_and_are_chosen_by_task(gates):
    _, models = gates
    everything = models["gate.json"]
    without = {t: models[f"gate-without-{t}.json"] for t in LABELLED}
    assert ALL_TASKS_KEY not in everything.provenance
    assert all(m.provenance[ALL_TASKS_KEY] == everything.sha256 for m in without.values())
    loaded = list(models.values())
    for task in LABELLED:
        assert held_out_artifact(everything, task, loaded) is without[task]
    assert held_out_artifact(everything, "pick-place-v3", loaded) is everything  # never labelled: the all-task fit
    with pytest.raises(ValueError, match="leaves out task 'push-v3'"):
        held_out_artifact(everything, "push-v3", [without["reach-v3"]])
    with pytest.raises(ValueError, match="fitted on every task"):
        held_out_artifact(without["push-v3"], "reach-v3", loaded)


def test_one_method_name_each_case_its_own_artifact(gates, tmp_path):
    out, models = gates
    sha8 = models["gate.json"].sha256[:8]
    method = f"gate-{sha8}-loto-c0.5"
    assert parse_method(method).config == GateConfig(sha8=sha8, cost=0.5, loto=True)
    assert parse_method(method).name == method
    resolve_gates([method], [out])
    preset = BenchPreset(name="t", cases=(("push-v3", "clean"), ("reach-v3", "clean"), ("pick-place-v3", "clean")),
                         demos_per_task=1, episodes=2, methods=("fixed-4", method), gate_dirs=(str(out),))
    units = evaluation_units(preset, tmp_path, {(t, 0): tmp_path / t for t, _ in preset.cases})
    gate_units = {u.task: u for u in units if u.method == method}
    expect = {"push-v3": models["gate-without-push-v3.json"], "reach-v3": models["gate-without-reach-v3.json"],
              "pick-place-v3": models["gate.json"]}
    for task, unit in gate_units.items():
        spec = unit.method_spec()
        assert spec.name == method and spec.config.artifact == expect[task].sha256[:8]
        strategy = spec.strategy(16)
        assert strategy["artifact_sha256"] == expect[task].sha256
        assert strategy["loto"]["all_tasks_artifact_sha256"] == models["gate.json"].sha256
        assert strategy["loto"]["left_out_task"] == (None if task == "pick-place-v3" else task)
    # a unit carrying another task's held-out artifact, or an unrelated one, is refused
    wrong = WorkUnit(**{**gate_units["push-v3"].to_dict(), "seeds": (1,), "gate": gate_units["reach-v3"].gate})
    with pytest.raises(ValueError, match="fitted with that task"):
        wrong.method_spec()
    with pytest.raises(ValueError, match="is no artifact of that fit"):
        load_carried_gate(method, {**models["gate.json"].to_document(), "intercept": 123.0})
    with pytest.raises(ValueError, match="give the unit's task"):
        gate_document(method)
    without_push = models["gate-without-push-v3.json"].to_document()
    with pytest.raises(ValueError, match="give the unit's task"):
        load_carried_gate(method, without_push)
    with pytest.raises(ValueError, match="on task 'reach-v3' carries .* fitted with that task"):
        load_carried_gate(method, without_push, task="reach-v3")
    assert load_carried_gate(method, without_push, task="push-v3").sha256 == expect["push-v3"].sha256
    with pytest.raises(ValueError, match="resolve it for the unit's task"):
        parse_method(method).strategy(16)
    # the run keeps every carried artifact and the all-task one its name resolves through
    kept = {GateModel.from_document(d).sha256 for d in stored_documents((u.method, u.gate) for u in units)}
    assert kept == {m.sha256 for m in models.values()}


def test_a_loto_unit_runs_and_records_its_held_out_artifact(gates, tmp_path):
    pytest.importorskip("torch")
    from bench.policies import LOOKAHEAD_POLICY, save_shaped_policy
    from dvac.bench.policy import PolicyConfig

    out, models = gates
    method = f"gate-{models['gate.json'].sha256[:8]}-loto-c0.5"
    resolve_gates([method], [out])
    checkpoint = save_shaped_policy(tmp_path / "policy", PolicyConfig(**LOOKAHEAD_POLICY))
    preset = BenchPreset(name="t", cases=(("reach-v3", "clean"),), demos_per_task=1, episodes=1, methods=(method,),
                         max_episode_steps=12, num_envs=1, num_steps=3)
    unit, = evaluation_units(preset, tmp_path / "run", {("reach-v3", 0): checkpoint})
    run_unit(unit)
    record, = read_jsonl(unit.path)
    held_out = models["gate-without-reach-v3.json"]
    assert record["method"] == method and record["strategy"]["artifact_sha256"] == held_out.sha256
    assert record["fingerprint"] == unit_fingerprint(unit)
    assert record["fingerprint"]["strategy"]["artifact_sha256"] == held_out.sha256
