"""Decision features (dvac.execution.features): hand-computed values, the tracker's window and state."""

from __future__ import annotations

import numpy as np
import pytest

from dvac.execution.features import (
    FEATURE_NAMES,
    FeatureConfig,
    FeatureTracker,
    decision_features,
    window_stats,
)

CONFIG = FeatureConfig(alpha=2.0, window=2, position_dims=1, gripper_dim=-1)  # actions: (x, gripper)


def _two_rows() -> dict[str, np.ndarray]:
    actions = np.array([[[0.5, 1.0], [0.2, 1.0], [0.1, -1.0], [0.3, -1.0]],
                        [[0.1, 0.0], [0.1, 0.0], [0.1, 0.0], [0.1, 0.0]]])
    previous = np.zeros_like(actions)
    previous[0, :2] = [[0.5, 1.0], [0.2, -1.0]]
    return {"actions": actions, "variance": np.array([[0.1, 0.3, 0.2, 0.4], [0.2, 0.2, 0.2, 0.2]]),
            "window_mean": np.array([0.1, 0.2]), "window_std": np.array([0.05, 0.0]), "previous": previous,
            "previous_len": np.array([2, 0]), "step": np.array([7, 0]), "prev_n_exec": np.array([3, 0])}


def test_features_by_hand() -> None:
    f = decision_features(**_two_rows(), config=CONFIG)
    row0, row1 = (dict(zip(FEATURE_NAMES, r, strict=True)) for r in f)
    assert f.shape == (2, len(FEATURE_NAMES))
    # tau = 0.1 + 2 * 0.05 = 0.2: V(1) = 0.3 is the first above it; V(2) = 0.2 is not (strictly above).
    assert row0 == pytest.approx({
        "v_max": 0.4, "v_argmax": 3, "v_first_cross": 1, "v_total": 1.0, "v_max_z": (0.4 - 0.1) / 0.05,
        "v_mean_z": (0.25 - 0.1) / 0.05, "v_head4": 0.25, "v_tail8": 0.25,
        "speed_first_slow": 2,  # |x| = 0.5, 0.2, 0.1, 0.3: the strict local minimum at k = 2
        "speed_mean": 0.275, "gripper_flip": 2,
        "plan_disagreement": (0.0 + 2.0) / 2,  # k=0 identical; k=1 gripper +1 vs -1
        "has_previous_plan": 1, "step": 7, "prev_n_exec": 3})
    # Constant plan, no previous plan, a window of identical values: nothing crosses, nothing flips
    # (a gripper command of 0 keeps its sign), no slow point; H = 4 says "none".
    assert row1 == pytest.approx({
        "v_max": 0.2, "v_argmax": 0, "v_first_cross": 4, "v_total": 0.8, "v_max_z": 0.0, "v_mean_z": 0.0,
        "v_head4": 0.2, "v_tail8": 0.2, "speed_first_slow": 4, "speed_mean": 0.1, "gripper_flip": 4,
        "plan_disagreement": 0.0, "has_previous_plan": 0, "step": 0, "prev_n_exec": 0})


def test_bad_shapes_name_the_parameter() -> None:
    rows = _two_rows()
    with pytest.raises(ValueError, match="variance"):
        decision_features(**{**rows, "variance": rows["variance"][:, :3]}, config=CONFIG)
    with pytest.raises(ValueError, match="previous_len"):
        decision_features(**{**rows, "previous_len": np.array([5, 0])}, config=CONFIG)
    with pytest.raises(ValueError, match="step"):
        decision_features(**{**rows, "step": np.array([1, 2, 3])}, config=CONFIG)
    with pytest.raises(ValueError, match="window"):
        FeatureConfig(window=0)


def test_window_stats_empty_window_uses_the_current_chunk() -> None:
    assert window_stats([], np.array([1.0, 3.0])) == pytest.approx((2.0, 1.0))
    assert window_stats([np.array([0.0, 2.0]), np.array([4.0])], np.array([9.0])) == pytest.approx(
        (2.0, np.std([0.0, 2.0, 4.0])))


def test_tracker_window_previous_n_and_reset() -> None:
    tracker = FeatureTracker(2, CONFIG)
    a = np.zeros((1, 4, 2))
    v1, v2 = np.array([[1.0, 1.0, 1.0, 1.0]]), np.array([[1.0, 1.0, 1.0, 5.0]])
    col = {n: i for i, n in enumerate(FEATURE_NAMES)}
    f1 = tracker.features(a, v1, np.array([1]), [np.zeros((0, 2))], np.array([0]))
    assert f1[0, col["v_max_z"]] == 0.0 and f1[0, col["prev_n_exec"]] == 0  # own values: mu 1, sigma 0
    tracker.commit(np.array([1]), np.array([3]))
    f2 = tracker.features(a, v2, np.array([1]), [np.ones((2, 2))], np.array([3]))
    # The window is v1 (mu 1, sigma 0, so tau 1): V(3) = 5 is the first crossing; the old plan's 2 actions differ
    # from the new zeros by sqrt(2) each.
    assert f2[0, col["v_first_cross"]] == 3 and f2[0, col["prev_n_exec"]] == 3
    assert f2[0, col["plan_disagreement"]] == pytest.approx(np.sqrt(2.0))
    tracker.commit(np.array([1]), np.array([2]))
    tracker.reset(np.array([1]))
    f3 = tracker.features(a, v2, np.array([1]), [np.zeros((0, 2))], np.array([0]))
    # After reset the window is the chunk's own values again: tau = 2 + 2 * sqrt(3) > 5, so no crossing (H = 4).
    assert f3[0, col["prev_n_exec"]] == 0 and f3[0, col["v_first_cross"]] == 4
