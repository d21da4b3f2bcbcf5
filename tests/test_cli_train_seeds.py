"""``dvac bench --train-seeds``: the seeds reach the preset (one policy per case and seed), bad seeds are refused
before any work, and a run's units span every seed on the same layouts."""

from __future__ import annotations

import pytest

from dvac.bench.pipeline import evaluation_units
from dvac.bench.presets import get_preset
from dvac.cli import main


@pytest.mark.parametrize(("seeds", "message"), [(["1", "1"], "train_seeds must be distinct"),
                                                (["-1"], "train_seeds must be an integer >= 0")])
def test_bad_train_seeds_are_refused_before_any_work(tmp_path, capsys, seeds, message):
    run_dir = tmp_path / "run"
    assert main(["bench", "--preset", "smoke", "--run-dir", str(run_dir), "--no-progress", "--train-seeds", *seeds]) == 2
    assert message in capsys.readouterr().err
    assert not run_dir.exists()


def test_train_seeds_reach_the_preset_the_bench_runs(tmp_path, monkeypatch):
    seen = {}

    def record(preset, run_dir, **kwargs):
        seen["preset"] = preset
        return {"methods": []}

    monkeypatch.setattr("dvac.bench.pipeline.run_bench", record)
    monkeypatch.setattr("dvac.cli._table", lambda summary: "")
    assert main(["bench", "--preset", "smoke", "--run-dir", str(tmp_path / "run"), "--train-seeds", "0", "1"]) == 0
    preset = seen["preset"]
    assert preset.train_seeds == (0, 1) and preset.methods == get_preset("smoke").methods
    units = evaluation_units(preset, tmp_path, {(t, s): tmp_path / f"{t}-s{s}" for t in preset.tasks for s in (0, 1)})
    by_seed = {s: sorted((u.method, u.seeds) for u in units if u.train_seed == s) for s in (0, 1)}
    assert by_seed[0] == by_seed[1] and len(units) == 2 * len(preset.methods)  # the same layouts per seed
