"""Oracle-labelled decisions and the signal map: arms by hand, the weighted AUC against scikit-learn, the
bootstrap over episodes, and one tiny labelling run end to end (run_unit -> load_decisions -> signal_map)."""

from __future__ import annotations

import numpy as np
import pytest

from dvac.bench.analysis.signal_map import DVAC_SCORE, signal_map, weighted_auc
from dvac.bench.decisions import LABEL_SEED_BASE, Decisions, arms, labelling_seeds, load_decisions
from dvac.bench.labelling import label_units, run_labelling
from dvac.execution.features import FEATURE_NAMES

NAN = np.nan


def _table(success_step, reward, features=None, seeds=None, tasks=None) -> Decisions:
    success_step, reward = np.asarray(success_step, float), np.asarray(reward, float)
    d = len(reward)
    feats = np.zeros((d, len(FEATURE_NAMES))) if features is None else np.asarray(features, float)
    return Decisions(task=np.asarray(tasks or ["t"] * d), condition=np.asarray(["clean"] * d),
                     train_seed=np.zeros(d, np.int64), seed=np.asarray(seeds or list(range(d)), np.int64),
                     step=np.zeros(d, np.int64), n_exec=np.full(d, 16), candidates=np.array([1, 2, 4, 8, 16]),
                     success_step=success_step, reward=reward, features=feats, feature_names=FEATURE_NAMES,
                     fingerprint_sha256="x")


def test_arms_by_hand() -> None:
    dec = _table(
        success_step=[[NAN] * 5, [NAN] * 5, [3, NAN, NAN, NAN, NAN], [NAN, NAN, NAN, 9, 5], [NAN] * 5],
        reward=[[1, 1, 1, 1, 1], [2.0, 1, 1, 1.6, 1], [0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [1.2, 1, 1, 1, 1]])
    a = arms(dec, short=4, long=8, reward_margin=0.5)
    # 0: all equal. 1: short best 2.0 vs long best 1.6: a gap of 0.4 <= 0.5, not "differs", but N changes it.
    # 2: only N=1 succeeds: short wins. 3: N=16 succeeds at step 5: long wins. 4: 1.2 vs 1.0, within the margin.
    assert a["changes"].tolist() == [False, True, True, True, True]
    assert a["differs"].tolist() == [False, False, True, True, False]
    assert a["short_better"].tolist() == [False, False, True, False, False]
    with pytest.raises(ValueError, match="long"):
        arms(dec, short=4, long=4)


def test_weighted_auc_matches_scikit_learn_and_repeated_rows() -> None:
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(0)
    x = rng.integers(0, 5, 40).astype(float)  # ties on purpose
    y = rng.random(40) < 0.4
    assert weighted_auc(x, y, np.ones((1, 40)))[0] == pytest.approx(roc_auc_score(y, x))
    w = rng.integers(0, 3, 40)
    repeated = np.repeat(np.arange(40), w)
    assert weighted_auc(x, y, w[None])[0] == pytest.approx(roc_auc_score(y[repeated], x[repeated]))
    assert np.isnan(weighted_auc(x, np.zeros(40, bool), np.ones((1, 40)))[0])  # no positive: no AUC


def test_signal_map_per_task_pooled_and_the_dvac_rule() -> None:
    # 8 episodes x 2 decisions; short wins exactly where v_max is high, and DVAC's cut (v_first_cross) is
    # short exactly there too; speed_mean carries nothing (constant).
    col = {n: i for i, n in enumerate(FEATURE_NAMES)}
    rows, succ, rew, seeds, tasks = [], [], [], [], []
    for e in range(8):
        for k in range(2):
            short_wins = (e + k) % 2 == 0
            f = np.zeros(len(FEATURE_NAMES))
            f[col["v_max"]] = 1.0 if short_wins else 0.1
            f[col["v_first_cross"]] = 2 if short_wins else 16
            rows.append(f)
            succ.append([3, NAN, NAN, NAN, NAN] if short_wins else [NAN, NAN, NAN, NAN, 4])
            rew.append([0.0] * 5)
            seeds.append(e)
            tasks.append("a" if e < 4 else "b")
    result = signal_map(_table(succ, rew, rows, seeds, tasks), resamples=200)
    pooled = result["pooled"]
    assert pooled["decisions"] == 16 and pooled["episodes"] == 8 and pooled["share_differs"] == 1.0
    assert pooled["share_short_wins"] == 0.5
    assert pooled["auc"]["v_max"] == {"auc": 1.0, "ci95": [1.0, 1.0]}
    assert pooled["auc"][DVAC_SCORE]["auc"] == 1.0
    assert pooled["auc"]["speed_mean"]["auc"] == 0.5
    assert [t["task"] for t in result["tasks"]] == ["a", "b"] and result["tasks"][0]["episodes"] == 4


def test_labelling_seeds_stay_in_the_training_range() -> None:
    assert labelling_seeds(3, 2) == [LABEL_SEED_BASE + 2, LABEL_SEED_BASE + 3, LABEL_SEED_BASE + 4]
    with pytest.raises(ValueError, match="evaluation seeds"):
        labelling_seeds(600_000)
    with pytest.raises(ValueError, match="oracle-label"):
        label_units("r", "c", ["reach-v3"], method="oracle-hindsight")


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    pytest.importorskip("torch")
    from bench.policies import LOOKAHEAD_POLICY, save_shaped_policy
    from dvac.bench.policy import PolicyConfig

    return save_shaped_policy(tmp_path_factory.mktemp("ckpt") / "policy", PolicyConfig(**LOOKAHEAD_POLICY))


def test_a_labelling_run_end_to_end(tmp_path, tiny_checkpoint) -> None:
    units = label_units(tmp_path, tiny_checkpoint, ["reach-v3"], episodes=2, method="oracle-label-h16",
                        env={"max_episode_steps": 24}, eval_config={"num_envs": 2, "num_steps": 3, "tail": 2})
    assert units[0].seeds == (LABEL_SEED_BASE, LABEL_SEED_BASE + 1)
    run_labelling(units)
    dec = load_decisions(tmp_path)
    assert len(dec) >= 2 and dec.features.shape == (len(dec), len(FEATURE_NAMES))
    assert set(dec.seed.tolist()) == {LABEL_SEED_BASE, LABEL_SEED_BASE + 1}
    assert dec.candidates.tolist() == [1, 2, 4, 8, 16] and len(dec.fingerprint_sha256) == 64
    assert np.all(np.isin(dec.n_exec, dec.candidates) | (dec.n_exec < 16))  # the last may be cut by the end
    result = signal_map(dec, resamples=20)
    assert result["pooled"]["decisions"] == len(dec)
    from dvac.bench.analysis import analyze

    written = analyze(tmp_path)  # `dvac analyze` on a labelling run carries the signal map
    assert written["signal_map"]["pooled"]["decisions"] == len(dec)
    assert written["signal_map"]["provenance"]["decisions_fingerprint_sha256"] == dec.fingerprint_sha256
