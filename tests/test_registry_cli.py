"""A strategy family registered from outside the package runs through the real CLI: ``dvac bench`` plans it,
evaluates it, and it reaches ``summary.json`` and the report (in this process: ``--workers 1`` runs the units
here, where the family is registered; worker processes would not see it)."""

from __future__ import annotations

import json

import pytest

from dvac.cli import main
from dvac.execution import registered
from execution.toy import EveryFamily

pytest.importorskip("metaworld")


@pytest.mark.slow
def test_a_registered_family_runs_through_dvac_bench(tmp_path, capsys):
    run_dir = tmp_path / "run"
    with registered(EveryFamily()):
        assert main(["bench", "--preset", "smoke", "--run-dir", str(run_dir), "--no-progress", "--workers", "1",
                     "--episodes", "1", "--demos", "2", "--train-steps", "15", "--methods", "fixed-4", "every-4"]) == 0
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = {r["method"]: r for r in summary["rows"]}
    assert set(rows) == {"fixed-4", "every-4"} and rows["every-4"]["kind"] == "test-every"
    # every-4 is fixed-4 under another name: with the benchmark's common noise its episodes are fixed-4's
    for field in ("episodes", "success_rate", "replans_mean", "nfe_mean", "exec_len_mean"):
        assert rows["every-4"][field] == rows["fixed-4"][field], field
    assert rows["every-4"]["exec_len_mean"] == 4.0
    record = json.loads(next((run_dir / "episodes").glob("*__every-4.jsonl")).read_text().splitlines()[0])
    assert record["method"] == "every-4" and record["strategy"] == {"kind": "test-every", "n": 4}
    assert "every-4" in (run_dir / "report.md").read_text() and "every-4" in (run_dir / "report.html").read_text()
