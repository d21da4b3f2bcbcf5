"""The run directory's schema: unit keys and their file names, the plan's validation, the kind guard."""

from __future__ import annotations

import json

import pytest

from dvac.rundir import (
    FORMAT_VERSION,
    PlannedUnit,
    UnitKey,
    check_kind,
    episodes_path,
    lock_run_dir,
    read_plan,
    write_plan,
)


@pytest.mark.parametrize(("key", "name"), [
    (UnitKey("reach-v3", "clean", "fixed-8"), "reach-v3__clean__fixed-8.jsonl"),
    (UnitKey("reach-v3", "clean", "fixed-8", 0), "reach-v3__clean__fixed-8.jsonl"),
    (UnitKey("push-v3", "perturbed", "dvac-alpha2", 1), "push-v3__perturbed__dvac-alpha2__s1.jsonl"),
    (UnitKey("push-v3", "noisy", "te-m0.01", 12), "push-v3__noisy__te-m0.01__s12.jsonl"),
])
def test_a_unit_key_and_its_file_name_round_trip(tmp_path, key, name):
    assert key.filename == name
    assert UnitKey.from_filename(name) == key
    assert episodes_path(tmp_path, key) == tmp_path / "episodes" / name
    assert key.case == (key.task, key.condition, key.train_seed)


@pytest.mark.parametrize("name", ["a__b.jsonl", "a__b__c__d.jsonl", "a__b__c__s0.jsonl", "a__b__c__s01.jsonl",
                                  "a__b__c.json", "a____c.jsonl", "a__b__c__s1__x.jsonl"])
def test_names_that_are_no_unit_are_not_read_as_one(name):
    assert UnitKey.from_filename(name) is None


def _plan(tmp_path, **fields):
    return write_plan(tmp_path, kind="eval", preset="eval", config={}, versions={},
                      units=[PlannedUnit(UnitKey("reach-v3", "clean", "fixed-4", 1), (3, 1, 2))], **fields)


def test_a_written_plan_reads_back(tmp_path):
    _plan(tmp_path, control_period_s=0.0125)
    plan = read_plan(tmp_path)
    assert plan.kind == "eval" and plan.units == (PlannedUnit(UnitKey("reach-v3", "clean", "fixed-4", 1), (3, 1, 2)),)
    assert plan.document["format_version"] == FORMAT_VERSION and plan.get_float("control_period_s") == 0.0125
    assert plan.get_float("policy_latency_s") is None


@pytest.mark.parametrize(("change", "message"), [
    ({"expected_units": [{"task": "t", "condition": "c", "method": "m", "seeds": "abc"}]},
     "expected_units[0].seeds must be a list of integers, got 'abc'"),
    ({"expected_units": [{"task": "t", "condition": "c", "method": "m", "seeds": [1, "x"]}]},
     "expected_units[0].seeds[1] must be an integer, got 'x'"),
    ({"expected_units": [{"task": "t", "condition": "c", "seeds": [1]}]}, "expected_units[0] lacks field(s) ['method']"),
    ({"expected_units": [3]}, "expected_units[0] must be an object, got 3"),
    ({"expected_units": [{"task": "t", "condition": "c", "method": "m", "seeds": [1], "train_seed": 1.5}]},
     "expected_units[0].train_seed must be an integer, got 1.5"),
    ({"format_version": 2}, "format_version=2 is not supported"),
    ({"kind": "party"}, "kind must be one of"),
    ({"policy_latency_s": "fast"}, "policy_latency_s must be a number or null, got policy_latency_s='fast'"),
])
def test_a_malformed_plan_is_one_line_naming_the_file_and_the_field(tmp_path, change, message):
    path = _plan(tmp_path)
    document = json.loads(path.read_text())
    document.update(change)
    path.write_text(json.dumps(document))
    with pytest.raises(ValueError) as err:
        read_plan(tmp_path).get_float("policy_latency_s")
    text = str(err.value)
    assert message in text and str(path) in text and "\n" not in text


def test_a_writer_of_one_kind_refuses_a_directory_of_another(tmp_path):
    assert check_kind(tmp_path / "new", "trace", way_out="x") is None
    _plan(tmp_path)
    assert check_kind(tmp_path, "eval", way_out="x").kind == "eval"
    with pytest.raises(ValueError, match=r"holds a eval run .* not a trace run: .*; use another directory$"):
        check_kind(tmp_path, "trace", way_out="use another directory")


def test_episode_files_without_a_plan_are_refused(tmp_path):
    (tmp_path / "episodes").mkdir()
    (tmp_path / "episodes" / "a__b__c.jsonl").write_text("{}\n")
    with pytest.raises(ValueError, match="holds episode files but no run.json"):
        check_kind(tmp_path, "bench", way_out="x")


def test_old_plans_without_a_kind_are_told_apart_by_their_preset(tmp_path):
    for preset, kind in (("trace", "trace"), ("eval", "eval"), ("quick", "bench")):
        (tmp_path / "run.json").write_text(json.dumps({"format_version": 1, "preset": preset}))
        assert read_plan(tmp_path).kind == kind


def test_a_plan_lists_each_unit_once(tmp_path):
    unit = PlannedUnit(UnitKey("t", "c", "m"), (1,))
    with pytest.raises(ValueError, match="must not list a unit twice"):
        write_plan(tmp_path, kind="bench", preset="p", config={}, versions={}, units=[unit, unit])


def test_the_lock_refuses_a_second_holder(tmp_path):
    from dvac.rundir import RunDirLocked

    with lock_run_dir(tmp_path), pytest.raises(RunDirLocked, match="in use by another dvac process"):
        with lock_run_dir(tmp_path):
            pass
    with lock_run_dir(tmp_path):  # released when the holder's block ends
        pass
