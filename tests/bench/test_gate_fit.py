"""dvac fit-gate: the fit on oracle-labelled decisions, its provenance, leave-one-task-out, the CLI and its
errors, and the fitted artifact driving a GateExecutor (NumPy only at deployment)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from dvac.bench.decisions import LABEL_SEED_BASE, load_decisions
from dvac.bench.gate_fit import fit_gate
from dvac.cli import main
from dvac.execution.features import FEATURE_NAMES
from dvac.execution.gate import GateModel
from dvac.execution.gate_store import find_gates
from dvac.records import append_jsonl
from dvac.rundir import PlannedUnit, UnitKey, episodes_path, write_plan

COL = {n: i for i, n in enumerate(FEATURE_NAMES)}


def _labelling_run(run_dir, tasks=("a-v3", "b-v3"), episodes=12, calls=6, seed=0):
    """A labelling run on disk: short (N=1) wins exactly where v_max > 0.5 (plus label noise on 1 in 10)."""
    rng = np.random.default_rng(seed)
    units = []
    for task in tasks:
        key = UnitKey(task, "clean", "oracle-label")
        seeds = [LABEL_SEED_BASE + i for i in range(episodes)]
        units.append(PlannedUnit(key, tuple(seeds)))
        records = []
        for s in seeds:
            trace = []
            for c in range(calls):
                f = rng.normal(size=len(FEATURE_NAMES))
                f[COL["v_max"]] = rng.random()
                short_wins = (f[COL["v_max"]] > 0.5) != (rng.random() < 0.1)
                trace.append({"step": 8 * c, "n_exec": 1 if short_wins else 16, "tau": None, "v_total": 0.0,
                              "variance": None, "features": f.tolist(),
                              "lookahead_success_step": [3, None, None, None, None] if short_wins else [None] * 4 + [5],
                              "lookahead_reward": [0.0] * 5})
            records.append({"seed": s, "strategy": {"kind": "oracle-label", "candidates": [1, 2, 4, 8, 16],
                                                    "features": list(FEATURE_NAMES)},
                            "trace": trace, "fingerprint": {"task": task}})
        append_jsonl(episodes_path(run_dir, key), records)
    write_plan(run_dir, kind="eval", preset="oracle-label", config={}, versions={}, units=units)
    return run_dir


def test_fit_learns_the_signal_with_its_provenance(tmp_path) -> None:
    dec = load_decisions(_labelling_run(tmp_path))
    model = fit_gate(dec, c=1.0)
    coef = dict(zip(model.feature_names, model.coef, strict=True))
    assert coef["v_max"] > 0 and abs(coef["v_max"]) == max(abs(v) for v in coef.values())  # the one signal
    p = model.probability(dec.features)
    high = dec.features[:, COL["v_max"]] > 0.5
    assert p[high].mean() > 0.5 > p[~high].mean()
    prov = model.provenance
    assert prov["training_decisions_fingerprint_sha256"] == dec.fingerprint_sha256
    assert prov["tasks"] == ["a-v3", "b-v3"] and prov["left_out_task"] is None and prov["decisions"] == 144
    assert prov["library"] == "scikit-learn" and prov["library_version"]
    left = fit_gate(dec, leave_out="a-v3")
    assert left.provenance["tasks"] == ["b-v3"] and left.provenance["decisions"] == 72
    with pytest.raises(ValueError, match="leave_out"):
        fit_gate(dec, leave_out="c-v3")
    with pytest.raises(ValueError, match="features"):
        fit_gate(dec, features=["lookahead_reward"])
    one_label = dec.subset(dec.features[:, COL["v_max"]] < 0.0)  # empty
    with pytest.raises(ValueError, match="one label"):
        fit_gate(one_label)


def test_fit_gate_command_writes_plain_artifacts(tmp_path, capsys) -> None:
    run = _labelling_run(tmp_path / "run")
    out = tmp_path / "gates"
    assert main(["fit-gate", str(run), "--out", str(out), "--leave-one-task-out"]) == 0
    written = sorted(p.name for p in out.iterdir())
    assert written == ["gate-without-a-v3.json", "gate-without-b-v3.json", "gate.json"]
    doc = json.loads((out / "gate.json").read_text())
    assert doc["format"] == "dvac-gate/1" and doc["feature_names"] == list(FEATURE_NAMES)
    assert GateModel.load(out / "gate-without-a-v3.json").provenance["left_out_task"] == "a-v3"
    printed = capsys.readouterr().out
    assert "gate.json" in printed
    # it prints the method names it wrote, for each artifact and a few C, which resolve from OUT by content
    names = re.findall(r"gate-[0-9a-f]{8}-c[0-9.]+", printed)
    for name in written:
        model = GateModel.load(out / name)
        assert {model.method_name(c) for c in (0.3, 0.5, 0.7)} <= set(names)
    found = find_gates(names, [out])
    assert sorted(m.sha256 for m, _ in found.values()) == sorted(GateModel.load(out / n).sha256 for n in written)
    assert f"--gates {out}" in printed
    # errors: exit code != 0 and one line naming what
    assert main(["fit-gate", str(tmp_path / "nowhere"), "--out", str(out)]) != 0
    assert main(["fit-gate", str(run), "--out", str(out), "--c", "0"]) != 0
    err = capsys.readouterr().err
    assert "dvac fit-gate: error:" in err and "c must be" in err
