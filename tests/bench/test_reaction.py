"""Reaction metrics: delays, variance response, clean pairing, success by delay, and a real perturbed evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dvac.bench.analysis import load_run
from dvac.bench.analysis.reaction import (
    DELAY_BINS,
    PerturbationEvent,
    delay_bin,
    paired_variance_response,
    parse_events,
    parse_extras,
    reaction_delay,
    reaction_summary,
    success_by_delay,
    summarize_reaction,
    variance_response,
)
from dvac.bench.analysis.run import Episode
from dvac.bench.report.reaction_blocks import reaction_blocks
from dvac.records import atomic_write_json, episode_record, trace_entry, write_episodes
from dvac.rundir import UnitKey

H = 16


def _calls(exec_lengths, steps):
    """Call steps of a policy that executes ``exec_lengths`` actions per call (a scripted replanning)."""
    starts, step = [], 0
    for n in exec_lengths:
        if step >= steps:
            break
        starts.append(step)
        step += n
    return starts


def _record(method, strategy, seed, *, success, steps, call_steps, v_total, condition="perturbed",
            events=(), variance=None):
    n_exec = [b - a for a, b in zip(call_steps, [*call_steps[1:], steps], strict=True)]
    trace = [trace_entry(step=s, n_exec=n, tau=None, v_total=v,
                         variance=(variance[i] if variance is not None else [v / H] * H))
             for i, (s, n, v) in enumerate(zip(call_steps, n_exec, v_total, strict=True))]
    return episode_record(
        task="push-v3", condition=condition, method=method, strategy=strategy, seed=seed, success=success,
        steps=steps, steps_to_success=steps if success else None, policy_calls=len(call_steps),
        nfe=10 * len(call_steps), exec_lengths=n_exec, inference_time_s=0.0, sim_time_s=0.0, chunk_size=H,
        operating=[0] * steps, trace=trace,
        perturbation=[{"step": s, "scheduled_step": s, "kind": "free_object", "body": "obj",
                       "displacement": [0.05, 0.0, 0.0], "goal_displaced": False, "index": i,
                       "direction_rank": 0} for i, s in enumerate(events)],
    )


def _write_run(run_dir, records):
    units = {}
    for rec in records:
        units.setdefault((rec["task"], rec["condition"], rec["method"]), []).append(rec)
    for (task, condition, method), recs in units.items():
        write_episodes(run_dir / "episodes" / f"{task}__{condition}__{method}.jsonl", recs)
    atomic_write_json(run_dir / "run.json", {
        "format_version": 1, "preset": "test", "config": {}, "versions": {}, "control_period_s": 0.0125,
        "policy_latency_s": None,
        "expected_units": [{"task": t, "condition": c, "method": m, "seeds": [r["seed"] for r in recs]}
                           for (t, c, m), recs in units.items()]})
    return load_run(run_dir)


# -- reaction delay --------------------------------------------------------------------------------


def test_reaction_delay_of_a_fixed_4_policy_is_exact():
    calls = _calls([4] * 10, 40)  # 0, 4, 8, ..., 36
    assert reaction_delay(calls, 10) == 2  # stale actions of steps 10, 11; the chunk planned at 12 sees it
    assert reaction_delay(calls, 11) == 1
    assert reaction_delay(calls, 12) == 4  # the call at 12 planned before the displacement at 12
    assert reaction_delay(calls, 0) == 4
    assert reaction_delay(calls, 36) is None  # the episode ends before another call (censored)
    delays = [reaction_delay(calls, s) for s in range(36)]
    assert sorted(set(delays)) == [1, 2, 3, 4]  # fixed-N: 1..N


def test_reaction_delay_of_a_scripted_adaptive_policy():
    calls = _calls([16, 3, 1, 1, 8, 16], 60)  # 0, 16, 19, 20, 21, 29
    assert calls == [0, 16, 19, 20, 21, 29]
    assert [reaction_delay(calls, s) for s in (5, 15, 16, 19, 20, 25)] == [11, 1, 3, 1, 1, 4]
    assert reaction_delay(calls, 29) is None


def test_shadow_queries_do_not_count_and_latency_offsets_do(tmp_path):
    """A shadow query (adopted: false) planned no executed chunk; under latency a chunk planned at c starts
    running at c + offset."""
    record = _record("x", {"kind": "x"}, 1, success=False, steps=20, call_steps=[0, 4, 8, 12],
                     v_total=[1.0, 9.0, 3.0, 1.0], events=[2])
    record["trace"][1]["adopted"] = False
    record["trace"][2]["offset"] = 2
    extras = parse_extras(record)
    assert extras.adopted.tolist() == [True, False, True, True] and extras.offset.tolist() == [0, 0, 2, 0]
    assert parse_extras(_record("y", {"kind": "y"}, 1, success=False, steps=8, call_steps=[0, 4],
                                v_total=[1.0, 1.0])).adopted is None
    run = _write_run(tmp_path, [record])
    (row,) = summarize_reaction(run, {(UnitKey("push-v3", "perturbed", "x"), 1): extras})["rows"]
    assert row["delay"]["mean"] == 8.0  # call 8 (the shadow query at 4 ran nothing) + offset 2 - step 2
    assert row["variance_response"]["v_total_ratio_median"] == pytest.approx(3.0)  # not the shadow's 9


def test_parse_events_accepts_the_list_none_and_the_old_single_dict():
    entry = {"step": 7, "scheduled_step": 5, "displacement": [0.0, 0.05, 0.0], "body": "obj", "kind": "free_object"}
    (event,) = parse_events([entry])
    assert event == PerturbationEvent(7, 5, (0.0, 0.05, 0.0), "obj", 0) and not event.as_scheduled
    assert parse_events(entry) == (event,)
    assert parse_events(None) == () == parse_events([])
    with pytest.raises(ValueError, match="needs step and displacement"):
        parse_events([{"step": 3}])
    with pytest.raises(ValueError, match="must increase strictly"):
        parse_events([entry, entry])
    with pytest.raises(ValueError, match="must be a list"):
        parse_events("step 3")


# -- variance response -----------------------------------------------------------------------------


def test_variance_response_on_a_hand_made_trace():
    steps = np.array([0, 4, 8, 12, 16])
    v_total = np.array([1.0, 2.0, 4.0, 10.0, 3.0])
    variance = np.zeros((5, 3))
    variance[:, 0] = [0.5, 1.0, 3.0, 9.0, 0.1]  # max_k V(k) per call
    out = variance_response(steps, v_total, variance, event_step=10)
    assert out["call_step"] == 12 and out["pre_calls"] == 3
    assert out["v_total"] == 10.0 and out["v_total_ratio"] == pytest.approx(10.0 / 2.0)  # median(1, 2, 4)
    assert out["v_max"] == 9.0 and out["v_max_ratio"] == pytest.approx(9.0 / 1.0)  # median(0.5, 1, 3)
    at_a_call = variance_response(steps, v_total, variance, event_step=12)  # planned before: next is 16
    assert at_a_call["call_step"] == 16 and at_a_call["pre_calls"] == 4
    assert at_a_call["v_total_ratio"] == pytest.approx(3.0 / 3.0)  # median(1, 2, 4, 10) = 3
    assert variance_response(steps, v_total, variance, event_step=16) is None
    first = variance_response(steps, v_total, variance, event_step=-1)  # nothing before it
    assert first["pre_calls"] == 0 and math.isnan(first["v_total_ratio"])
    with pytest.raises(ValueError, match="must agree"):
        variance_response(steps, v_total[:3], variance, 10)


def test_paired_variance_response_needs_an_identical_twin_up_to_the_displacement():
    def episode(v_total, condition):
        return Episode.from_record(_record("fixed-4", {"kind": "fixed", "n": 4}, 1, success=True, steps=20,
                                           call_steps=[0, 4, 8, 12, 16], v_total=v_total, condition=condition))

    perturbed = episode([1.0, 2.0, 4.0, 12.0, 3.0], "perturbed")
    clean = episode([1.0, 2.0, 4.0, 3.0, 3.0], "clean")
    assert paired_variance_response(perturbed, clean, 10)["v_total_ratio"] == pytest.approx(4.0)
    other = episode([1.0, 2.5, 4.0, 3.0, 3.0], "clean")  # differs before the displacement: not a twin
    assert paired_variance_response(perturbed, other, 10) is None


# -- success by delay, summary -----------------------------------------------------------------------


def test_delay_bins_and_success_by_delay():
    assert [delay_bin(d) for d in (1, 2, 3, 4, 5, 8, 9, 16, 17, 40, None)] == [
        "1", "2", "3-4", "3-4", "5-8", "5-8", "9-16", "9-16", ">=17", ">=17", "none"]
    assert len(DELAY_BINS) == 6
    with pytest.raises(ValueError, match="delay must be"):
        delay_bin(0)
    rows = success_by_delay([(1, True), (2, True), (12, False), (16, True), (None, False)])
    assert [(r["bin"], r["episodes"], r["successes"]) for r in rows] == [
        ("1", 1, 1), ("2", 1, 1), ("9-16", 2, 1), ("none", 1, 0)]
    lo, hi = rows[2]["success_ci95"]
    assert lo < 0.5 < hi


def test_reaction_summary_of_a_run(tmp_path):
    """Two methods on three seeds, perturbed and clean: every number checked by hand."""
    fixed4, fixed16 = {"kind": "fixed", "n": 4}, {"kind": "fixed", "n": 16}
    records = []
    for seed, event, ok4, ok16 in ((1, 10, True, False), (2, 5, True, True), (3, 16, False, False)):
        for method, strategy, n, ok in (("fixed-4", fixed4, 4, ok4), ("fixed-16", fixed16, 16, ok16)):
            calls = list(range(0, 40, n))
            v_clean = [1.0] * len(calls)
            v_pert = [2.0 if c > event and c - n <= event else 1.0 for c in calls]  # the first call after: 2x
            records.append(_record(method, strategy, seed, success=ok, steps=40, call_steps=calls,
                                   v_total=v_pert, events=[event]))
            records.append(_record(method, strategy, seed, success=True, steps=40, call_steps=calls,
                                   v_total=v_clean, condition="clean"))
    run = _write_run(tmp_path, records)
    summary = reaction_summary(run)
    rows = {r["method"]: r for r in summary["rows"]}
    assert set(rows) == {"fixed-4", "fixed-16"} and all(r["condition"] == "perturbed" for r in rows.values())
    r4, r16 = rows["fixed-4"], rows["fixed-16"]
    # Delays: fixed-4 -> 12-10, 8-5, 20-16; fixed-16 -> 16-10, 16-5, 32-16.
    assert (r4["delay"]["mean"], r4["delay"]["max"]) == (pytest.approx(3.0), 4)
    assert (r16["delay"]["min"], r16["delay"]["max"], r16["delay"]["mean"]) == (6, 16, pytest.approx(11.0))
    assert r4["success_rate"] == pytest.approx(2 / 3) and r16["success_rate"] == pytest.approx(1 / 3)
    assert r4["clean_pairs"]["n_pairs"] == 3 and r4["clean_pairs"]["clean_success_rate"] == 1.0
    assert r16["clean_pairs"]["clean_only"] == 2 and r16["clean_pairs"]["both"] == 1
    vr = r4["variance_response"]
    assert vr["v_total_ratio_median"] == pytest.approx(2.0) and vr["paired_v_total_ratio_median"] == pytest.approx(2.0)
    assert vr["paired_n"] == 3 and vr["v_total_ratio_above_1"] == 1.0
    assert r4["events"] == r4["events_as_scheduled"] == 3
    (schedule,) = summary["schedule"]
    assert (schedule["seeds"], schedule["identical"], schedule["differing_seeds"]) == (3, 3, [])
    (pooled,) = summary["success_by_delay"]
    bins = {b["bin"]: (b["episodes"], b["successes"]) for b in pooled["bins"]}
    assert bins == {"2": (1, 1), "3-4": (2, 1), "5-8": (1, 0), "9-16": (2, 1)}
    from dvac.bench.report.render import render_markdown

    text = render_markdown(reaction_blocks(summary), tmp_path)
    assert "Reaction to perturbations" in text and "fixed-16" in text
    assert reaction_blocks({"rows": []}) == []


def test_reaction_summary_flags_methods_whose_displacements_differ(tmp_path):
    strategy = {"kind": "fixed", "n": 4}
    records = [_record("fixed-4", strategy, 1, success=True, steps=20, call_steps=[0, 4, 8, 12, 16],
                       v_total=[1.0] * 5, events=[6]),
               _record("fixed-8", {"kind": "fixed", "n": 8}, 1, success=True, steps=20, call_steps=[0, 8, 16],
                       v_total=[1.0] * 3, events=[7])]
    summary = summarize_reaction(_write_run(tmp_path, records),
                                 {(UnitKey("push-v3", "perturbed", "fixed-4"), 1): parse_extras(records[0]),
                                  (UnitKey("push-v3", "perturbed", "fixed-8"), 1): parse_extras(records[1])})
    assert summary["schedule"][0]["differing_seeds"] == [1]
    assert all(r["clean_pairs"] is None for r in summary["rows"])  # no clean condition in this run


# -- a real evaluation ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch = pytest.importorskip("torch")
    from dvac.bench.policy import FlowPolicy, PolicyConfig, save_checkpoint

    torch.manual_seed(0)
    config = PolicyConfig(obs_dim=39, action_dim=4, chunk_size=8, width=32, depth=1, num_heads=2, num_steps=4)
    path = tmp_path_factory.mktemp("ckpt") / "policy"
    save_checkpoint(FlowPolicy(config), config, path)
    return path


def test_the_schedule_is_identical_across_methods_in_an_evaluation(tmp_path, tiny_checkpoint):
    """Three methods with different replanning times on the same seeds see the same displacements at the same
    steps, recorded in each episode; delays and clean twins come out as the conventions say."""
    from dvac.bench.evaluate import WorkUnit, run_unit

    seeds = (1_000_000, 1_000_001)
    methods = ("fixed-2", "fixed-8", "dvac-alpha2-L3")
    expected = []
    for condition in ("perturbed", "clean"):
        for method in methods:
            unit = WorkUnit(run_dir=str(tmp_path), checkpoint=str(tiny_checkpoint), task="push-v3",
                            condition=condition, method=method, seeds=seeds,
                            env={"max_episode_steps": 30, "perturbation_count": 2},
                            eval={"num_envs": 2, "num_steps": 4, "tail": 3})
            run_unit(unit)
            expected.append({"task": "push-v3", "condition": condition, "method": method, "seeds": list(seeds)})
    atomic_write_json(tmp_path / "run.json", {"format_version": 1, "preset": "test", "config": {},
                                              "versions": {}, "expected_units": expected})
    run = load_run(tmp_path)
    summary = reaction_summary(run)
    (schedule,) = summary["schedule"]
    assert schedule["seeds"] == 2 and schedule["identical"] == 2
    rows = {r["method"]: r for r in summary["rows"]}
    assert all(r["events"] == 4 and r["events_as_scheduled"] == 4 for r in rows.values())  # 2 per episode
    assert 1 <= rows["fixed-2"]["delay"]["min"] and rows["fixed-2"]["delay"]["max"] <= 2
    assert 1 <= rows["fixed-8"]["delay"]["min"] and rows["fixed-8"]["delay"]["max"] <= 8
    # Up to the first displacement the clean twin is the same episode: every first event pairs.
    assert all(r["variance_response"]["paired_n"] == 2 for r in rows.values())
    for method in methods:
        for ep in run.episodes[UnitKey("push-v3", "clean", method)]:
            assert ep.steps == 30
