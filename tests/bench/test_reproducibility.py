"""Bitwise reproducibility at the default model size (1.03M parameters).

A forward pass's float32 rounding depends on its batch size: the same rows at B = 1..5 and at B = 8
differ by up to ~5e-7. Evaluation therefore runs every policy call on blocks of exactly 8 rows
(``FlowChunkPolicy(batch_block=8)``), so an episode's numbers depend neither on which environments
replanned with it, nor on ``--num-envs``, nor on a resume. What stays out of these comparisons: the two
wall-clock fields of a record (``inference_time_s``, ``sim_time_s``). The command-line checks (the same
command twice; kill -9 and resume) are in test_resume.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dvac.bench.evaluate import WorkUnit, run_unit
from dvac.records import read_jsonl
from dvac.rundir import UnitKey, episodes_path

pytest.importorskip("metaworld")
torch = pytest.importorskip("torch")

from bench.policies import lines_by_seed, make_checkpoint  # noqa: E402 - needs torch

METHODS = ("fixed-3", "dvac-tau0.0005")  # a fixed horizon, and a rule whose chunk lengths vary per call


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """Untrained, default-size policy with random weights: actions and variances depend on every input."""
    path = make_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy", seed=0, tasks=["reach-v3"])
    from dvac.bench.policy import load_checkpoint

    assert 1.0e6 < load_checkpoint(path).num_parameters() < 1.1e6
    return path


def test_policy_rows_do_not_depend_on_the_batch(checkpoint):
    from dvac.bench.policy import FlowChunkPolicy, load_checkpoint

    torch.set_num_threads(1)
    policy = FlowChunkPolicy(load_checkpoint(checkpoint), num_steps=10, tail=5, batch_block=8)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(11, 39)).astype(np.float32)
    noise = rng.normal(size=(11, 16, 4)).astype(np.float32)
    block = policy.predict_chunk({"observation": obs[:8], "noise": noise[:8]})
    assert block.variance.min() > 0  # a real signal, not the zero velocity of an untrained output layer
    for rows in ([0], [0, 1, 2], [5, 6, 7], [7, 3], list(range(5))):  # any subset, in any order
        out = policy.predict_chunk({"observation": obs[rows], "noise": noise[rows]})
        np.testing.assert_array_equal(out.actions, block.actions[rows])
        np.testing.assert_array_equal(out.variance, block.variance[rows])
    both = policy.predict_chunk({"observation": obs, "noise": noise})  # 11 rows: two blocks
    np.testing.assert_array_equal(both.actions[:8], block.actions)
    tail = policy.predict_chunk({"observation": obs[8:], "noise": noise[8:]})
    np.testing.assert_array_equal(both.variance[8:], tail.variance)


def test_episodes_do_not_depend_on_num_envs(checkpoint, tmp_path):
    seeds = tuple(1_000_000 + i for i in range(3))
    files = {}
    for num_envs in (1, 3):
        unit = WorkUnit(run_dir=str(tmp_path / f"b{num_envs}"), checkpoint=str(checkpoint), task="reach-v3",
                        condition="clean", method=METHODS[1], seeds=seeds, env={"max_episode_steps": 24},
                        eval={"num_envs": num_envs, "num_steps": 10, "tail": 5})
        run_unit(unit)
        files[num_envs] = episodes_path(unit.run_dir, UnitKey("reach-v3", "clean", METHODS[1]))
    one, three = lines_by_seed(files[1]), lines_by_seed(files[3])
    assert one == three  # traces (every V(k), tau) and outcomes bitwise, whoever shared the batch
    assert len({n for r in read_jsonl(files[1]) for n in r["exec_lengths"]}) > 1  # the rule varied N_exec


def test_a_resume_in_other_batches_is_bitwise_the_uninterrupted_run(checkpoint, tmp_path):
    """Episodes finish out of order, so a resumed unit runs its missing seeds in batches of its own."""
    seeds = tuple(1_000_000 + i for i in range(5))

    def unit(run_dir: Path, todo: tuple[int, ...]) -> WorkUnit:
        return WorkUnit(run_dir=str(run_dir), checkpoint=str(checkpoint), task="reach-v3", condition="clean",
                        method=METHODS[1], seeds=todo, env={"max_episode_steps": 20},
                        eval={"num_envs": 3, "num_steps": 10, "tail": 5})

    run_unit(unit(tmp_path / "reference", seeds))
    run_unit(unit(tmp_path / "resumed", seeds[1::3]))  # what an interrupted run had finished: 2 seeds
    assert run_unit(unit(tmp_path / "resumed", seeds)).episodes_done == 3
    path = lambda root: episodes_path(root, UnitKey("reach-v3", "clean", METHODS[1]))  # noqa: E731
    assert lines_by_seed(path(tmp_path / "resumed")) == lines_by_seed(path(tmp_path / "reference"))
