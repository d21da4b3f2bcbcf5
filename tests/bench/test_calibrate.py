"""dvac calibrate: the setting whose replayed mean N_exec meets a target, on traces with a known answer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import dvac
from bench.synthetic import write_synthetic_run
from dvac.bench.analysis import load_run, replay
from dvac.bench.analysis.calibrate import calibrate, format_curve
from dvac.cli import main
from dvac.recording import TraceRecorder

H, C, STEPS = 16, 1e-3, 96
SPREAD = math.sqrt((H * H - 1) / 12)  # population std of 0, 1, ..., H-1


class RampPolicy:
    """Every chunk has V(k) = C * k: the answers are known in closed form (see the tests)."""

    chunk_size, action_dim = H, 1

    def predict_chunk(self, obs):
        b = obs.shape[0]
        variance = np.tile(C * np.arange(H, dtype=np.float64), (b, 1))
        return dvac.ChunkOutput(actions=np.zeros((b, H, 1)), variance=variance, nfe=10)


@pytest.fixture(scope="module")
def ramp_trace(tmp_path_factory):
    """Recorded with the TraceRecorder from a scripted policy: 4 episodes of 96 steps, fixed-1 execution."""
    trace_dir = tmp_path_factory.mktemp("ramp")
    recorder = TraceRecorder(trace_dir, task="ramp", method="fixed-1")
    executor = recorder.attach(dvac.FixedHorizon(RampPolicy(), 1, num_envs=4))
    for _ in range(STEPS):
        executor.act(np.zeros((4, 1)))
    recorder.end_episodes(success=[True] * 4)
    return trace_dir


@pytest.mark.parametrize("target", [1, 5, 12, 16])
def test_fixed_tau_hits_a_known_exec_length_exactly(ramp_trace, target):
    """N_exec = first k with C k > tau: any tau in [(K-1) C, K C) executes exactly K (and tau >= (H-1) C all H)."""
    result = calibrate(load_run(ramp_trace), target_exec_len=target, mode="tau")
    assert result.chosen.mean_n_exec == target
    tau = result.config.tau
    assert (target - 1) * C <= tau and (tau < target * C or target == H)
    assert result.chosen.replans_per_episode == pytest.approx(STEPS / target)


@pytest.mark.parametrize("target", [9, 12, 14])
def test_alpha_hits_a_known_exec_length_exactly(ramp_trace, target):
    """Every window holds the same ramp, so tau = C ((H-1)/2 + alpha s) and N_exec = floor((H-1)/2 + alpha s) + 1."""
    result = calibrate(load_run(ramp_trace), target_exec_len=target)
    assert result.chosen.mean_n_exec == target
    alpha = result.config.alpha
    assert (target - 1 - (H - 1) / 2) / SPREAD <= alpha < (target - (H - 1) / 2) / SPREAD
    assert result.config.tau is None and result.config.tail == dvac.DVACConfig().tail


def test_target_replans_is_steps_over_the_exec_length(ramp_trace):
    result = calibrate(load_run(ramp_trace), target_replans=STEPS / 8, mode="tau")
    assert result.chosen.mean_n_exec == 8 and result.chosen.replans_per_episode == 12


def test_an_unreachable_target_gives_the_nearest_end(ramp_trace):
    result = calibrate(load_run(ramp_trace), target_exec_len=3)  # alpha >= 0 never executes fewer than 8
    assert result.config.alpha == 0 and result.chosen.mean_n_exec == 8
    assert result.reachable[0] == 8
    assert "reachable on these traces: 8" in format_curve(result)
    assert "outside what mode=alpha reaches on these traces" in format_curve(result)


def test_on_a_benchmark_like_run(tmp_path):
    run_dir = write_synthetic_run(tmp_path / "run", tasks=("reach-v3", "push-v3"), episodes_per_unit=4)
    run = load_run(run_dir)
    for mode in ("alpha", "tau"):
        result = calibrate(run, target_exec_len=6.5, mode=mode)
        means = [p.mean_n_exec for p in result.curve]
        assert means == sorted(means) and len(set(means)) > 3  # monotone, and not flat
        gap = abs(result.chosen.mean_n_exec - 6.5)
        assert gap <= min(abs(m - 6.5) for m in means) and gap < 0.3
        again = replay(run, result.config.to_dict() | ({"alpha": None} if mode == "tau" else {"tau": None}))
        assert float(np.concatenate(again.n_exec).mean()) == pytest.approx(result.chosen.mean_n_exec)
        assert result.methods == ("fixed-1", "fixed-2", "fixed-4", "fixed-8", "fixed-16")
        # the traces' DVAC strategies agree on tail/window/n_min/n_max: those are kept
        assert (result.config.tail, result.config.window, result.config.n_min) == (5, 5, 1)


def test_cli_writes_a_config_that_dvac_loads(ramp_trace, capsys, tmp_path):
    out = tmp_path / "config.json"
    assert main(["calibrate", str(ramp_trace), "--target-exec-len", "12", "--mode", "tau", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "<- chosen" in printed and "recorded states" in printed and "mean N_exec" in printed
    config = dvac.DVACConfig(**json.loads(out.read_text()))
    assert 11 * C <= config.tau < 12 * C
    details = json.loads((ramp_trace / "calibration.json").read_text())
    assert details["chosen"]["mean_n_exec"] == 12 and details["note"].startswith("Offline replay")
    assert main(["analyze", str(ramp_trace)]) == 0  # the same directory is a run directory for analyze
    analysis = json.loads((ramp_trace / "analysis.json").read_text())
    assert analysis["episodes_used"] == {"methods": ["fixed-1"], "count": 4, "calls": 4 * STEPS}
    assert main(["report", str(ramp_trace)]) == 0  # and for the report
    assert (ramp_trace / "report.html").stat().st_size > 0 and (ramp_trace / "summary.json").is_file()


@pytest.mark.parametrize("argv, message", [
    (["--target-exec-len", "0"], "1 <= target_exec_len <= H=16, got target_exec_len=0"),
    (["--target-exec-len", "17"], "got target_exec_len=17"),
    (["--target-replans", "-2"], "target_replans > 0, got target_replans=-2"),
    (["--target-exec-len", "4", "--target-replans", "3"], "give exactly one of"),
    ([], "give exactly one of"),
    (["--target-exec-len", "4", "--mode", "beta"], "mode must be one of ['alpha', 'tau'], got mode='beta'"),
    # --out is the config file's path: a directory there is named as such, not its parent
    (["--target-exec-len", "4", "--out", "{trace}/episodes"], "out must be the path of a JSON file, got out="),
])
def test_cli_errors_exit_non_zero_with_one_line(ramp_trace, capsys, argv, message):
    assert main(["calibrate", str(ramp_trace), *(a.replace("{trace}", str(ramp_trace)) for a in argv)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("dvac calibrate: error:") and message in err


def test_cli_on_an_empty_directory(tmp_path, capsys):
    assert main(["calibrate", str(tmp_path), "--target-exec-len", "4"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "run.json not found" in err
    TraceRecorder(tmp_path / "nothing")  # a trace directory with no episode yet
    assert main(["calibrate", str(tmp_path / "nothing"), "--target-exec-len", "4"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no episode with a recorded policy call" in err
