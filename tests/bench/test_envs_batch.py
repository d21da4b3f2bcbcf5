"""SeededEnvBatch (dvac.bench.envs.batch): slots refilled from a seed list, stepped and timed."""

from __future__ import annotations

import numpy as np
import pytest

from bench.env_episodes import run_episode
from dvac.bench.envs import (
    CONDITIONS,
    EVAL_SEED_BASE,
    EnvConfig,
    SeededEnvBatch,
    expert_policy,
    make_env,
)


def _single_env_episode(config, seed, expert):
    """The reference: one env stepped by hand; (observations incl. the first, summary)."""
    env = make_env(config, seed=seed)
    observations, infos, _ = run_episode(env, expert, seed=seed)
    env.close()
    return observations, infos[-1]["episode_summary"]


@pytest.mark.parametrize("condition", CONDITIONS)
def test_seeded_env_batch_refills_slots_and_matches_single_env_stepping(condition):
    """3 slots run 7 seeded episodes of different lengths, each slot refilled from the queue as
    soon as its episode ends; every episode is the one a single env stepped by hand gives."""
    config = EnvConfig("reach", condition=condition, max_episode_steps=60)
    expert = expert_policy("reach")
    queue = [EVAL_SEED_BASE + i for i in range(7)]
    batch = SeededEnvBatch(config, num_slots=3)
    assert batch.num_slots == 3 and (batch.observation_dim, batch.action_dim) == (39, 4)
    assert batch.seeds == (None, None, None) and not batch.running.any()
    obs = np.zeros((3, 39))
    trajectories: dict[int, list[np.ndarray]] = {}
    started: list[tuple[int, int]] = []  # (slot, seed) in the order episodes started
    finished: dict[int, tuple] = {}  # seed -> (summary, sim_time_s)

    def start(slot):
        seed = queue.pop(0)
        obs[slot] = batch.reset_slot(slot, seed)
        trajectories[seed] = [obs[slot].copy()]
        started.append((slot, seed))

    for slot in range(3):
        start(slot)
    assert batch.seeds == tuple(EVAL_SEED_BASE + i for i in range(3)) and batch.running.all()
    while (active := np.flatnonzero(batch.running)).size:
        seeds = batch.seeds
        result = batch.step(expert(obs[active]), active)
        assert result.obs.shape == (len(active), 39) and result.done.shape == (len(active),)
        assert len(result.summaries) == len(active) and result.sim_time_s.shape == (len(active),)
        assert np.all(result.sim_time_s > 0)
        obs[active] = result.obs
        for j, slot in enumerate(active):
            trajectories[seeds[slot]].append(result.obs[j].copy())
            assert (result.summaries[j] is not None) == result.done[j]
            if result.done[j]:
                assert batch.seeds[slot] is None and not batch.running[slot]
                finished[seeds[slot]] = (result.summaries[j], float(result.sim_time_s[j]))
                if queue:
                    start(int(slot))
    batch.close()

    assert sorted(finished) == [EVAL_SEED_BASE + i for i in range(7)]
    assert [seed for _, seed in started] == sorted(finished)  # the queue's order
    assert any(slot != i % 3 for i, (slot, _) in enumerate(started))  # refills followed the ends
    lengths = set()
    for seed, (summary, sim_time_s) in finished.items():
        reference, reference_summary = _single_env_episode(config, seed, expert)
        np.testing.assert_array_equal(np.array(trajectories[seed]), reference)
        assert summary.seed == seed and summary.length == reference_summary.length
        assert summary.success == reference_summary.success
        assert summary.perturbation == reference_summary.perturbation
        np.testing.assert_array_equal(summary.operating, reference_summary.operating)
        assert 0 < sim_time_s < 60
        lengths.add(summary.length)
    assert len(lengths) > 1  # the episodes did end at different steps


def test_seeded_env_batch_steps_only_the_listed_slots_and_times_each_episode(monkeypatch):
    import types

    import dvac.bench.envs.batch as batch_module

    clock = iter(range(10**6))  # a fake perf_counter: every env.step takes exactly 1 "second"
    monkeypatch.setattr(batch_module, "time", types.SimpleNamespace(perf_counter=lambda: next(clock)))
    config = EnvConfig("reach", max_episode_steps=5)
    zeros = np.zeros((2, 4))
    with SeededEnvBatch(config, num_slots=3) as batch:
        first = [batch.reset_slot(slot, seed) for slot, seed in enumerate((4, 5, 6))]
        result = batch.step(zeros, [2, 0])  # rows follow the order of the slots given
        reference = make_env(config, seed=6)
        reference.reset(seed=6)
        np.testing.assert_array_equal(result.obs[0], reference.step(zeros[0])[0])
        assert not result.done.any() and result.summaries == (None, None)
        np.testing.assert_array_equal(result.sim_time_s, [1, 1])
        for steps in (2, 3, 4):
            np.testing.assert_array_equal(batch.step(zeros, [2, 0]).sim_time_s, [steps, steps])
        result = batch.step(zeros, [2, 0])
        assert result.done.all() and [s.length for s in result.summaries] == [5, 5]
        assert [s.seed for s in result.summaries] == [6, 4]
        np.testing.assert_array_equal(result.sim_time_s, [5, 5])  # the episode's total
        assert batch.seeds == (None, 5, None)
        np.testing.assert_array_equal(batch.running, [False, True, False])
        with pytest.raises(RuntimeError, match=r"slots \[0\] have no running episode"):
            batch.step(zeros, [1, 0])
        # A reset restarts slot 0 from the seed's layout, with its own clock at zero again.
        np.testing.assert_array_equal(batch.reset_slot(0, 4), first[0])
        result = batch.step(zeros, np.array([0, 1]))
        np.testing.assert_array_equal(result.sim_time_s, [1, 1])  # slot 1 had not moved yet
        reference.reset(seed=5)
        np.testing.assert_array_equal(result.obs[1], reference.step(zeros[1])[0])


def test_seeded_env_batch_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_slots must be an integer >= 1, got num_slots=0"):
        SeededEnvBatch(EnvConfig("reach"), num_slots=0)
    with pytest.raises(ValueError, match="num_slots must be an integer, got num_slots=True"):
        SeededEnvBatch(EnvConfig("reach"), num_slots=True)
    batch = SeededEnvBatch(EnvConfig("reach", max_episode_steps=10), num_slots=2)
    with pytest.raises(ValueError, match="slot must be an integer <= 1, got slot=2"):
        batch.reset_slot(2, 0)
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got seed=-1"):
        batch.reset_slot(0, -1)
    batch.reset_slot(0, 0)
    batch.reset_slot(1, 1)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 4\)"):
        batch.step(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="env_ids must not repeat"):
        batch.step(np.zeros((2, 4)), [1, 1])
    with pytest.raises(ValueError, match=r"env_ids must lie in \[0, 2\)"):
        batch.step(np.zeros((1, 4)), [2])
    assert batch.step(np.zeros((2, 4))).obs.shape == (2, 39)  # slots=None: all of them
    batch.close()
