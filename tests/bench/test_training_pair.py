"""A multimodal run beside its unimodal control (dvac.bench.analysis.training_pair, dvac compare-trainings)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.synthetic import DEFAULT_SYNTHETIC_METHODS, PEER_SYNTHETIC_METHODS, write_synthetic_run
from dvac.bench.analysis import load_run, summarize
from dvac.bench.analysis.choice_window import ModeTemplates, store_templates
from dvac.bench.analysis.training_pair import check_pairable, compare_trainings
from dvac.cli import main

TASKS = ("reach-v3", "push-v3")
METHODS = {**DEFAULT_SYNTHETIC_METHODS, **{k: v for k, v in PEER_SYNTHETIC_METHODS.items() if k.startswith("random")}}
EPISODES = 12
MAX_STEPS = 150


def _run(path, seed, demo_modes, **config):
    """A synthetic run whose run.json config is a preset's: the same for both trainings but K."""
    write_synthetic_run(path, tasks=TASKS, methods=METHODS, episodes_per_unit=EPISODES, max_steps=MAX_STEPS,
                        seed=seed)
    doc = json.loads((path / "run.json").read_text())
    doc["config"] = {"name": f"pair-{demo_modes}", "demo_modes": demo_modes, "episodes": EPISODES,
                     "max_episode_steps": MAX_STEPS, **config}
    (path / "run.json").write_text(json.dumps(doc))
    return load_run(path)


def _templates(seeds):
    """Two modes on every layout that part over steps [20, 50)."""
    t = np.arange(MAX_STEPS)
    spread = np.clip((t - 20) / 10.0, 0.0, 1.0) * 0.1
    paths = (np.stack([0.01 * t, spread, 0 * t], axis=1), np.stack([0.01 * t, -spread, 0 * t], axis=1))
    return {int(s): ModeTemplates(seed=int(s), paths=paths, window=(20, 50)) for s in seeds}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("pair")
    multimodal, control = _run(root / "k2", 0, 2), _run(root / "k1", 1, 1)
    seeds = sorted({int(e.seed) for e in multimodal.all_episodes})
    templates = {task: _templates(seeds) for task in TASKS}
    # The summary of a multimodal run rolls out every mode of the expert on each layout (about 7 s of CPU for
    # push-v3's 24) unless the run caches templates: push-v3's are the hand-made ones, so the rollout and its
    # cache are still exercised once, on reach-v3. No assertion here reads the summary's choice window.
    store_templates(multimodal.run_dir, "push-v3", list(templates["push-v3"].values()), 2, MAX_STEPS)
    return multimodal, control, templates


def test_each_side_is_its_own_runs_summary_and_the_difference_is_theirs(pair):
    multimodal, control, templates = pair
    out = compare_trainings(multimodal, control, resamples=200, templates=templates)
    rows = {side: {(r["task"], r["method"]): r for r in summarize(run, resamples=200)["rows"]}
            for side, run in (("multimodal", multimodal), ("control", control))}
    assert [c["task"] for c in out["cases"]] == list(TASKS)
    for case in out["cases"]:
        for name, m in case["methods"].items():
            for side in ("multimodal", "control"):
                row = rows[side][(case["task"], name)]
                assert m[side]["success"] == pytest.approx(row["success_rate"])
                assert m[side]["calls"] == pytest.approx(row["replans_mean"])
                if row["frontier_gap"] is not None:
                    assert m[side]["frontier"]["gap"] == pytest.approx(row["frontier_gap"])
            a, b = rows["multimodal"][(case["task"], name)], rows["control"][(case["task"], name)]
            assert m["diff"]["success"]["diff"] == pytest.approx(a["success_rate"] - b["success_rate"])
            if a["frontier_gap"] is not None:
                assert m["diff"]["frontier"]["diff"] == pytest.approx(a["frontier_gap"] - b["frontier_gap"])
    dvac = out["pooled"]["dvac-alpha2"]
    per_case = [c["methods"]["dvac-alpha2"]["diff"]["frontier"]["diff"] for c in out["cases"]]
    assert dvac["cases"] == 2 and dvac["diff"]["frontier"]["diff"] == pytest.approx(np.mean(per_case))


def test_the_difference_is_paired_by_layout(pair, tmp_path):
    """A control with the very same episodes: every difference is 0 in every resample, so its CI is [0, 0]
    (an unpaired bootstrap would draw different layouts for the two sides and give a wide interval)."""
    multimodal, _, templates = pair
    same = _run(tmp_path / "same", 0, 1)
    out = compare_trainings(multimodal, same, resamples=200, templates=templates)
    for case in out["cases"]:
        for m in case["methods"].values():
            assert m["diff"]["success"]["diff"] == 0.0 and m["diff"]["success"]["ci95"] == [0.0, 0.0]
            if m["diff"]["frontier"] is not None:
                assert m["diff"]["frontier"]["ci95"] == [0.0, 0.0]
    (row,) = [r for r in out["step_matched_pooled"] if r["method"] == "dvac-alpha2"]
    assert row["layouts"] > EPISODES  # both tasks' layouts, kept apart although their seeds are the same
    assert row["v_inside_diff"]["mean"] == 0.0 and row["v_inside_diff"]["ci95"] == [0.0, 0.0]


def test_runs_that_are_not_a_multimodal_run_and_its_control_are_refused(pair, tmp_path):
    multimodal, control, _ = pair
    with pytest.raises(ValueError, match="demo_modes=1, not > 1"):
        check_pairable(control, control)
    with pytest.raises(ValueError, match="demo_modes=2, not 1"):
        check_pairable(multimodal, multimodal)
    other = _run(tmp_path / "other", 1, 1, train={"steps": 100})
    with pytest.raises(ValueError, match=r"differ in more than .*\(train\)"):
        check_pairable(multimodal, other)
    fewer = tmp_path / "fewer"
    write_synthetic_run(fewer, tasks=TASKS, methods=METHODS, episodes_per_unit=EPISODES - 2, max_steps=MAX_STEPS)
    doc = json.loads((fewer / "run.json").read_text())
    doc["config"] = {**control.config}
    (fewer / "run.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="different layout seeds"):
        check_pairable(multimodal, load_run(fewer))


def test_the_cli_writes_the_comparison_and_refuses_a_bad_pair(pair, tmp_path, capsys):
    multimodal, control, templates = pair
    for task, by_seed in templates.items():
        store_templates(multimodal.run_dir, task, list(by_seed.values()), 2, MAX_STEPS)
    out = tmp_path / "out"
    assert main(["compare-trainings", str(multimodal.run_dir), str(control.run_dir), "--out", str(out),
                 "--resamples", "50"]) == 0
    written = json.loads((out / "training_pair.json").read_text())
    assert written["num_modes"] == 2 and len(written["cases"]) == 2
    text = (out / "training_pair.md").read_text()
    assert "Unimodal vs multimodal training" in text and "dvac-alpha2" in text and "Δ frontier gap" in text
    assert (out / "training_pair.html").is_file()
    assert main(["compare-trainings", str(control.run_dir), str(multimodal.run_dir), "--out", str(out)]) != 0
    assert "demo_modes=1, not > 1" in capsys.readouterr().err


def test_the_pooled_mechanism_table_reads_the_pooled_choice_window(pair):
    """Pooled over both tasks, N_exec in - out and mode switches come from each run's pooled choice-window rows,
    whose layouts are every case's (the same seed in two tasks is two layouts)."""
    from dvac.bench.report.render import Block
    from dvac.bench.report.training_pair_blocks import training_pair_blocks

    multimodal, control, templates = pair
    out = compare_trainings(multimodal, control, resamples=100, templates=templates)
    for side in ("multimodal", "control"):
        block = out["choice_window"][side]
        cases = {r["method"]: 0 for c in block["cases"] for r in c["rows"]}
        for c in block["cases"]:
            for r in c["rows"]:
                cases[r["method"]] += r["layouts"]
        pooled = {r["method"]: r for r in block["pooled"]["rows"]}
        assert block["pooled"]["cases"] == len(TASKS)
        assert {m: r["layouts"] for m, r in pooled.items()} == cases
    blocks = training_pair_blocks(out)
    at = next(i for i, b in enumerate(blocks) if b == Block("h2", text="Pooled over cases (each case's layouts its own)"))
    table = blocks[at + 1]
    row = next(r for r in table.rows if r[0] == "dvac-alpha2")
    expected = {r["method"]: r for r in out["choice_window"]["multimodal"]["pooled"]["rows"]}["dvac-alpha2"]
    column = table.headers.index("N_exec in − out K>1")
    assert row[column] != "–" and row[column].startswith(f"{expected['n_exec_diff']['mean']:.2f}")
