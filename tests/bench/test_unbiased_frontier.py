"""The cross-fitted frontier gap: unbiased where the envelope is not, CIs that cover, wired into the summary."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dvac.bench.analysis.frontier import (
    case_data,
    case_frontier,
    crossfit_frontier_at,
    crossfit_gaps,
    frontier_at,
    pool_cases,
    resample_weights,
    split_masks,
)
from dvac.bench.analysis.summary import calibration_rows

# A known true curve: fixed-1 ... fixed-16 by cost; fixed-2 is the best, fixed-1 is dominated by it (true
# gap -0.02), the others lie on the true frontier (true gap 0); "method" sits just below the frontier.
COSTS = np.array([160.0, 80.0, 40.0, 20.0, 10.0, 30.0])
TRUE_P = np.array([0.62, 0.64, 0.62, 0.58, 0.45, 0.60])
N_FIXED = 5


def _replicates(n_rep: int, n_seeds: int, resamples: int, splits: int) -> dict[str, np.ndarray]:
    """Synthetic episodes of every replicate (Bernoulli successes, noisy costs), their bootstrap resamples'
    envelope gaps and cross-fitted gaps, vectorised over replicates: each (R, 1 + B, 6), row 0 the estimate."""
    rng = np.random.default_rng(1)
    success = (rng.random((n_rep, COSTS.size, n_seeds)) < TRUE_P[:, None]).astype(np.float64)
    cost = COSTS[:, None] * (1.0 + 0.1 * rng.standard_normal((n_rep, COSTS.size, n_seeds)))
    w = resample_weights(n_seeds, resamples, 0)  # (1 + B, S), shared by the replicates like by the methods
    s_all = np.einsum("bs,rms->rbm", w, success) / n_seeds
    c_all = np.einsum("bs,rms->rbm", w, cost) / n_seeds
    flat = (-1, COSTS.size)
    env, _ = frontier_at(c_all[..., :N_FIXED].reshape(-1, N_FIXED), s_all[..., :N_FIXED].reshape(-1, N_FIXED),
                         c_all.reshape(flat))
    halves = w[None, None] * split_masks(n_seeds, splits, 1)[:, :, None, :]  # (K, 2, 1 + B, S)
    count = halves.sum(-1)[:, :, None, :, None]
    s_half = np.einsum("khbs,rms->khrbm", halves, success) / count
    c_half = np.einsum("khbs,rms->khrbm", halves, cost) / count
    shape, fixed = (splits, 2, -1, COSTS.size), (splits, 2, -1, N_FIXED)
    xfit = crossfit_gaps(c_half[..., :N_FIXED].reshape(fixed), s_half[..., :N_FIXED].reshape(fixed),
                         c_half.reshape(shape), s_half.reshape(shape))
    return {"envelope": (s_all.reshape(flat) - env).reshape(n_rep, -1, COSTS.size),
            "xfit": xfit.reshape(n_rep, -1, COSTS.size)}


@pytest.fixture(scope="module")
def synthetic() -> dict[str, np.ndarray]:
    return _replicates(n_rep=300, n_seeds=50, resamples=150, splits=2)


def test_true_gaps_of_the_synthetic_curve() -> None:
    front, _ = frontier_at(COSTS[:N_FIXED], TRUE_P[:N_FIXED], COSTS)
    truth = TRUE_P - front
    assert truth[:N_FIXED] == pytest.approx([-0.02, 0.0, 0.0, 0.0, 0.0])
    assert truth[5] == pytest.approx(0.60 - (0.58 + np.log(1.5) / np.log(2) * 0.04))


def test_crossfit_removes_most_of_the_envelopes_bias(synthetic: dict[str, np.ndarray]) -> None:
    front, _ = frontier_at(COSTS[:N_FIXED], TRUE_P[:N_FIXED], COSTS)
    truth = TRUE_P - front
    bias_env = synthetic["envelope"][:, 0].mean(0) - truth
    bias_xfit = synthetic["xfit"][:, 0].mean(0) - truth
    on_front = [1, 2, 3]  # the noisy, near-flat part of the curve (fixed-16, the cheapest, is exact either way)
    # The envelope reads the horizons on the true frontier clearly below 0 (its own noise sets the bar) ...
    assert bias_env[on_front].mean() < -0.02
    assert np.all(bias_env[:N_FIXED - 1] < -0.005)
    # ... the cross-fitted gap less so, and on the other side: half the seeds choose the horizons, so a noisy
    # choice sometimes drops the true best and the bar falls slightly below the true curve (measured here:
    # +0.020 against the envelope's -0.028, at most +0.029 per horizon; the calibration rows show it on a real run).
    assert abs(bias_xfit[on_front].mean()) < abs(bias_env[on_front].mean())
    assert bias_xfit[on_front].mean() > 0
    assert np.all(np.abs(bias_xfit) < 0.03)
    assert abs(bias_xfit[5]) < abs(bias_env[5])  # the method near the frontier too


def test_crossfit_percentile_cis_cover_the_truth(synthetic: dict[str, np.ndarray]) -> None:
    front, _ = frontier_at(COSTS[:N_FIXED], TRUE_P[:N_FIXED], COSTS)
    truth = TRUE_P - front
    lo, hi = np.percentile(synthetic["xfit"][:, 1:], [2.5, 97.5], axis=1)  # (R, 6) each
    coverage = ((lo <= truth + 1e-12) & (truth - 1e-12 <= hi)).mean(0)
    assert np.all(coverage >= 0.9), coverage


def test_each_half_reads_the_other_halves_choice() -> None:
    # Half 0 sees fixed-a (cost 10) beat fixed-b (cost 20); half 1 sees the opposite.
    costs = np.array([[[[10.0, 20.0]], [[10.0, 20.0]]]])  # (K=1, 2, B=1, F=2)
    success = np.array([[[[0.8, 0.6]], [[0.5, 0.9]]]])
    query = np.full((1, 2, 1, 1), 20.0)
    values = crossfit_frontier_at(costs, success, query)
    # Half 0 reads half 1's envelope (a then b) through its own points: b's 0.6 at cost 20.
    # Half 1 reads half 0's envelope (a alone, b dominated): flat at a's 0.5 on half 1.
    assert values[0, :, 0, 0].tolist() == pytest.approx([0.6, 0.5])
    gaps = crossfit_gaps(costs, success, query, np.array([[[[0.7]], [[0.7]]]]))
    assert gaps[0, 0] == pytest.approx(np.mean([0.7 - 0.6, 0.7 - 0.5]))
    with pytest.raises(ValueError, match="costs"):
        crossfit_frontier_at(costs[0], success[0], query[0])


def test_split_masks_are_balanced_complements() -> None:
    m = split_masks(7, 3, [0, 1])
    assert m.shape == (3, 2, 7)
    assert np.all(m[:, 0] ^ m[:, 1]) and m[:, 0].sum(1).tolist() == [3, 3, 3]
    with pytest.raises(ValueError, match="n_seeds"):
        split_masks(1, 3, 0)


def _eps(kind: str, success: list[int], calls: int) -> list[SimpleNamespace]:
    return [SimpleNamespace(seed=s, kind=kind, success=bool(ok), policy_calls=calls, nfe=10 * calls, steps=100,
                            exec_lengths=np.full(calls, 4)) for s, ok in enumerate(success)]


def test_case_frontier_and_summary_carry_the_crossfit_gap() -> None:
    n = 10
    # fixed-1 always succeeds at 10 calls, fixed-2 never at 20: the envelope is fixed-1 alone, flat at 1 above
    # it; the method succeeds on every other seed at 15 calls, so on any half its gap is its half's rate - 1,
    # and over the two (balanced) halves of a split it is exactly 0.5 - 1.
    data = case_data("t", "clean", {"fixed-1": _eps("fixed", [1] * n, 10), "fixed-2": _eps("fixed", [0] * n, 20),
                                    "m": _eps("dvac", [s % 2 for s in range(n)], 15)})
    case = case_frontier(data, resamples=50, seed=0, splits=3)
    assert case["methods"]["m"]["xfit"]["gap"] == pytest.approx(-0.5)
    assert case["methods"]["m"]["frontier"]["calls"]["gap"] == pytest.approx(-0.5)
    assert case["methods"]["fixed-1"]["xfit"]["gap"] == pytest.approx(0.0)
    assert case["methods"]["fixed-2"]["xfit"]["gap"] == pytest.approx(-1.0)
    assert case["boot"]["m"]["xfit"].shape == (50,)
    pooled = pool_cases([case])
    assert {p["method"]: p["xfit"]["gap"] for p in pooled} == pytest.approx({"fixed-1": 0.0, "fixed-2": -1.0, "m": -0.5})
    calibration = calibration_rows(pooled)
    assert [c["method"] for c in calibration] == ["fixed-1", "fixed-2"]  # the fixed horizons only
    assert calibration[1]["envelope_gap"] == pytest.approx(-1.0) and calibration[1]["xfit_gap"] == pytest.approx(-1.0)
