"""The choice-window analysis on synthetic episodes with known answers (dvac.bench.analysis.choice_window)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dvac.bench.analysis.choice_window import (
    ModeTemplates,
    choice_window_summary,
    count_mode_switches,
    spans_window,
    step_matched_contrast,
    window_contrast,
)
from dvac.rundir import UnitKey

H = 4


def _episode(method, seed, v_in, v_out, n_in, n_out, window=(20, 30), steps=60, hand_path=None, task="reach-v3"):
    """Calls every 4 steps; those whose chunk [s, s+4) overlaps ``window`` get (v_in, n_in), the rest (v_out, n_out)."""
    call_steps = np.arange(0, steps, 4)
    inside = spans_window(call_steps, H, window)
    return SimpleNamespace(method=method, seed=seed, task=task, condition="clean", train_seed=0,
                           chunk_size=H, call_steps=call_steps,
                           v_total=np.where(inside, v_in, v_out).astype(float),
                           n_exec=np.where(inside, n_in, n_out).astype(np.int64), hand_path=hand_path)


def test_a_chunk_spans_the_window_when_it_overlaps_it():
    # chunks [14, 18) [16, 20) [18, 22) ... [28, 32) [30, 34) against [20, 30)
    steps = np.array([14, 16, 18, 26, 29, 30])
    assert spans_window(steps, H, (20, 30)).tolist() == [False, False, True, True, True, False]


def test_window_contrast_recovers_the_planted_differences():
    episodes = [_episode("dvac", s, 2.0 + s, 1.0 + s, 2, 8) for s in range(5)]
    episodes += [_episode("fixed-4", s, 1.0, 1.0, 4, 4) for s in range(5)]
    windows = {s: (20, 30) for s in range(5)}
    rows = {r["method"]: r for r in window_contrast(episodes, windows, resamples=200)}
    assert rows["dvac"]["layouts"] == 5
    assert rows["dvac"]["v_inside"] == pytest.approx(4.0) and rows["dvac"]["v_outside"] == pytest.approx(3.0)
    assert rows["dvac"]["v_diff"]["mean"] == pytest.approx(1.0)
    assert rows["dvac"]["v_diff"]["ci95"] == pytest.approx([1.0, 1.0])
    assert rows["dvac"]["n_exec_diff"]["mean"] == pytest.approx(-6.0)
    assert rows["fixed-4"]["v_diff"]["mean"] == pytest.approx(0.0)


def test_layouts_without_a_window_are_left_out():
    episodes = [_episode("dvac", s, 2.0, 1.0, 2, 8) for s in range(3)]
    rows = window_contrast(episodes, {0: (20, 30), 1: None}, resamples=50)
    assert rows[0]["layouts"] == 1 and rows[0]["v_diff"]["ci95"] is None


def test_the_step_matched_contrast_pairs_by_method_and_layout():
    a = [_episode("dvac", s, 3.0, 1.0, 2, 8) for s in range(4)]
    b = [_episode("dvac", s, 1.0, 1.0, 6, 8) for s in range(3)]  # layout 3 has no partner
    rows = step_matched_contrast(a, b, {s: (20, 30) for s in range(4)}, resamples=100)
    (row,) = rows
    assert row["layouts"] == 3
    assert row["v_inside_diff"]["mean"] == pytest.approx(2.0)
    assert row["v_outside_diff"]["mean"] == pytest.approx(0.0)
    assert row["n_exec_inside_diff"]["mean"] == pytest.approx(-4.0)


def _templates(window=(10, 30)):
    """Two modes that coincide before step 10, then run 0.1 m apart in y (left +, right -)."""
    t = np.arange(40)
    spread = np.clip((t - 10) / 10.0, 0.0, 1.0) * 0.1
    left = np.stack([0.01 * t, spread, np.zeros(40)], axis=1)
    right = np.stack([0.01 * t, -spread, np.zeros(40)], axis=1)
    return ModeTemplates(seed=0, paths=(left, right), window=window)


def test_a_path_that_follows_one_mode_does_not_switch():
    tpl = _templates()
    assert count_mode_switches(tpl.paths[0], tpl) == 0
    assert count_mode_switches(tpl.paths[1], tpl) == 0


def test_a_path_that_crosses_from_one_mode_to_the_other_switches_once():
    tpl = _templates()
    path = tpl.paths[0].copy()
    path[22:] = tpl.paths[1][22:]
    assert count_mode_switches(path, tpl) == 1
    path[26:] = tpl.paths[0][26:]
    assert count_mode_switches(path, tpl) == 2


def test_a_path_between_the_modes_or_without_a_window_counts_no_switch():
    tpl = _templates()
    middle = 0.5 * (tpl.paths[0] + tpl.paths[1])
    assert count_mode_switches(middle, tpl) == 0
    assert count_mode_switches(middle, ModeTemplates(0, tpl.paths, None)) is None
    assert count_mode_switches(middle[:5], tpl) is None  # ended before the window


def test_templates_are_checked():
    with pytest.raises(ValueError, match="window"):
        ModeTemplates(0, _templates().paths, (5, 5))
    with pytest.raises(ValueError, match=">= 2 mode paths"):
        ModeTemplates(0, _templates().paths[:1], (1, 5))


def test_the_summary_is_empty_without_modes_and_counts_switches_with_them():
    tpl = _templates()
    crossing = tpl.paths[0].copy()
    crossing[22:] = tpl.paths[1][22:]
    episodes = (_episode("dvac", 0, 2.0, 1.0, 2, 8, window=tpl.window, steps=40, hand_path=crossing),)
    key = UnitKey("reach-v3", "clean", "dvac", 0)
    run = SimpleNamespace(config={"demo_modes": 2}, units=[key], episodes={key: episodes}, run_dir=None)
    summary = choice_window_summary(run, templates={"reach-v3": {0: tpl}}, resamples=20)
    (row,) = summary["cases"][0]["rows"]
    assert summary["num_modes"] == 2 and row["switches_mean"] == 1.0 and row["switched_share"] == 1.0
    assert row["v_diff"]["mean"] == pytest.approx(1.0)
    assert choice_window_summary(SimpleNamespace(config={}, units=[key], episodes={key: episodes})) == {}


def test_evaluation_records_carry_the_end_effector_path_when_asked(tmp_path):
    """One tiny-policy episode with ``record_hand_path``: one hand position per step, the first the layout's
    reset position, in mm; without it the record has no such field (records of other runs stay as they were)."""
    pytest.importorskip("torch")
    from bench.policies import TINY, make_checkpoint
    from dvac.bench.analysis.run import Episode
    from dvac.bench.envs import EnvConfig, make_env
    from dvac.bench.evaluate import WorkUnit, run_unit
    from dvac.records import read_jsonl
    from dvac.rundir import episodes_path

    checkpoint = make_checkpoint(tmp_path / "policy", **TINY)
    seed = 1_000_000
    run_unit(WorkUnit(run_dir=str(tmp_path / "run"), checkpoint=str(checkpoint), task="reach-v3", condition="clean",
                      method="fixed-4", seeds=(seed,), env={"max_episode_steps": 12},
                      eval={"num_envs": 1, "num_steps": 2, "tail": 2, "record_hand_path": True}))
    (record,) = read_jsonl(episodes_path(tmp_path / "run", UnitKey("reach-v3", "clean", "fixed-4")))
    run_unit(WorkUnit(run_dir=str(tmp_path / "plain"), checkpoint=str(checkpoint), task="reach-v3",
                      condition="clean", method="fixed-4", seeds=(seed,), env={"max_episode_steps": 12},
                      eval={"num_envs": 1, "num_steps": 2, "tail": 2}))
    (plain,) = read_jsonl(episodes_path(tmp_path / "plain", UnitKey("reach-v3", "clean", "fixed-4")))
    assert "hand_path" not in plain and Episode.from_record(plain).hand_path is None
    env = make_env(EnvConfig("reach-v3", max_episode_steps=12), seed=seed)
    obs, _ = env.reset(seed=seed)
    env.close()
    assert len(record["hand_path"]) == record["steps"] == 12
    assert np.allclose(np.asarray(record["hand_path"][0]) / 1000.0, obs[:3], atol=6e-4)
    episode = Episode.from_record(record)
    assert episode.hand_path.shape == (12, 3) and np.allclose(episode.hand_path[0], obs[:3], atol=6e-4)
    with pytest.raises(ValueError, match="hand_path must have one"):
        Episode.from_record({**record, "hand_path": record["hand_path"][:5]})


def test_the_summary_pools_cases_with_each_case_s_layouts_its_own():
    """Two tasks on the same layout seed: pooled, they are two layouts (not one), each read on its own task's
    window, and the switch counts are every case's episodes."""
    tpl = _templates()
    crossing = tpl.paths[0].copy()
    crossing[22:] = tpl.paths[1][22:]
    late = ModeTemplates(0, tpl.paths, (20, 36))
    keys = [UnitKey("reach-v3", "clean", "dvac", 0), UnitKey("push-v3", "clean", "dvac", 0)]
    episodes = {keys[0]: (_episode("dvac", 0, 3.0, 1.0, 2, 8, window=tpl.window, steps=60, hand_path=crossing),),
                keys[1]: (_episode("dvac", 0, 5.0, 1.0, 4, 8, window=late.window, steps=60, hand_path=tpl.paths[0],
                                   task="push-v3"),)}
    run = SimpleNamespace(config={"demo_modes": 2}, units=keys, episodes=episodes, run_dir=None)
    summary = choice_window_summary(run, templates={"reach-v3": {0: tpl}, "push-v3": {0: late}}, resamples=20)
    (row,) = summary["pooled"]["rows"]
    assert summary["pooled"]["cases"] == 2 and summary["pooled"]["layouts_with_window"] == 2
    assert row["layouts"] == 2
    assert row["v_diff"]["mean"] == pytest.approx((2.0 + 4.0) / 2)
    assert row["n_exec_diff"]["mean"] == pytest.approx((-6 - 4) / 2)
    assert row["switch_episodes"] == 2 and row["switches_mean"] == 0.5 and row["switched_share"] == 0.5

    # The report lays the pooled rows out first, beside one table per case; one case alone gets no pooled table.
    from dvac.bench.report.choice_window_blocks import choice_window_blocks

    blocks = choice_window_blocks(summary)
    tables = [b for b in blocks if b.kind == "table"]
    assert len(tables) == 3 and any("Pooled over 2 cases" in b.text for b in blocks)
    assert tables[0].rows[0][1] == "2" and tables[0].rows[0][4].startswith("3.000")
    one = {**summary, "cases": summary["cases"][:1], "pooled": {**summary["pooled"], "cases": 1}}
    assert len([b for b in choice_window_blocks(one) if b.kind == "table"]) == 1
