"""The gate store: gate methods resolved to artifact files by content, refused when missing or ambiguous, copied
into RUN_DIR/gates, and carried to workers as documents."""

from __future__ import annotations

import json
import multiprocessing
import pickle

import pytest

from dvac.execution import parse_method
from dvac.execution.gate_store import (
    find_gates,
    gate_document,
    load_carried_gate,
    resolve_gates,
    store_gates,
)
from execution.gate_models import colliding_gates, plausible_gate


def _write(path, model):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(model.to_document()))
    return path


def test_a_method_is_resolved_by_the_content_of_a_file_whatever_its_name(tmp_path) -> None:
    m = plausible_gate()
    gates = tmp_path / "gates"
    _write(gates / "misleading-name-00000000.json", m)
    (gates / "notes.json").write_text(json.dumps({"format": "something-else"}))  # not an artifact: passed over
    (gates / "broken.json").write_text("{not json")
    (gates / "README.md").write_text("not json at all")
    other = plausible_gate(coef_step=-2.0)
    _write(gates / "other.json", other)
    method = m.method_name(0.5)
    found = find_gates(["fixed-4", method, m.method_name(0.3)], [gates])
    assert list(found) == [m.sha256[:8]]
    model, path = found[m.sha256[:8]]
    assert model.sha256 == m.sha256 and path.name == "misleading-name-00000000.json"
    assert find_gates(["fixed-4", "dvac-alpha2"], [tmp_path / "nowhere"]) == {}  # no gate method: nothing read
    # resolving loads it into the process: the method now describes itself with the whole artifact
    run_dir = tmp_path / "run"
    assert resolve_gates([method], [gates], run_dir)[m.sha256[:8]].sha256 == m.sha256
    assert parse_method(method).strategy(16)["artifact_sha256"] == m.sha256
    assert gate_document(method) == m.to_document() and gate_document("fixed-4") is None
    assert not run_dir.exists()  # resolution writes nothing


def test_a_missing_artifact_names_the_method_and_every_directory_searched(tmp_path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    _write(a / "gate.json", plausible_gate())
    b.mkdir()
    method = "gate-0badc0de-c0.5"
    with pytest.raises(ValueError) as err:
        resolve_gates(["fixed-4", method], [a, b], tmp_path / "run")
    message = str(err.value)
    assert method in message and str(a) in message and str(b) in message
    assert f"{tmp_path / 'run' / 'gates'}' (absent)" in message and "--gates DIR" in message
    with pytest.raises(ValueError, match="gate_dirs names .* which is not a directory"):
        resolve_gates([method], [tmp_path / "nowhere"])
    with pytest.raises(ValueError, match="gate_dirs must be a sequence"):
        resolve_gates([method], str(a))


def test_two_different_artifacts_under_the_same_8_hex_digits_are_refused_naming_both_files(tmp_path) -> None:
    x, y = colliding_gates()
    assert x.sha256[:8] == y.sha256[:8] and x.sha256 != y.sha256  # the search's result, checked
    one = _write(tmp_path / "one" / "gate.json", x)
    two = _write(tmp_path / "two" / "gate.json", y)
    method = x.method_name(0.5)
    with pytest.raises(ValueError) as err:
        find_gates([method], [tmp_path / "one", tmp_path / "two"])
    message = str(err.value)
    assert str(one) in message and str(two) in message and x.sha256 in message and y.sha256 in message
    assert method in message
    # ... and also within one directory; the same artifact twice (a copy) is one artifact, not a collision
    _write(tmp_path / "one" / "copy.json", x)
    assert find_gates([method], [tmp_path / "one"])[x.sha256[:8]][0].sha256 == x.sha256
    _write(tmp_path / "one" / "other.json", y)
    with pytest.raises(ValueError, match="two different gate artifacts"):
        find_gates([method], [tmp_path / "one"])


def test_a_file_of_the_gate_format_that_is_no_valid_artifact_is_refused_naming_it(tmp_path) -> None:
    bad = tmp_path / "gates" / "bad.json"
    bad.parent.mkdir()
    bad.write_text(json.dumps({**plausible_gate().to_document(), "scale": [0.0, 1.0, 1.0]}))
    with pytest.raises(ValueError, match=r"bad\.json' is not a valid dvac-gate/1 artifact: scale must be > 0"):
        find_gates(["gate-12345678-c0.5"], [bad.parent])


def test_stored_artifacts_resolve_a_resumed_run_without_gate_dirs(tmp_path) -> None:
    m = plausible_gate(coef_step=-0.5)
    run_dir = tmp_path / "run"
    paths = store_gates(run_dir, [m.to_document(), m.to_document()])
    assert paths == [run_dir / "gates" / f"{m.sha256}.json"]
    assert json.loads(paths[0].read_text()) == m.to_document()
    before = paths[0].stat().st_mtime_ns
    assert store_gates(run_dir, [m.to_document()]) == paths and paths[0].stat().st_mtime_ns == before  # kept
    found = resolve_gates([m.method_name(0.7)], (), run_dir)
    assert found[m.sha256[:8]].sha256 == m.sha256
    paths[0].write_text("{}")  # a damaged copy is written again from the document
    store_gates(run_dir, [m.to_document()])
    assert json.loads(paths[0].read_text()) == m.to_document()


def test_a_changed_artifact_is_another_method_and_another_strategy() -> None:
    a, b = plausible_gate(), plausible_gate(coef_step=-1.5)
    assert a.method_name(0.5) != b.method_name(0.5)
    for m in (a, b):
        load_carried_gate(m.method_name(0.5), m.to_document())
    sa, sb = (parse_method(m.method_name(0.5)).strategy(16) for m in (a, b))
    assert sa["artifact"] != sb["artifact"] and sa["artifact_sha256"] != sb["artifact_sha256"]


def test_a_unit_carrying_another_artifact_is_refused() -> None:
    a, b = plausible_gate(), plausible_gate(coef_step=-3.0)
    with pytest.raises(ValueError, match="does not start with"):
        load_carried_gate(a.method_name(0.5), b.to_document())
    with pytest.raises(ValueError, match="only for a gate"):
        load_carried_gate("fixed-4", a.to_document())
    x, y = colliding_gates()
    load_carried_gate(x.method_name(0.5), x.to_document())
    with pytest.raises(ValueError, match="share the first 8 hex digits"):
        load_carried_gate(y.method_name(0.5), y.to_document())


def _strategy_in_a_fresh_process(payload: bytes) -> str:
    """What a spawned worker does with a unit's method and carried document (it never saw a file)."""
    method, document = pickle.loads(payload)
    load_carried_gate(method, document)
    return parse_method(method).strategy(8)["artifact_sha256"]


def test_a_fresh_process_builds_the_gate_from_the_carried_document_alone() -> None:
    m = plausible_gate(coef_step=-0.25)
    payload = pickle.dumps((m.method_name(0.5), m.to_document()))
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        assert pool.apply(_strategy_in_a_fresh_process, (payload,)) == m.sha256
