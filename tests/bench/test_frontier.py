"""Tests for dvac.bench.analysis.frontier: envelope, log interpolation, flags, paired bootstrap, null gap, Holm."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bench.synthetic import DEFAULT_SYNTHETIC_METHODS, PEER_SYNTHETIC_METHODS, write_synthetic_run
from dvac.bench import analysis as A
from dvac.bench.analysis.frontier import (
    ABOVE,
    BELOW,
    WITHIN,
    bootstrap_stream,
    case_data,
    case_frontier,
    case_means,
    envelope_indices,
    frontier_at,
    null_curve_at,
    pool_cases,
    resample_weights,
)
from dvac.bench.stats import holm_adjust, mcnemar_exact
from dvac.rundir import UnitKey

# A fixed-horizon curve where fixed-1 is dominated: it costs the most and scores below fixed-2.
COSTS = [100.0, 50.0, 25.0, 12.5]  # fixed-1, fixed-2, fixed-4, fixed-8
SUCCESS = [0.6, 0.7, 0.65, 0.5]


def test_envelope_drops_the_dominated_horizon() -> None:
    assert envelope_indices(COSTS, SUCCESS).tolist() == [3, 2, 1]  # fixed-8, fixed-4, fixed-2; not fixed-1
    # At equal cost the better point is on it; an equal success at a higher cost is not.
    assert envelope_indices([10.0, 10.0, 20.0], [0.4, 0.6, 0.6]).tolist() == [1]
    assert envelope_indices([10.0, float("nan"), 20.0], [0.4, 0.9, 0.5]).tolist() == [0, 2]  # nan = absent


def test_frontier_interpolates_in_log_calls() -> None:
    values, position = frontier_at(COSTS, SUCCESS, [12.5 * math.sqrt(2), 12.5 * 2**0.75, 18.75, 25.0, 37.5])
    # Between fixed-8 (12.5, 0.5) and fixed-4 (25, 0.65): the fraction is log(c / 12.5) / log 2.
    assert values[0] == pytest.approx(0.575)  # the geometric midpoint
    assert values[1] == pytest.approx(0.5 + 0.75 * 0.15)
    assert values[2] == pytest.approx(0.5 + math.log(1.5) / math.log(2) * 0.15)  # not the linear-cost 0.575
    assert values[3] == pytest.approx(0.65)
    assert values[4] == pytest.approx(0.65 + math.log(1.5) / math.log(2) * 0.05)  # fixed-4 -> fixed-2
    assert position.tolist() == [WITHIN] * 5


def test_frontier_flags_extrapolation_and_stays_flat_above() -> None:
    values, position = frontier_at(COSTS, SUCCESS, [5.0, 12.5, 50.0, 75.0, 400.0, 0.0])
    # Below the cheapest horizon: the cheapest's success, flagged; at it: inside.
    assert (values[0], position[0]) == (0.5, BELOW)
    assert (values[1], position[1]) == (0.5, WITHIN)
    assert (values[2], position[2]) == (pytest.approx(0.7), WITHIN)
    # Past fixed-2 the best success at or below the cost stays 0.7: the dominated fixed-1 (0.6) never pulls it down.
    assert values[3] == pytest.approx(0.7) and values[4] == pytest.approx(0.7)
    assert position[3] == ABOVE and position[4] == ABOVE
    assert (values[5], position[5]) == (0.5, BELOW)  # zero cost is below every horizon
    # Batched rows are independent; a row without any fixed point gives nan.
    v, p = frontier_at([COSTS, [np.nan] * 4], [SUCCESS, [np.nan] * 4], [[30.0], [30.0]])
    assert v[0, 0] == pytest.approx(0.65 + math.log(30 / 25) / math.log(2) * 0.05) and math.isnan(v[1, 0])


def test_frontier_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="costs must be > 0"):
        frontier_at([0.0, 2.0], [0.5, 0.6], [1.0])
    with pytest.raises(ValueError, match="share a shape"):
        frontier_at([1.0, 2.0], [0.5], [1.0])
    with pytest.raises(ValueError, match="mean_n_exec must be > 0"):
        null_curve_at([-1.0, 2.0], [0.5, 0.6], [1.0])
    with pytest.raises(ValueError, match="resamples"):
        resample_weights(4, 0, 1)
    with pytest.raises(ValueError, match="seed"):
        bootstrap_stream(-1, "t", "c")


def test_null_curve_interpolates_without_envelope() -> None:
    # Random lengths at mean N_exec 2, 8, 8 (tied: merged to their mean 0.6) and 16; no envelope: 0.9 -> 0.6 falls.
    values, position = null_curve_at([2.0, 8.0, 8.0, 16.0], [0.9, 0.5, 0.7, 0.8], [4.0, 8.0, 1.0, 32.0, 16.0])
    assert values[0] == pytest.approx(0.75)  # log-midpoint of 2 and 8
    assert values[1] == pytest.approx(0.6)
    assert (values[2], position[2]) == (0.9, BELOW)
    assert (values[3], position[3]) == (0.8, ABOVE)
    assert (values[4], position[4]) == (0.8, WITHIN)
    assert position[:2].tolist() == [WITHIN, WITHIN]
    v, _ = null_curve_at([4.0, np.nan], [0.5, 0.5], [4.0])  # fewer than two random points: no curve
    assert math.isnan(v[0])


# --------------------------------------------------------------------------------------------------
# One case by hand: 4 layout seeds, every method on every seed unless said otherwise
# --------------------------------------------------------------------------------------------------


def _episodes(kind: str, success: list[int], calls: list[int], seeds: list[int] | None = None,
              n_exec: int = 4, steps: int = 100) -> list[SimpleNamespace]:
    seeds = seeds or [1, 2, 3, 4]
    return [SimpleNamespace(seed=s, kind=kind, success=bool(ok), policy_calls=c, nfe=10 * c, steps=steps,
                            exec_lengths=[n_exec] * c) for s, ok, c in zip(seeds, success, calls, strict=True)]


FIXED = {
    "fixed-1": _episodes("fixed", [1, 1, 1, 0], [40] * 4, n_exec=1),  # 0.75 at 40 calls: dominated by fixed-2
    "fixed-2": _episodes("fixed", [1, 1, 1, 1], [20] * 4, n_exec=2),  # 1.00 at 20
    "fixed-4": _episodes("fixed", [1, 1, 0, 0], [10] * 4, n_exec=4),  # 0.50 at 10
    "fixed-8": _episodes("fixed", [1, 0, 0, 0], [5] * 4, n_exec=8),  # 0.25 at 5
}


def _case(**methods: list[SimpleNamespace]) -> A.frontier.CaseData:
    return case_data("task", "clean", {**FIXED, **methods})


def test_case_gaps_by_hand() -> None:
    data = _case(**{"dvac-a": _episodes("dvac", [1, 1, 1, 0], [10, 10, 20, 20]),
                    "on-frontier": _episodes("speed", [1, 1, 0, 0], [10] * 4),
                    "cheap": _episodes("te", [1, 1, 1, 1], [2] * 4)})
    case = case_frontier(data, resamples=400, seed=3)
    m = case["methods"]
    # dvac-a: 0.75 at 15 calls; the frontier between fixed-4 (10, 0.5) and fixed-2 (20, 1.0) at 15.
    expected = 0.75 - (0.5 + 0.5 * math.log(1.5) / math.log(2))
    assert m["dvac-a"]["calls"] == 15.0 and m["dvac-a"]["success"] == 0.75
    assert m["dvac-a"]["frontier"]["calls"]["gap"] == pytest.approx(expected)
    assert m["dvac-a"]["frontier"]["calls"]["position"] == "within"
    lo, hi = m["dvac-a"]["frontier"]["calls"]["ci95"]
    assert lo <= expected <= hi and lo < hi
    # A method with fixed-4's very outcomes and cost sits on the frontier: gap 0 exactly.
    assert m["on-frontier"]["frontier"]["calls"]["gap"] == 0.0
    ci = m["on-frontier"]["frontier"]["calls"]["ci95"]
    assert ci[0] <= 0.0 <= ci[1]
    # Cheaper than every horizon: extrapolated at fixed-8's 0.25.
    assert m["cheap"]["frontier"]["calls"]["position"] == "below"
    assert m["cheap"]["frontier"]["calls"]["gap"] == pytest.approx(1.0 - 0.25)
    # Fixed horizons: 0 on the envelope, fixed-1 below it (0.75 - 1.0), never above.
    assert m["fixed-2"]["frontier"]["calls"]["gap"] == 0.0 and m["fixed-8"]["frontier"]["calls"]["gap"] == 0.0
    assert m["fixed-1"]["frontier"]["calls"]["gap"] == pytest.approx(-0.25)
    assert m["fixed-1"]["frontier"]["calls"]["ci95"][1] <= 0.0
    assert case["curves"]["calls"]["envelope"] == ["fixed-8", "fixed-4", "fixed-2"]
    # The other axes: NFE = 10 x calls here (same gaps); calls per 100 steps = calls (steps = 100).
    assert m["dvac-a"]["nfe"] == 150.0 and m["dvac-a"]["calls_per_100_steps"] == 15.0
    assert m["dvac-a"]["frontier"]["nfe"]["gap"] == pytest.approx(expected)
    # The paper-style comparison with fixed-4: +0.25 success at +50 % replans.
    assert m["dvac-a"]["vs_baseline"]["d_success"] == pytest.approx(0.25)
    assert m["dvac-a"]["vs_baseline"]["d_calls_pct"] == pytest.approx(50.0)
    assert m["dvac-a"]["null"] is None  # no random-length method in this case


def _reference_frontier(costs: list[float], success: list[float], c: float) -> float:
    """The frontier straight from its definition, with loops: envelope points, then log-linear between them."""
    points = sorted(zip(costs, success, strict=True), key=lambda p: (p[0], -p[1]))
    envelope: list[tuple[float, float]] = []
    for cost, s in points:
        if not envelope or s > envelope[-1][1]:
            envelope.append((cost, s))
    if c <= envelope[0][0]:
        return envelope[0][1]
    for (c0, s0), (c1, s1) in zip(envelope, envelope[1:], strict=False):
        if c0 <= c <= c1:
            return s0 + (math.log(c) - math.log(c0)) / (math.log(c1) - math.log(c0)) * (s1 - s0)
    return envelope[-1][1]


def test_bootstrap_recomputes_the_fixed_points_and_the_envelope() -> None:
    rng = np.random.default_rng(5)
    n = 30
    seeds = list(range(n))
    fixed = {f"fixed-{k}": _episodes("fixed", rng.integers(0, 2, n).tolist(), rng.integers(c, 2 * c, n).tolist(),
                                     seeds) for k, c in ((1, 40), (2, 20), (4, 10), (8, 5))}
    method = _episodes("dvac", rng.integers(0, 2, n).tolist(), rng.integers(8, 20, n).tolist(), seeds)
    data = case_data("t", "c", {**fixed, "m": method})
    resamples = 300
    case = case_frontier(data, resamples=resamples, seed=11)
    weights = resample_weights(n, resamples, bootstrap_stream(11, "t", "c"))
    expected = []
    for w in weights[1:]:
        def mean(eps: list[SimpleNamespace], attr: str, w: np.ndarray = w) -> float:
            return float(sum(w[e.seed] * float(getattr(e, attr)) for e in eps) / w.sum())
        costs = [mean(fixed[k], "policy_calls") for k in fixed]
        succ = [mean(fixed[k], "success") for k in fixed]
        expected.append(mean(method, "success") - _reference_frontier(costs, succ, mean(method, "policy_calls")))
    got = case["boot"]["m"]["calls"]
    assert got == pytest.approx(np.array(expected), abs=1e-12)
    assert case["methods"]["m"]["frontier"]["calls"]["ci95"] == pytest.approx(list(np.percentile(expected, [2.5, 97.5])))
    # Holding the fixed points at their point estimates would give another (narrower) interval.
    point = case_means(data, weights[:1])
    fixed_idx = [data.methods.index(k) for k in fixed]
    means = case_means(data, weights[1:])
    frozen = means["success"][:, -1] - frontier_at(point["calls"][0, fixed_idx], point["success"][0, fixed_idx],
                                                   means["calls"][:, -1])[0]
    assert not np.allclose(frozen, got)
    assert np.std(frozen) < np.std(got)


def test_subset_method_is_compared_on_its_own_seeds() -> None:
    # An expensive oracle ran on seeds 1 and 2 only: there fixed-8 scores 0.5 (1/2), not 0.25 (1/4).
    data = _case(**{"oracle-hindsight": _episodes("oracle-hindsight", [1, 1], [5, 5], seeds=[1, 2])})
    m = case_frontier(data, resamples=200)["methods"]["oracle-hindsight"]
    assert m["episodes"] == 2
    assert m["frontier"]["calls"]["gap"] == pytest.approx(1.0 - 0.5)
    assert m["vs_baseline"]["d_success"] == pytest.approx(1.0 - 1.0)  # fixed-4 wins seeds 1 and 2 too


def test_null_gap_with_random_methods() -> None:
    randoms = {"random-a": _episodes("random", [1, 1, 1, 0], [10] * 4, n_exec=2),  # 0.75 at mean N_exec 2
               "random-b": _episodes("random", [1, 0, 0, 0], [10] * 4, n_exec=8)}  # 0.25 at mean N_exec 8
    data = _case(**randoms, **{"dvac-a": _episodes("dvac", [1, 1, 0, 0], [10] * 4, n_exec=4)})
    case = case_frontier(data, resamples=300)
    m = case["methods"]
    # Null curve at N_exec 4 (log-midpoint of 2 and 8): 0.5, so the gap is 0.5 - 0.5 = 0.
    assert m["dvac-a"]["n_exec"] == 4.0
    assert m["dvac-a"]["null"]["gap"] == pytest.approx(0.0) and m["dvac-a"]["null"]["position"] == "within"
    lo, hi = m["dvac-a"]["null"]["ci95"]
    assert lo <= 0.0 <= hi
    # fixed-1 (N_exec 1) is below the random range: clamped at random-a's 0.75 and flagged.
    assert m["fixed-1"]["null"]["gap"] == pytest.approx(0.75 - 0.75) and m["fixed-1"]["null"]["position"] == "below"
    assert m["random-a"]["null"] is None and m["random-b"]["null"] is None  # the curve's own points
    assert [p["method"] for p in case["curves"]["null"]["random_points"]] == ["random-a", "random-b"]
    # With one random method there is no null curve.
    one = case_frontier(_case(**{"random-a": randoms["random-a"]}), resamples=50)
    assert all(v["null"] is None for v in one["methods"].values())


def test_no_fixed_method_gives_no_frontier() -> None:
    data = case_data("t", "c", {"dvac-a": _episodes("dvac", [1, 0, 1, 0], [5] * 4)})
    m = case_frontier(data, resamples=50)["methods"]["dvac-a"]
    assert m["frontier"] == {"calls": None, "nfe": None, "calls_per_100_steps": None}
    assert m["vs_baseline"] is None


def test_pooled_gap_is_the_mean_of_case_gaps() -> None:
    a = case_frontier(_case(**{"dvac-a": _episodes("dvac", [1, 1, 1, 0], [10, 10, 20, 20])}), resamples=300)
    b = case_frontier(case_data("task", "perturbed", {**FIXED, "dvac-a": _episodes("dvac", [1, 1, 1, 1], [10] * 4)}),
                      resamples=300)
    (entry,) = [p for p in pool_cases([a, b]) if p["method"] == "dvac-a"]
    gaps = [a["methods"]["dvac-a"]["frontier"]["calls"]["gap"], b["methods"]["dvac-a"]["frontier"]["calls"]["gap"]]
    assert gaps[1] == pytest.approx(0.5)  # 1.0 vs fixed-4's 0.5 at 10 calls
    assert entry["frontier"]["calls"]["gap"] == pytest.approx(np.mean(gaps)) and entry["cases"] == 2
    lo, hi = entry["frontier"]["calls"]["ci95"]
    assert lo <= np.mean(gaps) <= hi
    assert entry["null"] is None


def test_holm_hand_computed() -> None:
    # m = 4, sorted 0.005, 0.01, 0.03, 0.04 -> 4 x 0.005 = 0.02, 3 x 0.01 = 0.03, 2 x 0.03 = 0.06,
    # max(0.06, 1 x 0.04) = 0.06; back in input order:
    assert holm_adjust([0.01, 0.04, 0.03, 0.005]).tolist() == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # The running maximum matters: 3 x 0.01 = 0.03, 2 x 0.02 = 0.04, 1 x 0.03 = 0.03 -> 0.04.
    assert holm_adjust([0.03, 0.01, 0.02]).tolist() == pytest.approx([0.04, 0.03, 0.04])
    assert holm_adjust([0.5, 0.9]).tolist() == pytest.approx([1.0, 1.0])  # capped at 1


# --------------------------------------------------------------------------------------------------
# In summary.json
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def peer_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    methods = {k: DEFAULT_SYNTHETIC_METHODS[k] for k in ("fixed-1", "fixed-2", "fixed-4", "fixed-8", "fixed-16",
                                                         "dvac-alpha1", "dvac-alpha2")}
    return write_synthetic_run(tmp_path_factory.mktemp("peer") / "run", tasks=("reach-v3",),
                               conditions=("clean", "perturbed"), methods={**methods, **PEER_SYNTHETIC_METHODS},
                               episodes_per_unit=12, chunk_size=16, max_steps=80, seed=4)


def test_summary_carries_frontier_and_null_gaps(peer_run: Path) -> None:
    run = A.load_run(peer_run)
    summary = A.summarize(run, resamples=300)
    cases = {(c["task"], c["condition"]): c for c in A.frontier_cases(run, resamples=300)}
    for row in summary["rows"]:
        entry = cases[(row["task"], row["condition"])]["methods"][row["method"]]
        assert row["kind"] == entry["kind"]
        assert row["frontier_cost_axis"] == "policy calls per episode"
        assert row["frontier_gap"] == entry["frontier"]["calls"]["gap"]
        assert row["frontier_gap_ci95"] == entry["frontier"]["calls"]["ci95"]
        assert row["frontier_gap_nfe"] == entry["frontier"]["nfe"]["gap"]
        assert row["frontier_gap_per_100_steps"] == entry["frontier"]["calls_per_100_steps"]["gap"]
        assert row["frontier_success_at_cost"] == pytest.approx(row["success_rate"] - row["frontier_gap"])
        assert row["replans_mean"] == pytest.approx(entry["calls"])
        assert row["exec_len_mean"] == pytest.approx(entry["n_exec"])
        eps = run.episodes[UnitKey(row["task"], row["condition"], row["method"])]
        assert row["calls_per_100_steps"] == pytest.approx(100 * sum(e.policy_calls for e in eps)
                                                           / sum(e.steps for e in eps))
        if row["kind"] == "random":
            assert row["null_gap"] is None
        else:
            assert row["null_gap"] == entry["null"]["gap"] and row["null_gap_ci95"] == entry["null"]["ci95"]
        if row["kind"] == "fixed":
            assert row["frontier_gap"] <= 1e-12
    assert summary["frontier"]["resamples"] == 300 and len(summary["frontier"]["cases"]) == 2
    assert all(c["null_model"] for c in summary["frontier"]["cases"])
    assert {p["method"] for p in summary["frontier"]["pooled"]} == {r["method"] for r in summary["rows"]}
    vs = {(r["condition"], r["method"]): r for r in summary["vs_baseline"]}
    rows = {(r["condition"], r["method"]): r for r in summary["rows"]}
    for (condition, method), r in vs.items():
        base = rows[(condition, "fixed-4")]
        assert r["d_success"] == pytest.approx(rows[(condition, method)]["success_rate"] - base["success_rate"])
        assert r["d_replans_pct"] == pytest.approx(100 * (rows[(condition, method)]["replans_mean"]
                                                          / base["replans_mean"] - 1))
    # The same run gives the same summary (the bootstrap is seeded).
    assert A.summarize(run, resamples=300)["rows"] == summary["rows"]


def test_summary_p_holm_is_holm_over_every_paired_test(peer_run: Path) -> None:
    summary = A.summarize(A.load_run(peer_run), resamples=50)
    paired = summary["paired"]
    assert len(paired) == 2 * 2 * 5  # 2 conditions x 2 DVAC methods x 5 fixed horizons
    raw = [p["p_value"] for p in paired]
    assert all(p["p_value"] == mcnemar_exact(p["dvac_only"], p["baseline_only"]) for p in paired)
    # By hand: the i-th smallest raw p times (m - i + 1), then a running maximum, capped at 1.
    order = sorted(range(len(raw)), key=lambda i: raw[i])
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, (len(raw) - rank) * raw[i])
        assert paired[i]["p_holm"] == pytest.approx(min(1.0, running))
        assert paired[i]["p_holm"] >= paired[i]["p_value"]


def test_old_run_without_random_or_fixed(tmp_path: Path) -> None:
    run_dir = write_synthetic_run(tmp_path / "r", tasks=("t",), methods={
        "fixed-4": DEFAULT_SYNTHETIC_METHODS["fixed-4"], "dvac-alpha2": DEFAULT_SYNTHETIC_METHODS["dvac-alpha2"]},
        episodes_per_unit=3, chunk_size=8, max_steps=40)
    rows = {r["method"]: r for r in A.summarize(A.load_run(run_dir), resamples=50)["rows"]}
    assert rows["dvac-alpha2"]["frontier_gap"] is not None and rows["dvac-alpha2"]["null_gap"] is None
    only_dvac = write_synthetic_run(tmp_path / "d", tasks=("t",), methods={
        "dvac-alpha2": DEFAULT_SYNTHETIC_METHODS["dvac-alpha2"]}, episodes_per_unit=2, chunk_size=8, max_steps=40)
    (row,) = A.summarize(A.load_run(only_dvac), resamples=50)["rows"]
    assert row["frontier_gap"] is None and row["frontier_gap_ci95"] is None and row["null_gap"] is None


# --------------------------------------------------------------------------------------------------
# Episodes without NFE, episodes without policy calls
# --------------------------------------------------------------------------------------------------


def _without_nfe(episodes: list[SimpleNamespace]) -> list[SimpleNamespace]:
    """The same episodes from a policy that leaves ``ChunkOutput.nfe`` at its default 0."""
    return [SimpleNamespace(**{**vars(ep), "nfe": 0}) for ep in episodes]


DVAC_A = _episodes("dvac", [1, 1, 1, 0], [10, 10, 20, 20])


def test_no_reported_nfe_leaves_the_nfe_axis_out_and_keeps_the_others() -> None:
    with_nfe = case_frontier(_case(**{"dvac-a": DVAC_A}), resamples=300, seed=3)
    data = case_data("task", "clean", {k: _without_nfe(v) for k, v in {**FIXED, "dvac-a": DVAC_A}.items()})
    case = case_frontier(data, resamples=300, seed=3)
    assert "no episode reports its NFE" in case["curves"]["nfe"]["omitted"]
    assert case["curves"]["nfe"]["fixed_points"] == [] and case["curves"]["nfe"]["envelope"] == []
    for name, m in case["methods"].items():
        assert m["frontier"]["nfe"] is None
        # the other axes are those of the same episodes with their NFE reported
        for axis in ("calls", "calls_per_100_steps"):
            assert m["frontier"][axis] == with_nfe["methods"][name]["frontier"][axis]
    assert case["curves"]["calls"] == with_nfe["curves"]["calls"]
    (pooled,) = [p for p in pool_cases([case]) if p["method"] == "dvac-a"]
    assert pooled["frontier"]["nfe"] is None and pooled["frontier"]["calls"] is not None


def test_nfe_reported_by_only_some_methods_leaves_the_nfe_axis_out() -> None:
    # dvac-a's NFE 0 would otherwise sit "below" every fixed horizon on the NFE axis: a gap that means nothing.
    case = case_frontier(_case(**{"dvac-a": _without_nfe(DVAC_A)}), resamples=100)
    assert case["curves"]["nfe"]["omitted"] == ("episodes of ['dvac-a'] call the policy but report NFE 0: "
                                               "the NFE axis is left out")
    assert all(m["frontier"]["nfe"] is None for m in case["methods"].values())
    assert case["methods"]["dvac-a"]["frontier"]["calls"]["gap"] == pytest.approx(
        0.75 - (0.5 + 0.5 * math.log(1.5) / math.log(2)))


def test_a_run_without_nfe_is_summarized_and_reported_on_policy_calls(tmp_path: Path) -> None:
    from dvac.bench import report as R

    run_dir = write_synthetic_run(tmp_path / "run", tasks=("t",), methods={
        k: DEFAULT_SYNTHETIC_METHODS[k] for k in ("fixed-4", "fixed-8", "dvac-alpha2")},
        episodes_per_unit=3, chunk_size=8, max_steps=40, num_steps=0)  # num_steps=0: every episode has nfe 0
    summary = A.summarize(A.load_run(run_dir), resamples=50)
    rows = {r["method"]: r for r in summary["rows"]}
    assert rows["dvac-alpha2"]["frontier_gap"] is not None and rows["dvac-alpha2"]["frontier_gap_nfe"] is None
    (case,) = summary["frontier"]["cases"]
    assert "omitted" in case["curves"]["nfe"]
    paths = R.build_report(run_dir, latency_s=0.2)
    assert paths.markdown.is_file()


def test_a_fixed_horizon_episode_without_policy_calls_is_refused() -> None:
    # A resample drawing only such a seed would put the horizon at cost 0: off the log-cost axis.
    empty = [SimpleNamespace(**{**vars(ep), "policy_calls": 0, "nfe": 0, "steps": 0, "exec_lengths": []})
             if ep.seed == 3 else ep for ep in FIXED["fixed-8"]]
    with pytest.raises(ValueError, match=r"task / clean: fixed method 'fixed-8' has an episode with "
                                         r"policy_calls=0 \(seed 3, steps=0\)"):
        case_frontier(case_data("task", "clean", {**FIXED, "fixed-8": empty}), resamples=10)


def test_a_method_without_policy_calls_sits_below_the_cheapest_horizon() -> None:
    idle = [SimpleNamespace(**{**vars(ep), "policy_calls": 0, "nfe": 0, "steps": 0, "exec_lengths": []})
            for ep in _episodes("te", [0, 0, 0, 0], [1] * 4)]
    case = case_frontier(_case(idle=idle), resamples=100)
    entry = case["methods"]["idle"]["frontier"]
    for axis in ("calls", "nfe"):  # no call, so its NFE 0 is no missing report: the NFE axis stays
        assert entry[axis]["position"] == "below" and entry[axis]["gap"] == pytest.approx(0.0 - 0.25)
    assert "omitted" not in case["curves"]["nfe"]
