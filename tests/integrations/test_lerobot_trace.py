"""``dvac.integrations.lerobot_trace``: decisions logged without success, joined to lerobot-eval's eval_info.json.

NumPy only (no LeRobot): an executor stands in for the plugin policy's and ``eval_policy``'s batching is
replayed by hand (rollouts of B environments, the last one's surplus discarded). The end-to-end run
through ``lerobot-eval`` is in ``test_lerobot_plugin.py``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import dvac
from dvac.integrations.lerobot_trace import DECISIONS_FILE, DecisionLog, import_lerobot_eval

pytest.importorskip("tyro")  # the CLI half
from dvac.bench.analysis import load_run  # noqa: E402
from dvac.cli import main  # noqa: E402

B, STEPS, H = 2, 10, 8
RULE = dvac.DVACConfig(alpha=0.5, tail=2)


class Scripted:
    """Chunks whose variance depends on (environment, step), so N_exec varies."""

    chunk_size, action_dim, nfe = H, 1, 4

    def predict_chunk(self, obs):
        env, step = obs[:, 0], obs[:, 1]
        k = np.arange(H)
        variance = (1 + env[:, None]) * 1e-3 * (1 + k[None]) * (1.5 + np.sin(0.9 * step[:, None] + k[None]))
        return dvac.ChunkOutput(actions=np.zeros((len(env), H, 1)), variance=variance, nfe=self.nfe)


def record_run(directory, rollouts: int, *, end_last: bool = True) -> list[list[int]]:
    """What the plugin policy does under eval_policy: reset (ending the previous rollout), STEPS steps each."""
    log = DecisionLog(directory, policy_type="dvac_smolvla", rule=RULE, config={"chunk_size": H})
    executor = log.attach(dvac.DVACExecutor(Scripted(), RULE, num_envs=B))
    calls = []
    for _ in range(rollouts):
        log.end_rollout()
        executor.reset()
        for t in range(STEPS):
            executor.act(np.array([[e, t] for e in range(B)], dtype=float))
        calls.append(executor.policy_calls.tolist())
    if end_last:
        log.end_rollout()  # what the process's exit does for the last rollout
    return calls


def eval_info(path, successes) -> str:
    """lerobot-eval's eval_info.json (one task): per-task metrics lists, no seeds."""
    metrics = {"sum_rewards": [0.0] * len(successes), "max_rewards": [0.0] * len(successes), "successes": successes}
    path.write_text(json.dumps({"per_task": [{"task_group": "dvac_tiny", "task_id": 0, "metrics": metrics}],
                                "overall": {"n_episodes": len(successes)}}))
    return str(path)


def test_import_lerobot_joins_lerobots_successes_in_its_episode_order_and_analyze_and_calibrate_read_it(
        tmp_path, capsys):
    calls = record_run(tmp_path / "decisions", rollouts=2)
    info = eval_info(tmp_path / "eval_info.json", [True, False, True])  # 3 episodes: the 4th env's is surplus
    assert main(["import-lerobot", str(tmp_path / "decisions"), info]) == 0
    run = load_run(tmp_path / "decisions" / "trace")
    (unit,) = run.units
    assert (unit.task, unit.condition, unit.method) == ("dvac_tiny-0", "lerobot-eval", "dvac_smolvla")
    episodes = sorted(run.episodes[unit], key=lambda e: e.seed)
    assert [e.success for e in episodes] == [True, False, True]
    assert [e.policy_calls for e in episodes] == [*calls[0], calls[1][0]]  # episode i = rollout i // B, env i % B
    assert all(e.steps == STEPS and e.nfe == Scripted.nfe * e.policy_calls for e in episodes)
    assert all(sum(e.exec_lengths) == STEPS and len(set(e.exec_lengths)) > 1 for e in episodes)  # N_exec varied
    assert main(["analyze", str(tmp_path / "decisions" / "trace")]) == 0
    consistency = json.loads((tmp_path / "decisions" / "trace" / "analysis.json").read_text())["online_consistency"]
    assert consistency[0]["matching_calls"] == consistency[0]["calls"] == sum(e.policy_calls for e in episodes)
    assert main(["calibrate", str(tmp_path / "decisions" / "trace"), "--target-exec-len", "3"]) == 0
    capsys.readouterr()
    assert main(["import-lerobot", str(tmp_path / "decisions"), info]) == 2  # imported once only
    assert "already holds episodes" in capsys.readouterr().err


def test_import_lerobot_refuses_another_runs_results_an_unfinished_run_and_non_boolean_successes(tmp_path):
    record_run(tmp_path / "d", rollouts=2)
    with pytest.raises(ValueError, match=r"holds \[5\] episode\(s\) per task, which batches of B=2 environments "
                                         r"run in 3 rollout\(s\), but .* holds 2: these are not the same run"):
        import_lerobot_eval(tmp_path / "d", eval_info(tmp_path / "five.json", [True] * 5))
    with pytest.raises(ValueError, match=r"episode 1 has success='no', expected true or false"):
        import_lerobot_eval(tmp_path / "d", eval_info(tmp_path / "str.json", [True, "no", False, True]))
    with pytest.raises(ValueError, match="already holds the decisions of a run"):
        DecisionLog(tmp_path / "d", policy_type="dvac_smolvla", rule=RULE)

    record_run(tmp_path / "crashed", rollouts=2, end_last=False)
    with pytest.raises(ValueError, match=r"rollout 1 has decisions but no end \(the run did not end normally\)"):
        import_lerobot_eval(tmp_path / "crashed", eval_info(tmp_path / "four.json", [True] * 4))
    assert (tmp_path / "crashed" / DECISIONS_FILE).exists()
    with pytest.raises(ValueError, match="holds no lerobot_trace.json"):
        import_lerobot_eval(tmp_path, eval_info(tmp_path / "x.json", [True]))
