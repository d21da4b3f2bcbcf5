"""Tests for dvac.bench.analysis: loading, summary numbers, offline replay and the phase analyses."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import dvac
from bench.synthetic import write_synthetic_run
from dvac.bench import analysis as A
from dvac.bench.phases import phase_segments
from dvac.bench.stats import mcnemar_exact, point_biserial, wilson_interval
from dvac.records import to_jsonable
from dvac.rundir import UnitKey, write_summary

H = 4  # chunk size of the hand-made runs

FIXED8 = {"kind": "fixed", "n": 8}
ALPHA2 = {"kind": "dvac", "alpha": 2.0, "tau": None, "tail": 5, "window": 5, "n_min": 1, "n_max": None}
TAU = {"kind": "dvac", "alpha": None, "tau": 0.004, "tail": 5, "window": 3, "n_min": 2, "n_max": 12}


# --------------------------------------------------------------------------------------------------
# Hand-made runs
# --------------------------------------------------------------------------------------------------


def _record(method: str, strategy: dict[str, Any], seed: int, *, success: bool, steps: int,
            exec_lengths: list[int], operating: list[int] | None = None, task: str = "task-a",
            condition: str = "clean", variances: list[list[float]] | None = None) -> dict[str, Any]:
    """One consistent episode record: calls at the cumulative executed lengths."""
    call_steps = np.concatenate([[0], np.cumsum(exec_lengths)[:-1]]).astype(int).tolist()
    if variances is None:
        variances = [[0.01 * (i + 1)] * H for i in range(len(exec_lengths))]
    return {
        "task": task, "condition": condition, "method": method, "strategy": strategy, "seed": seed,
        "success": success, "steps": steps, "steps_to_success": steps - 1 if success else None,
        "policy_calls": len(exec_lengths), "nfe": 10 * len(exec_lengths), "exec_lengths": exec_lengths,
        "inference_time_s": 0.1, "sim_time_s": 0.2, "chunk_size": H,
        "operating": operating if operating is not None else [0] * steps,
        "trace": [{"step": s, "n_exec": n, "tau": None, "v_total": float(sum(v)), "variance": v}
                  for s, n, v in zip(call_steps, exec_lengths, variances, strict=True)],
    }


def _write_run(root: Path, units: dict[tuple[str, str, str], list[dict[str, Any]]],
               planned_seeds: dict[tuple[str, str, str], list[int]] | None = None, **meta: Any) -> Path:
    (root / "episodes").mkdir(parents=True, exist_ok=True)
    expected = []
    for key, records in units.items():
        seeds = (planned_seeds or {}).get(key) or [r["seed"] for r in records]
        expected.append({"task": key[0], "condition": key[1], "method": key[2], "seeds": seeds})
        if records is not None:
            text = "".join(json.dumps(r) + "\n" for r in records)
            (root / "episodes" / UnitKey(*key).filename).write_text(text)
    run_json = {"format_version": 1, "preset": "tiny", "config": {"episodes": 3}, "versions": {"dvac": "test"},
                "expected_units": expected, "policy_latency_s": 0.05, "control_period_s": 0.01, **meta}
    (root / "run.json").write_text(json.dumps(run_json))
    return root


@pytest.fixture()
def tiny_run(tmp_path: Path) -> Path:
    """Two methods on three shared seeds, numbers small enough to check by hand."""
    base = [
        _record("fixed-8", FIXED8, 1, success=True, steps=10, exec_lengths=[8, 2]),
        _record("fixed-8", FIXED8, 2, success=False, steps=16, exec_lengths=[8, 8]),
        _record("fixed-8", FIXED8, 3, success=True, steps=9, exec_lengths=[8, 1]),
    ]
    dvac_eps = [
        _record("dvac-alpha2", ALPHA2, 1, success=True, steps=6, exec_lengths=[3, 2, 1]),
        _record("dvac-alpha2", ALPHA2, 2, success=True, steps=4, exec_lengths=[4]),
        _record("dvac-alpha2", ALPHA2, 3, success=False, steps=8, exec_lengths=[4, 4]),
    ]
    return _write_run(tmp_path / "tiny", {("task-a", "clean", "fixed-8"): base,
                                         ("task-a", "clean", "dvac-alpha2"): dvac_eps})


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    methods = {"fixed-4": {"kind": "fixed", "n": 4}, "fixed-8": FIXED8, "dvac-alpha2": ALPHA2, "dvac-tau": TAU,
               "dvac-alpha0.5-w2": {**ALPHA2, "alpha": 0.5, "window": 2, "n_min": 3}}
    return write_synthetic_run(tmp_path_factory.mktemp("syn") / "run", tasks=("task-a", "task-b"),
                               conditions=("clean", "perturbed"), methods=methods, episodes_per_unit=5,
                               chunk_size=12, max_steps=60, seed=3)


# --------------------------------------------------------------------------------------------------
# Summary by hand
# --------------------------------------------------------------------------------------------------


def test_summary_numbers_by_hand(tiny_run: Path) -> None:
    summary = A.summarize(A.load_run(tiny_run))
    rows = {r["method"]: r for r in summary["rows"]}
    base, dv = rows["fixed-8"], rows["dvac-alpha2"]
    assert base["episodes"] == 3 and dv["episodes"] == 3
    assert base["success_rate"] == pytest.approx(2 / 3)
    assert base["success_ci95"] == pytest.approx(list(wilson_interval(2, 3)))
    assert base["replans_mean"] == pytest.approx(2.0)
    assert base["steps_mean"] == pytest.approx((10 + 16 + 9) / 3)
    assert base["nfe_mean"] == pytest.approx(20.0)
    assert base["exec_len_mean"] == pytest.approx((8 + 2 + 8 + 8 + 8 + 1) / 6)  # pooled over calls
    # task time = steps * 0.01 + calls * 0.05 (run.json's control period and measured latency)
    assert base["task_time_s_mean"] == pytest.approx(((10 + 16 + 9) * 0.01 + 6 * 0.05) / 3)
    assert dv["replans_mean"] == pytest.approx(2.0)
    assert dv["exec_len_mean"] == pytest.approx((3 + 2 + 1 + 4 + 4 + 4) / 6)
    assert dv["task_time_s_mean"] == pytest.approx(((6 + 4 + 8) * 0.01 + 6 * 0.05) / 3)
    assert set(base) == {"task", "condition", "method", "train_seed", "kind", "episodes", "success_rate", "success_ci95",
                         "replans_mean", "steps_mean", "nfe_mean", "calls_per_100_steps", "exec_len_mean",
                         "task_time_s_mean", "frontier_cost_axis", "frontier_gap", "frontier_gap_ci95",
                         "frontier_success_at_cost", "frontier_position", "frontier_extrapolated",
                         "frontier_gap_nfe", "frontier_gap_nfe_ci95", "frontier_gap_per_100_steps",
                         "frontier_gap_per_100_steps_ci95", "frontier_gap_xfit", "frontier_gap_xfit_ci95",
                         "null_gap", "null_gap_ci95", "null_success_at_n_exec", "null_extrapolated"}
    assert (base["kind"], dv["kind"]) == ("fixed", "dvac")
    assert base["calls_per_100_steps"] == pytest.approx(100 * 6 / (10 + 16 + 9))
    # The frontier is fixed-8 alone (2/3 at 2 calls); DVAC's 2/3 at the same 2 calls sits on it.
    assert dv["frontier_gap"] == pytest.approx(0.0) and dv["frontier_success_at_cost"] == pytest.approx(2 / 3)
    assert dv["null_gap"] is None and dv["null_gap_ci95"] is None  # no random-length methods
    # Seeds: 1 both succeed, 2 only DVAC, 3 only the baseline.
    (pair,) = summary["paired"]
    assert (pair["dvac_method"], pair["baseline_method"]) == ("dvac-alpha2", "fixed-8")
    assert (pair["both"], pair["baseline_only"], pair["dvac_only"], pair["neither"]) == (1, 1, 1, 0)
    assert pair["n_pairs"] == 3
    assert pair["p_value"] == pytest.approx(mcnemar_exact(1, 1)) and pair["p_value"] == 1.0
    assert pair["p_holm"] == 1.0  # a family of one test: Holm leaves it as it is
    assert summary["missing"] == []
    assert summary["config"] == {"episodes": 3} and summary["versions"] == {"dvac": "test"}


def test_paired_matches_on_seed_not_position(tmp_path: Path) -> None:
    # The DVAC file lists seeds in another order and lacks seed 3: pairs are matched by seed.
    base = [_record("fixed-8", FIXED8, s, success=ok, steps=8, exec_lengths=[8])
            for s, ok in ((1, False), (2, False), (3, True))]
    dv = [_record("dvac-alpha2", ALPHA2, s, success=ok, steps=8, exec_lengths=[8]) for s, ok in ((2, True), (1, True))]
    run_dir = _write_run(tmp_path / "r", {("task-a", "clean", "fixed-8"): base, ("task-a", "clean", "dvac-alpha2"): dv},
                         planned_seeds={("task-a", "clean", "dvac-alpha2"): [1, 2, 3]})
    summary = A.summarize(A.load_run(run_dir))
    (pair,) = summary["paired"]
    assert pair["n_pairs"] == 2
    assert (pair["both"], pair["baseline_only"], pair["dvac_only"], pair["neither"]) == (0, 0, 2, 0)
    assert summary["missing"][0]["missing_seeds"] == [3]


def test_write_summary_is_strict_json(tiny_run: Path) -> None:
    run = A.load_run(tiny_run)
    path = write_summary(run.run_dir, A.summarize(run))
    assert path == tiny_run / "summary.json"
    text = path.read_text()
    assert "NaN" not in text
    assert json.loads(text) == json.loads(json.dumps(to_jsonable(A.summarize(run))))
    assert not list(tiny_run.glob(".summary.json.*"))  # no temp file left behind


# --------------------------------------------------------------------------------------------------
# Loading and errors
# --------------------------------------------------------------------------------------------------


def test_missing_dir_and_bad_format(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="run directory not found"):
        A.load_run(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="run.json"):
        A.load_run(tmp_path / "empty")
    run_dir = _write_run(tmp_path / "v2", {}, format_version=2)
    with pytest.raises(ValueError, match="format_version=2"):
        A.load_run(run_dir)


def test_incomplete_run_loads_what_is_there(tmp_path: Path) -> None:
    eps = [_record("fixed-8", FIXED8, s, success=True, steps=8, exec_lengths=[8]) for s in (1, 2)]
    run_dir = _write_run(tmp_path / "r", {("task-a", "clean", "fixed-8"): eps, ("task-a", "clean", "dvac-alpha2"): None},
                         planned_seeds={("task-a", "clean", "fixed-8"): [1, 2, 3, 4],
                                        ("task-a", "clean", "dvac-alpha2"): [1, 2, 3, 4]})
    # An interrupted write leaves a truncated last line: tolerated and noted.
    path = run_dir / "episodes" / "task-a__clean__fixed-8.jsonl"
    path.write_text(path.read_text() + '{"task": "task-a", "condit')
    run = A.load_run(run_dir)
    assert [ep.seed for ep in run.episodes[UnitKey("task-a", "clean", "fixed-8")]] == [1, 2]
    missing = {m["method"]: m for m in run.missing}
    assert missing["fixed-8"]["reason"] == "incomplete" and missing["fixed-8"]["missing_seeds"] == [3, 4]
    assert missing["dvac-alpha2"]["reason"] == "no episode file" and missing["dvac-alpha2"]["found"] == 0
    assert not run.complete
    assert run.notes == ("task-a__clean__fixed-8.jsonl:3: skipped a truncated last line (interrupted write)",)
    assert A.summarize(run)["missing"] == [dict(m) for m in run.missing]


def test_malformed_lines_raise(tmp_path: Path) -> None:
    good = _record("fixed-8", FIXED8, 1, success=True, steps=8, exec_lengths=[8])
    run_dir = _write_run(tmp_path / "r", {("task-a", "clean", "fixed-8"): [good]})
    path = run_dir / "episodes" / "task-a__clean__fixed-8.jsonl"
    path.write_text("{not json\n" + json.dumps(good) + "\n")
    with pytest.raises(ValueError, match=r"fixed-8\.jsonl:1: invalid JSON"):
        A.load_run(run_dir)
    path.write_text(json.dumps({**good, "operating": [0, 1]}) + "\n")
    with pytest.raises(ValueError, match="one label per step"):
        A.load_run(run_dir)
    path.write_text(json.dumps({**good, "method": "other"}) + "\n")
    with pytest.raises(ValueError, match="but the file is for"):
        A.load_run(run_dir)
    bad_trace = {**good, "trace": [{**good["trace"][0], "variance": [0.1] * (H + 1)}]}
    path.write_text(json.dumps(bad_trace) + "\n")
    with pytest.raises(ValueError, match="chunk_size"):
        A.load_run(run_dir)


def test_episode_without_calls_loads(tmp_path: Path) -> None:
    record = {**_record("fixed-8", FIXED8, 1, success=False, steps=0, exec_lengths=[8]), "trace": [],
              "exec_lengths": [], "policy_calls": 0}
    ep = A.Episode.from_record(record)
    assert ep.variance.shape == (0, H) and ep.call_phase.shape == (0,)
    assert A.replay([ep], {"alpha": 2}).n_exec[0].shape == (0,)


def test_any_strategy_kind_loads_but_only_dvac_and_fixed_are_compared(tmp_path: Path) -> None:
    ensemble = {"kind": "temporal-ensembling", "n": 4, "decay": 0.1}
    units = {
        ("task-a", "clean", "ensemble"): [_record("ensemble", ensemble, s, success=True, steps=8, exec_lengths=[4, 4])
                                          for s in (1, 2)],
        ("task-a", "clean", "fixed-8"): [_record("fixed-8", FIXED8, s, success=s == 1, steps=8, exec_lengths=[8])
                                         for s in (1, 2)],
        ("task-a", "clean", "dvac-alpha2"): [_record("dvac-alpha2", ALPHA2, s, success=True, steps=8,
                                                     exec_lengths=[4, 4]) for s in (1, 2)],
    }
    run = A.load_run(_write_run(tmp_path / "r", units))
    assert run.method_kind("ensemble") == "temporal-ensembling"
    assert run.strategy("ensemble") == ensemble
    summary = A.summarize(run)
    assert [r["method"] for r in summary["rows"]] == ["ensemble", "fixed-8", "dvac-alpha2"]
    # Paired tests, the default replay traces and the online check stay with kinds "dvac" and "fixed".
    assert [(p["dvac_method"], p["baseline_method"]) for p in summary["paired"]] == [("dvac-alpha2", "fixed-8")]
    assert [(ep.method, ep.seed) for ep in A.select_episodes(run)] == [("fixed-8", 1), ("fixed-8", 2)]
    assert [c["method"] for c in A.online_consistency(run)] == ["dvac-alpha2"]
    record = units[("task-a", "clean", "ensemble")][0]
    for bad in ({"kind": ""}, {"kind": 3}, {"n": 8}, "fixed", None):
        with pytest.raises(ValueError, match="non-empty string kind"):
            A.Episode.from_record({**record, "strategy": bad})


def test_duplicate_seed_keeps_last(tmp_path: Path) -> None:
    first = _record("fixed-8", FIXED8, 1, success=False, steps=8, exec_lengths=[8])
    again = _record("fixed-8", FIXED8, 1, success=True, steps=8, exec_lengths=[8])
    run = A.load_run(_write_run(tmp_path / "r", {("task-a", "clean", "fixed-8"): [first, again]}))
    (ep,) = run.episodes[UnitKey("task-a", "clean", "fixed-8")]
    assert ep.success is True
    assert run.notes == ("task-a__clean__fixed-8.jsonl: seed 1 appears more than once; kept the last",)


# --------------------------------------------------------------------------------------------------
# Offline replay
# --------------------------------------------------------------------------------------------------


def _oracle_dvac(variance: np.ndarray, *, alpha: float | None, tau: float | None, window: int, n_min: int,
                 n_max: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The paper's rule for one episode in plain Python, independent of dvac: variance (C, H) -> (N_exec, tau).

    tau = mean + alpha * population std over every V value of the episode's last ``window`` chunks (the
    current chunk joins after its decision; with an empty window, the first chunk's own values, as
    ``dvac.rule`` documents), or the fixed tau. N_exec = N_max if no k has V(k) > tau, else
    max(N_min, min such k), capped at N_max (default: the chunk size H).
    """
    chunks = [[float(x) for x in row] for row in variance]
    n_out, tau_out = [], []
    for c, v in enumerate(chunks):
        if tau is None:
            past = chunks[max(0, c - window) : c] or [v]
            values = [x for chunk in past for x in chunk]
            mean = sum(values) / len(values)
            threshold = mean + alpha * math.sqrt(sum((x - mean) ** 2 for x in values) / len(values))
        else:
            threshold = tau
        cap = len(v) if n_max is None else n_max
        high = [k for k, x in enumerate(v) if x > threshold]
        n_out.append(cap if not high else min(cap, max(n_min, high[0])))
        tau_out.append(threshold)
    return np.array(n_out, dtype=np.int64), np.array(tau_out, dtype=np.float64)


def _oracle_for(variance: np.ndarray, settings: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    config = A.ReplaySettings.from_mapping(settings)
    return _oracle_dvac(variance, alpha=config.alpha, tau=config.tau, window=config.window, n_min=config.n_min,
                        n_max=config.n_max)


# Four chunks (H = 4) worked by hand with alpha = 1, window = 2:
#   call 0: empty window -> its own values 1,1,1,5: mean 2, std sqrt(3); V(3) = 5 > 3.73 -> N = 3
#   call 1: window {call 0}: same tau; V(3) = 4 > 3.73 -> N = 3
#   call 2: window {0, 1}: mean 2.25, var 17.5 / 8; V(2) = 9 > 3.73 -> N = 2
#   call 3: window {1, 2} (call 0 left): mean 2.375, var 65.875 / 8; nothing above -> N = H = 4
HAND_VARIANCE = np.array([[1.0, 1, 1, 5], [1, 2, 3, 4], [0, 0, 9, 0], [0, 0, 0, 0]])
HAND_TAU = [2 + math.sqrt(3), 2 + math.sqrt(3), 2.25 + math.sqrt(17.5 / 8), 2.375 + math.sqrt(65.875 / 8)]


@pytest.mark.parametrize(("settings", "n_exec", "tau"), [
    ({"alpha": 1, "window": 2}, [3, 3, 2, 4], HAND_TAU),
    ({"alpha": 1, "window": 2, "n_min": 3}, [3, 3, 3, 4], HAND_TAU),
    ({"alpha": 1, "window": 2, "n_max": 2}, [2, 2, 2, 2], HAND_TAU),
    ({"tau": 4.5}, [3, 4, 2, 4], [4.5] * 4),
])
def test_replay_and_oracle_match_a_hand_worked_episode(settings: dict, n_exec: list[int], tau: list[float]) -> None:
    ep = _episode([0] * 8, [0, 2, 4, 6], HAND_VARIANCE)
    result = A.replay([ep], settings)
    np.testing.assert_array_equal(result.n_exec[0], n_exec)
    np.testing.assert_allclose(result.tau[0], tau, rtol=1e-12)
    oracle_n, oracle_tau = _oracle_for(HAND_VARIANCE, settings)
    np.testing.assert_array_equal(oracle_n, n_exec)
    np.testing.assert_allclose(oracle_tau, tau, rtol=1e-12)


def test_recorded_and_replayed_dvac_decisions_match_the_oracle(synthetic_run: Path) -> None:
    run = A.load_run(synthetic_run)
    expected_consistency = []
    for method in ("dvac-alpha2", "dvac-tau", "dvac-alpha0.5-w2"):
        strategy = run.strategy(method)
        result = A.replay(run, strategy, methods=[method])
        assert len(result.episodes) == 2 * 2 * 5  # tasks x conditions x seeds
        for ep, n_exec, tau in zip(result.episodes, result.n_exec, result.tau, strict=True):
            oracle_n, oracle_tau = _oracle_for(ep.variance, strategy)
            np.testing.assert_array_equal(ep.n_exec, oracle_n)  # what the online rule recorded
            np.testing.assert_allclose(ep.tau, oracle_tau, rtol=1e-12)
            np.testing.assert_array_equal(n_exec, oracle_n)  # what the replay decides
            np.testing.assert_allclose(tau, oracle_tau, rtol=1e-12)
            np.testing.assert_allclose(ep.v_total, ep.variance.sum(axis=1), rtol=1e-12)
        calls = sum(ep.n_exec.size for ep in result.episodes)
        expected_consistency.append({"method": method, "calls": calls, "matching_calls": calls, "episodes": 20,
                                     "matching_episodes": 20})
    assert A.online_consistency(run) == expected_consistency


@pytest.mark.parametrize("settings", [{"alpha": 1.5, "window": 3}, {"tau": 0.003, "n_min": 2}, {"alpha": 0.0},
                                      {"alpha": 2, "tail": 5, "window": 5, "n_max": 6}])
def test_replay_matches_paper_reference_and_is_batch_independent(synthetic_run: Path, settings: dict) -> None:
    run = A.load_run(synthetic_run)
    episodes = A.select_episodes(run)  # fixed-horizon baselines: the paper's offline scan
    assert {ep.kind for ep in episodes} == {"fixed"}
    batched = A.replay(episodes, settings)
    for ep, n_exec, tau in zip(episodes, batched.n_exec, batched.tau, strict=True):
        expected_n, expected_tau = _oracle_for(ep.variance, settings)
        np.testing.assert_array_equal(n_exec, expected_n)
        np.testing.assert_allclose(tau, expected_tau, rtol=1e-12)
    # float32 (an online run on a GPU policy) replays too. Its tau differs from the float64 oracle's by
    # rounding only, so every call whose V(k) all lie clear of tau must decide as the oracle does.
    single = A.replay(episodes, settings, dtype=np.float32)
    clear_calls = total_calls = 0
    for ep, n_exec in zip(episodes, single.n_exec, strict=True):
        rounded = ep.variance.astype(np.float32).astype(np.float64)
        expected_n, expected_tau = _oracle_for(rounded, settings)
        clear = np.all(np.abs(rounded - expected_tau[:, None]) > 1e-4 * np.abs(expected_tau[:, None]), axis=1)
        assert n_exec.dtype == np.int64
        np.testing.assert_array_equal(n_exec[clear], expected_n[clear])
        clear_calls, total_calls = clear_calls + int(clear.sum()), total_calls + clear.size
    assert clear_calls >= 0.99 * total_calls
    # Replaying one episode alone gives the same decisions as inside the batch.
    alone = A.replay(episodes[3:4], settings)
    np.testing.assert_array_equal(alone.n_exec[0], batched.n_exec[3])


def test_replay_settings_parsing() -> None:
    tau = A.ReplaySettings.from_mapping({"tau": 0.01})
    assert tau.tau == 0.01 and tau.alpha is None and not tau.adaptive and tau.label == "tau=0.01"
    alpha = A.ReplaySettings.from_mapping({"alpha": 2, "tail": 5, "window": 5})
    assert alpha.adaptive and alpha.alpha == 2 and alpha.window == 5 and alpha.label == "alpha=2"
    assert A.ReplaySettings.from_mapping({}).alpha == 2.0
    assert A.ReplaySettings.from_mapping(TAU).n_min == 2  # a recorded strategy dict works as-is
    with pytest.raises(ValueError, match="not both"):
        A.ReplaySettings.from_mapping({"alpha": 1, "tau": 0.1})
    with pytest.raises(ValueError, match="unknown replay setting"):
        A.ReplaySettings.from_mapping({"alpah": 1})
    with pytest.raises(ValueError, match="tau"):
        A.ReplaySettings.from_mapping({"tau": -1.0})
    with pytest.raises(ValueError, match="window"):
        A.ReplaySettings.from_mapping({"alpha": 1, "window": 0})
    with pytest.raises(ValueError, match="alpha=None, tau=None"):
        A.ReplaySettings(alpha=None, tau=None)


def test_replay_uses_the_core_rule(synthetic_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    original = dvac.DVAC.decide_detailed

    def spy(self, variance, env_ids=None):
        calls.append(variance.shape)
        return original(self, variance, env_ids)

    monkeypatch.setattr(dvac.DVAC, "decide_detailed", spy)
    episodes = A.select_episodes(A.load_run(synthetic_run))
    A.replay(episodes, {"alpha": 2})
    # Batched: one decide per call index, over every episode that still has a call.
    assert len(calls) == max(ep.n_exec.size for ep in episodes)
    assert calls[0][0] == len(episodes)


# --------------------------------------------------------------------------------------------------
# Phase analyses
# --------------------------------------------------------------------------------------------------


def _episode(operating: list[int], call_steps: list[int], variance: np.ndarray, *, task: str = "t") -> A.Episode:
    record = _record("fixed-2", {"kind": "fixed", "n": 2}, 0, success=True, steps=len(operating),
                     exec_lengths=np.diff(call_steps + [len(operating)]).tolist(), operating=operating, task=task,
                     variances=variance.tolist())
    return A.Episode.from_record(record)


def test_phase_correlation_is_point_biserial_of_calls() -> None:
    # Two calls per phase; a tau between the two variance levels gives N_exec = 0 -> n_min in OPERATING.
    operating = [0, 0, 1, 1, 1, 1, 0, 0]
    low, high = [0.001] * H, [0.1] * H
    ep = _episode(operating, [0, 2, 4, 6], np.array([low, high, high, low]))
    result = A.replay([ep], {"tau": 0.01})
    np.testing.assert_array_equal(result.n_exec[0], [H, 1, 1, H])
    out = A.phase_correlation(result)
    r, p = point_biserial([H, 1, 1, H], [0, 1, 1, 0])
    assert out["pooled"]["r"] == pytest.approx(r) and r == pytest.approx(-1.0)
    assert out["per_task"]["t"]["n_exec_mean_operating"] == 1.0
    assert out["per_task"]["t"]["n_exec_mean_moving"] == H
    # Everything above tau: constant N_exec, so the correlation is undefined and says why.
    flat = A.phase_correlation(A.replay([ep], {"tau": 1e-6}))
    assert math.isnan(flat["pooled"]["r"]) and flat["pooled"]["reason"] == "constant x"


def test_phase_change_near() -> None:
    labels = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 0])
    # Changes at steps 4 and 10; radius 2 flags 2..6 and 8..10.
    np.testing.assert_array_equal(A.phase_change_near(labels, 2), [0, 0, 1, 1, 1, 1, 1, 0, 1, 1, 1])
    np.testing.assert_array_equal(A.phase_change_near(labels, 0), (np.arange(11) == 4) | (np.arange(11) == 10))
    np.testing.assert_array_equal(A.phase_change_near(np.array([0, 1]), 5), [1, 1])  # shorter than the window
    with pytest.raises(ValueError, match="radius"):
        A.phase_change_near(labels, -1)


def test_future_aligned_pairs_by_hand() -> None:
    operating = [0, 0, 1, 1, 0]
    variance = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])
    ep = _episode(operating, [0, 2], variance)
    out = A.future_aligned_correlation([ep], change_radius=0)["per_task"]["t"]
    assert out["k"] == [0, 1, 2, 3]
    # k=1: (call 0 -> step 1, V=2, phase 0), (call 1 -> step 3, V=6, phase 1)  -> only 2 pairs: undefined.
    assert out["n"] == [2, 2, 2, 1]  # step 2+3=5 is past the end
    assert all(math.isnan(r) for r in out["r_phase"])
    # Two episodes pooled give enough pairs; check k=0 against a direct computation.
    ep2 = _episode([1, 1, 0, 0, 0, 1], [0, 3], np.array([[9.0, 1, 1, 1], [2.0, 1, 1, 1]]))
    pooled = A.future_aligned_correlation([ep, ep2], change_radius=1)["pooled"]
    x0, y0 = [1.0, 5.0, 9.0, 2.0], [0, 1, 1, 0]
    assert pooled["r_phase"][0] == pytest.approx(point_biserial(x0, y0)[0])
    # A change within 1 step of the call: none at step 0 (both), one at step 2 (change at 2), one at 3 (at 2).
    near = [A.phase_change_near(np.array(operating), 1)[[0, 2]], A.phase_change_near(np.array([1, 1, 0, 0, 0, 1]), 1)[[0, 3]]]
    np.testing.assert_array_equal(np.concatenate(near), [0, 1, 0, 1])
    assert pooled["r_change"][0] == pytest.approx(point_biserial(x0, [0, 1, 0, 1])[0])


def test_vtotal_analyses() -> None:
    ep = _episode([0, 0, 1, 1, 0, 0], [0, 2, 4], np.array([[0.01] * H, [1.0] * H, [0.0] * H]))
    per_ep = A.episode_vtotal_correlation([ep])[0]
    assert per_ep["r"] == pytest.approx(point_biserial([0.04, 4.0, 0.0], [0, 1, 0])[0])
    assert per_ep["mean_v_total"] == pytest.approx((0.04 + 4.0) / 3)
    by_phase = A.log10_vtotal_by_phase([ep])["t"]
    np.testing.assert_allclose(by_phase["moving"], [math.log10(0.04)])
    np.testing.assert_allclose(by_phase["operating"], [math.log10(4.0)])
    assert by_phase["nonpositive"] == 1  # log10(0) is excluded and counted
    dist = A.vtotal_phase_distribution([ep])["t"]
    assert dist["operating"]["median"] == pytest.approx(math.log10(4.0)) and dist["moving"]["n"] == 1


def test_latency_and_phase_label_tables(tiny_run: Path) -> None:
    np.testing.assert_allclose(A.task_time_s(np.array([10, 20]), np.array([2, 4]), control_period_s=0.1,
                                             latency_s=0.5), [2.0, 4.0])
    with pytest.raises(ValueError, match="latency_s"):
        A.task_time_s(1, 1, control_period_s=0.1, latency_s=-1)
    run = A.load_run(tiny_run)
    rows = {r["method"]: r for r in A.latency_table(run, latency_s=0.2)}
    assert rows["fixed-8"]["time_at_latency_s"] == pytest.approx(((10 + 16 + 9) * 0.01 + 6 * 0.2) / 3)
    assert rows["fixed-8"]["time_measured_s"] == pytest.approx(A.summarize(run)["rows"][0]["task_time_s_mean"])
    (labels,) = A.phase_label_stats(run)
    assert labels["fraction_operating"] == 0.0 and labels["episodes_without_operating"] == 6
    ep = _episode([1, 0, 1, 1, 0, 1], [0], np.ones((1, H)))
    assert len(phase_segments(ep.operating)) == 3


def test_sweep_and_analyze_write_analysis_json(synthetic_run: Path) -> None:
    run = A.load_run(synthetic_run)
    defaults = A.default_sweep_settings(A.select_episodes(run))
    assert len(defaults) == 20
    assert sum(s.adaptive for s in defaults) == len(A.ALPHA_GRID)
    data = A.analyze(synthetic_run, settings=[{"tau": 0.003}, {"alpha": 1.0}])
    written = json.loads((synthetic_run / "analysis.json").read_text())
    assert written == data
    assert [e["label"] for e in data["sweep"]] == ["tau=0.003", "alpha=1"]
    episodes = A.select_episodes(run)
    direct = A.phase_correlation(A.replay(episodes, {"tau": 0.003}))
    assert data["sweep"][0]["pooled"]["r"] == pytest.approx(direct["pooled"]["r"])
    assert data["episodes_used"]["methods"] == ["fixed-4", "fixed-8"]
    assert set(data["future_aligned"]["per_task"]) == {"task-a", "task-b"}
    assert len(data["future_aligned"]["pooled"]["r_phase"]) == 12  # one r per future index k < H
    assert len(data["episode_vtotal_correlation"]) == len(episodes)
    assert data["online_consistency"] == A.online_consistency(run)
    assert [(c["method"], c["matching_calls"] == c["calls"], c["matching_episodes"])
            for c in data["online_consistency"]] == [(m, True, 20) for m in ("dvac-alpha2", "dvac-tau", "dvac-alpha0.5-w2")]
