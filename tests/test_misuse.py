"""Library misuse that used to pass silently: each is refused with a ValueError naming the argument and its
value, or (an empty batch) handled as NumPy users expect."""

from __future__ import annotations

import copy
import pickle
from types import SimpleNamespace

import numpy as np
import pytest

import dvac
from dvac.maths import adaptive_threshold


class Policy:
    """H = 4, A = 1; a rising variance V(k) = k; ``nfe`` is what every call reports."""

    chunk_size, action_dim = 4, 1

    def __init__(self, nfe=10):
        self.nfe = nfe

    def predict_chunk(self, obs):
        b = len(obs)
        # duck-typed like a user's own output class (dvac.ChunkOutput itself refuses a bad nfe when made)
        return SimpleNamespace(actions=np.zeros((b, 4, 1)), variance=np.tile(np.arange(4.0), (b, 1)), estimates=None,
                               nfe=self.nfe, samples=None, sample_variances=None)


def full_rule(num_envs=3, horizon=4, window=2, seed=0):
    """A rule whose every window is full (its whole-batch steady path applies), and the chunks it saw."""
    rng = np.random.default_rng(seed)
    rule = dvac.DVAC(alpha=1.0, window=window, num_envs=num_envs)
    history = [rng.lognormal(size=(num_envs, horizon)) for _ in range(window + 1)]
    for v in history:
        rule.decide(v)
    assert rule._full
    return rule, history


# -- one rule, one executor ------------------------------------------------------------------------------


def test_a_rule_bound_by_an_executor_is_refused_by_a_second():
    rule = dvac.DVAC(alpha=2.0)
    first = dvac.DVACExecutor(Policy(), rule, num_envs=2)
    with pytest.raises(ValueError, match=r"rule=DVAC\(alpha=2\.0.*give each executor its own rule"):
        dvac.DVACExecutor(Policy(), rule, num_envs=2)
    first.act(np.zeros((2, 1)))  # the first executor keeps its rule and its windows
    assert first.rule is rule and rule._counts.tolist() == [1, 1]
    # Rebinding by the owner itself is no second binding.
    assert rule.bind(2, owner=first) is rule


def test_one_config_gives_each_executor_its_own_rule():
    config = dvac.DVACConfig(alpha=1.0)
    a, b = (dvac.DVACExecutor(Policy(), config, num_envs=2) for _ in range(2))
    assert a.rule is not b.rule
    a.act(np.zeros((2, 1)))
    assert a.rule._counts.tolist() == [1, 1] and b.rule._counts.tolist() == [0, 0]


def test_a_bound_rule_still_pickles_and_copies():
    rule = dvac.DVAC(alpha=2.0)
    executor = dvac.DVACExecutor(Policy(), rule, num_envs=2)
    executor.act(np.zeros((2, 1)))
    restored = pickle.loads(pickle.dumps(rule))
    assert restored._counts.tolist() == [1, 1]
    twin = copy.deepcopy(executor)  # the copy's rule is its own, not the original's
    assert twin.rule is not rule
    for _ in range(4):  # the first chunk runs all H = 4 actions; the 4th act queries again
        twin.act(np.zeros((2, 1)))
    assert twin.rule._counts.tolist() == [2, 2] and rule._counts.tolist() == [1, 1]


# -- counts, alpha and tau -------------------------------------------------------------------------------


@pytest.mark.parametrize("counts", [[4, 1], [1.5, 2.0], [1.0, 2.0], [True, True], [0, 1]])
def test_adaptive_threshold_refuses_counts_that_are_not_integers_in_one_to_m(counts):
    window = np.random.default_rng(0).random((2, 3, 4))
    with pytest.raises(ValueError, match=r"counts must have shape \(2,\) with integer entries in \[1, m=3\]"):
        adaptive_threshold(window, counts, 2.0)
    with pytest.raises(ValueError, match="counts"):
        adaptive_threshold(window, np.asarray(counts), 2.0)


@pytest.mark.parametrize("alpha", [np.nan, np.inf, -1.0, True])
def test_adaptive_threshold_refuses_a_bad_alpha(alpha):
    with pytest.raises(ValueError, match=f"alpha.*alpha={alpha!r}"):
        adaptive_threshold(np.ones((2, 3, 4)), [1, 3], alpha)


def test_adaptive_threshold_refuses_a_non_finite_value_in_a_valid_slot_only():
    window = np.ones((2, 3, 4))
    window[1, 2, 0] = np.nan  # row 1, slot 2: ignored with counts 2, used with counts 3
    assert adaptive_threshold(window, [3, 2], 2.0).tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match=r"window_values must be finite.*rows \[1\]"):
        adaptive_threshold(window, [3, 3], 2.0)


@pytest.mark.parametrize("tau", [np.nan, np.inf, True, np.array([np.nan, 1.0]), [1.0, np.inf]])
def test_execution_length_refuses_a_tau_that_is_not_a_finite_number(tau):
    # NaN > V is False everywhere: a NaN tau used to mean "run n_max" in silence.
    with pytest.raises(ValueError, match="tau must be finite"):
        dvac.execution_length(np.ones((2, 4)), tau, n_min=1, n_max=4)


@pytest.mark.parametrize("kwargs", [{"alpha": np.nan}, {"tau": np.nan}, {"alpha": np.inf}, {"tau": np.inf}])
def test_dvac_refuses_nan_alpha_and_tau(kwargs):
    (name, value), = kwargs.items()
    with pytest.raises(ValueError, match=f"{name}={value!r}"):
        dvac.DVAC(**kwargs)


# -- n_min > H --------------------------------------------------------------------------------------------


def test_n_min_beyond_the_chunk_is_refused_like_n_max():
    with pytest.raises(ValueError, match=r"n_min must be <= the chunk size H=4, got n_min=6"):
        dvac.DVAC(n_min=6).decide(np.ones((2, 4)))
    with pytest.raises(ValueError, match=r"n_min must be <= the chunk size H=4, got n_min=6"):
        dvac.execution_length(np.ones((2, 4)), 0.5, n_min=6, n_max=6)
    with pytest.raises(ValueError, match=r"n_min must be <= the chunk size H=4, got n_min=5"):
        dvac.DVACExecutor(Policy(), dvac.DVAC(n_min=5)).act(np.zeros((1, 1)))
    assert dvac.DVAC(n_min=4).decide(np.tile(np.arange(4.0), (2, 1))).tolist() == [4, 4]  # n_min = H is fine


# -- NFE ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("nfe", [-1, 2.5, True, None])
def test_executors_refuse_an_nfe_that_is_not_a_count(nfe):
    for executor in (dvac.DVACExecutor(Policy(nfe), num_envs=2), dvac.FixedHorizon(Policy(nfe), 2, num_envs=2)):
        with pytest.raises(ValueError, match=f"nfe as an integer >= 0.*got nfe={nfe!r}"):
            executor.act(np.zeros((2, 1)))
        # refused before anything was counted or queued
        assert executor.nfe.tolist() == [0, 0] and executor.queries.tolist() == [0, 0]
        assert executor.calls_policy.all()


def test_executors_count_an_nfe_of_zero_and_numpy_integers():
    executor = dvac.FixedHorizon(Policy(np.int64(3)), 2, num_envs=2)
    executor.act(np.zeros((2, 1)))
    assert executor.nfe.tolist() == [3, 3]
    executor = dvac.FixedHorizon(Policy(0), 2, num_envs=1)
    executor.act(np.zeros((1, 1)))
    assert executor.nfe.tolist() == [0]


# -- bool and complex arrays -----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [bool, np.complex128])
def test_bool_and_complex_variances_are_refused(dtype):
    name = np.dtype(dtype).name
    v = np.ones((2, 4), dtype=dtype)
    with pytest.raises(ValueError, match=f"variance must have a real .*variance.dtype={name}"):
        dvac.execution_length(v, 0.5, n_min=1, n_max=4)
    with pytest.raises(ValueError, match=f"variance.dtype={name}"):
        dvac.DVAC().decide(v)
    with pytest.raises(ValueError, match=f"window_values.dtype={name}"):
        adaptive_threshold(np.ones((2, 3, 4), dtype=dtype), [1, 2], 2.0)
    with pytest.raises(ValueError, match=f"estimates.dtype={name}"):
        dvac.tail_variance(np.ones((2, 3, 4, 2), dtype=dtype), 2)
    with pytest.raises(ValueError, match=f"noise.dtype={name}"):
        dvac.sample(lambda x, t: x, np.ones((2, 4, 2), dtype=dtype), 3, tail=2)
    # a full rule (whole-batch steady path) refuses them too
    rule, _ = full_rule(num_envs=2)
    with pytest.raises(ValueError, match=f"variance.dtype={name}"):
        rule.decide(v)


def test_complex_weights_are_refused_and_a_bool_mask_is_a_weight_of_0_or_1():
    est = np.random.default_rng(0).random((2, 3, 4, 2))
    with pytest.raises(ValueError, match="weights.dtype=complex128"):
        dvac.tail_variance(est, 3, weights=np.array([1.0, 1.0j]))
    np.testing.assert_array_equal(dvac.tail_variance(est, 3, weights=np.array([True, False])),
                                  dvac.tail_variance(est, 3, weights=np.array([1.0, 0.0])))


def test_bool_torch_variance_is_refused():
    torch = pytest.importorskip("torch")
    with pytest.raises(ValueError, match="variance.dtype=bool"):
        dvac.DVAC().decide(torch.ones((2, 4), dtype=torch.bool))
    with pytest.raises(ValueError, match="variance.dtype=torch.bool"):
        dvac.execution_length(torch.ones((2, 4), dtype=torch.bool), 0.5, n_min=1, n_max=4)


# -- an empty batch ----------------------------------------------------------------------------------------


def test_an_empty_batch_decides_nothing_and_binds_nothing():
    rule = dvac.DVAC(alpha=2.0)
    n_exec = rule.decide(np.zeros((0, 4)))
    assert n_exec.shape == (0,) and n_exec.dtype == np.int64
    assert rule.num_envs is None and rule._host is None  # no batch size learnt from no rows
    assert rule.decide(np.ones((3, 4))).shape == (3,) and rule.num_envs == 3
    detailed = rule.decide_detailed(np.zeros((0, 4)), env_ids=[])
    assert detailed.n_exec.shape == detailed.tau.shape == detailed.v_total.shape == (0,)
    assert detailed.tau.dtype == detailed.v_total.dtype == np.float64
    assert rule._counts.tolist() == [1, 1, 1]
    with pytest.raises(ValueError, match=r"variance has 0 rows but env_ids names 1"):
        rule.decide(np.zeros((0, 4)), env_ids=[1])
    with pytest.raises(ValueError, match="H=5 but earlier chunks had H=4"):
        rule.decide(np.zeros((0, 5)))


def test_an_empty_batch_on_a_full_rule_leaves_its_steady_state_alone():
    rule, history = full_rule()
    twin, _ = full_rule()
    before = (rule._window, rule._counts.copy(), rule._next.copy(), rule._steady_slot)
    assert rule.decide(np.zeros((0, 4))).shape == (0,)
    assert rule.decide(np.zeros((0, 4), dtype=np.float32), env_ids=np.array([], dtype=np.int64)).shape == (0,)
    np.testing.assert_array_equal(rule._window, before[0])
    assert rule._counts.tolist() == before[1].tolist() and rule._next.tolist() == before[2].tolist()
    assert rule._full and rule._steady_slot == before[3]
    v = np.random.default_rng(9).lognormal(size=(3, 4))
    np.testing.assert_array_equal(rule.decide(v), twin.decide(v))
    np.testing.assert_array_equal(rule._window, twin._window)


@pytest.mark.parametrize("nfe", [-1, 2.5, True, None])
def test_a_chunk_output_refuses_a_cost_that_is_no_count(nfe):
    with pytest.raises(ValueError, match=r"nfe must be an integer >= 0 .* got nfe="):
        dvac.ChunkOutput(actions=np.zeros((1, 4, 2)), nfe=nfe)
