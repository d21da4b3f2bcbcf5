"""Expected-outcome labels (oracle-label-e<R>): read back as success rates and means, ordered as the expected
oracle orders candidates, one kind of label per table, and a gate fitted on them says so in its provenance."""

from __future__ import annotations

import numpy as np
import pytest

from dvac.bench.decisions import LABEL_SEED_BASE, Decisions, arms, load_decisions, outcome_score
from dvac.bench.gate_fit import fit_gate
from dvac.execution.features import FEATURE_NAMES
from dvac.execution.oracle import expected_candidate, expected_scores
from dvac.records import append_jsonl
from dvac.rundir import PlannedUnit, UnitKey, episodes_path, write_plan

CANDIDATES = [1, 2, 4, 8, 16]
COL = {n: i for i, n in enumerate(FEATURE_NAMES)}


def _write_unit(run_dir, task, method, replicates, entries):
    """One labelling unit on disk: ``entries`` is a list of episodes, each a list of (success_step, reward)
    outcomes per decision, (R, C) lists under replicates, (C,) lists realized."""
    key = UnitKey(task, "clean", method)
    seeds = [LABEL_SEED_BASE + i for i in range(len(entries))]
    strategy = {"kind": "oracle-label", "candidates": CANDIDATES, "features": list(FEATURE_NAMES)}
    names = ("lookahead_success_step", "lookahead_reward")
    if replicates is not None:
        strategy["replicates"] = replicates
        names = ("replicate_success_step", "replicate_reward")
    records = []
    for seed, episode in zip(seeds, entries, strict=True):
        trace = [{"step": 4 * i, "n_exec": 4, "features": features, names[0]: steps, names[1]: reward}
                 for i, (steps, reward, features) in enumerate(episode)]
        records.append({"seed": seed, "strategy": strategy, "trace": trace, "fingerprint": {"task": task, "s": seed}})
    append_jsonl(episodes_path(run_dir, key), records)
    return PlannedUnit(key, tuple(seeds))


def _zeros():
    return [0.0] * len(FEATURE_NAMES)


def test_expected_labels_read_back_as_rates_and_means_in_the_expected_oracles_order(tmp_path):
    # R = 2. Decision 0: N=1 succeeds in both replicates (steps 3, 5), N=16 in one (step 2): short wins on rate.
    # Decision 1: nothing succeeds; mean rewards 1.0 (short) vs 3.0 (N=16): long wins on reward.
    steps0 = [[3, None, None, None, 2], [5, None, None, None, None]]
    rew0 = [[0.0] * 5, [0.0] * 5]
    steps1 = [[None] * 5, [None] * 5]
    rew1 = [[1.0, 0.5, 0.5, 0.5, 2.0], [1.0, 0.5, 0.5, 0.5, 4.0]]
    unit = _write_unit(tmp_path, "a-v3", "oracle-label-e2", 2, [[(steps0, rew0, _zeros()), (steps1, rew1, _zeros())]])
    write_plan(tmp_path, kind="eval", preset="oracle-label", config={}, versions={}, units=[unit])
    dec = load_decisions(tmp_path)
    assert dec.replicates == 2 and len(dec) == 2
    assert dec.success_rate.tolist() == [[1.0, 0, 0, 0, 0.5], [0.0] * 5]
    assert dec.success_step[0, 0] == 4.0 and dec.success_step[0, 4] == 2.0 and np.isnan(dec.success_step[0, 1])
    assert dec.reward[1].tolist() == [1.0, 0.5, 0.5, 0.5, 3.0]
    a = arms(dec, short=4, long=8)
    assert a["differs"].tolist() == [True, True] and a["short_better"].tolist() == [True, False]
    # the scalar score picks the candidate the expected oracle picks
    for steps, rew in ((steps0, rew0), (steps1, rew1)):
        rate, mean_step, mean_reward = expected_scores(steps, rew)
        score = outcome_score(np.where(rate > 0, mean_step, np.nan), mean_reward, rate)
        assert np.argmax(score) == expected_candidate(CANDIDATES, steps, rew)
    assert dec.subset(np.array([True, False])).success_rate.tolist() == [[1.0, 0, 0, 0, 0.5]]


def test_the_scalar_score_orders_random_outcomes_as_the_expected_oracle():
    rng = np.random.default_rng(0)
    for _ in range(300):
        r = int(rng.integers(1, 6))
        steps = [[int(s) if rng.random() < 0.3 else None for s in rng.integers(0, 32, 5)] for _ in range(r)]
        reward = rng.integers(0, 4, (r, 5)).astype(float).tolist()  # ties on purpose
        rate, mean_step, mean_reward = expected_scores(steps, reward)
        score = outcome_score(np.where(rate > 0, mean_step, np.nan), mean_reward, rate)
        chosen = expected_candidate(CANDIDATES, steps, reward)
        assert score[chosen] == score.max()  # the oracle's pick scores best (ties broken further by it)


def test_realized_labels_are_unchanged_by_the_rates():
    steps = np.array([[3, np.nan, np.nan, np.nan, np.nan], [np.nan] * 5])
    reward = np.array([[0.0] * 5, [1.0, 1, 1, 1, 2.0]])
    plain = Decisions(task=np.array(["t", "t"]), condition=np.array(["clean"] * 2), train_seed=np.zeros(2, np.int64),
                      seed=np.arange(2), step=np.zeros(2, np.int64), n_exec=np.full(2, 16),
                      candidates=np.array(CANDIDATES), success_step=steps, reward=reward,
                      features=np.zeros((2, len(FEATURE_NAMES))), feature_names=FEATURE_NAMES, fingerprint_sha256="x")
    assert plain.replicates is None and plain.success_rate.tolist() == [[1.0, 0, 0, 0, 0], [0.0] * 5]
    assert outcome_score(steps, reward, plain.success_rate).tolist() == outcome_score(steps, reward).tolist()
    with pytest.raises(ValueError, match="replicates"):
        Decisions(**{**plain.__dict__, "replicates": 0})
    with pytest.raises(ValueError, match="success_rate"):
        Decisions(**{**plain.__dict__, "success_rate": np.zeros((2, 4))})


def test_one_table_holds_one_kind_of_label(tmp_path):
    realized = _write_unit(tmp_path, "a-v3", "oracle-label", None, [[([None] * 5, [0.0] * 5, _zeros())]])
    expected = _write_unit(tmp_path, "b-v3", "oracle-label-e2", 2,
                           [[([[None] * 5] * 2, [[0.0] * 5] * 2, _zeros())]])
    write_plan(tmp_path, kind="eval", preset="oracle-label", config={}, versions={}, units=[realized, expected])
    with pytest.raises(ValueError, match="replicates=2.*one kind of label"):
        load_decisions(tmp_path)


def test_a_gate_fitted_on_expected_labels_says_so(tmp_path):
    rng = np.random.default_rng(1)
    episodes = []
    for _ in range(10):
        episode = []
        for _ in range(6):
            f = rng.normal(size=len(FEATURE_NAMES))
            short = bool(f[COL["v_max"]] > 0)
            steps = [[3, None, None, None, None] if short else [None] * 4 + [5]] * 2
            episode.append((steps, [[0.0] * 5] * 2, f.tolist()))
        episodes.append(episode)
    unit = _write_unit(tmp_path, "a-v3", "oracle-label-e2", 2, episodes)
    write_plan(tmp_path, kind="eval", preset="oracle-label", config={}, versions={}, units=[unit])
    model = fit_gate(load_decisions(tmp_path))
    assert "expected over 2" in model.provenance["label"]["outcomes"]
    assert model.coef[list(model.feature_names).index("v_max")] > 0


def test_an_expected_labelling_run_end_to_end(tmp_path_factory):
    """run_unit on MetaWorld with oracle-label-h16-e2 -> load_decisions: rates of the recorded replicates."""
    pytest.importorskip("torch")
    from bench.policies import LOOKAHEAD_POLICY, save_shaped_policy
    from dvac.bench.labelling import label_units, run_labelling
    from dvac.bench.policy import PolicyConfig

    checkpoint = save_shaped_policy(tmp_path_factory.mktemp("ckpt") / "policy", PolicyConfig(**LOOKAHEAD_POLICY))
    run_dir = tmp_path_factory.mktemp("label")
    units = label_units(run_dir, checkpoint, ["reach-v3"], episodes=1, method="oracle-label-h16-e2",
                        env={"max_episode_steps": 12}, eval_config={"num_envs": 1, "num_steps": 3, "tail": 2})
    run_labelling(units)
    dec = load_decisions(run_dir)
    assert dec.replicates == 2 and len(dec) >= 1 and dec.features.shape == (len(dec), len(FEATURE_NAMES))
    assert set(np.unique(dec.success_rate)) <= {0.0, 0.5, 1.0}
    assert np.array_equal(np.isfinite(dec.success_step), dec.success_rate > 0)


def test_labels_of_the_mean_criterion_read_the_mean_reward_and_do_not_mix(tmp_path):
    key = UnitKey("a-v3", "clean", "oracle-label-rmean")
    strategy = {"kind": "oracle-label", "candidates": CANDIDATES, "features": list(FEATURE_NAMES), "criterion": "mean"}
    entry = {"step": 0, "n_exec": 1, "features": _zeros(), "lookahead_success_step": [None] * 5,
             "lookahead_reward": [10.0, 10, 10, 10, 12], "lookahead_mean_reward": [9.0, 8, 7, 5, 2]}
    append_jsonl(episodes_path(tmp_path, key), [{"seed": LABEL_SEED_BASE, "strategy": strategy, "trace": [entry],
                                                "fingerprint": {}}])
    units = [PlannedUnit(key, (LABEL_SEED_BASE,))]
    write_plan(tmp_path, kind="eval", preset="oracle-label", config={}, versions={}, units=units)
    dec = load_decisions(tmp_path)
    assert dec.criterion == "mean" and dec.reward.tolist() == [[9.0, 8, 7, 5, 2]]
    assert arms(dec)["short_better"].tolist() == [True]  # by the final reward the long arm would win
    units.append(_write_unit(tmp_path, "b-v3", "oracle-label", None, [[([None] * 5, [0.0] * 5, _zeros())]]))
    write_plan(tmp_path, kind="eval", preset="oracle-label", config={}, versions={}, units=units)
    with pytest.raises(ValueError, match="criterion='final'.*criterion='mean'"):
        load_decisions(tmp_path)
