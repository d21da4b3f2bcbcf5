"""Shared fixtures (analytic flows with known answers) and how the suite shares the machine.

``make test`` runs the suite on one pytest-xdist worker per core with ``--dist loadfile``: each test file
runs whole, in order, on one worker, so a module-scoped fixture (a smoke run, a trained checkpoint, a Ray
instance) is built once and the tests that read it in turn still see it in file order. On the workers the
files are handed out longest first (:data:`FILE_COST_S`), so no long file starts last while the other
worker idles.
"""

from __future__ import annotations

import fcntl
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

# One BLAS / OpenMP thread per process: the workers already fill the cores, and a second thread each only
# makes them take turns (a test that needs more threads sets them itself). Set before any test module
# imports torch or NumPy's BLAS; child processes (CLI runs, Ray and worker processes) inherit it.
for _variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

FILE_COST_S: dict[str, float] = {
    "tests/bench/test_ray_runner.py": 160.0,
    "tests/bench/test_envs_metaworld_env.py": 105.0,
    "tests/bench/test_report.py": 85.0,
    "tests/test_cli.py": 75.0,
    "tests/bench/test_processes.py": 70.0,
    "tests/bench/test_resume.py": 60.0,
    "tests/bench/test_runner_graph.py": 45.0,
    "tests/test_cli_gates.py": 40.0,
    "tests/bench/test_peers.py": 40.0,
    "tests/bench/test_data.py": 40.0,
    "tests/bench/test_calibrate.py": 35.0,
    "tests/bench/test_reproducibility.py": 35.0,
    "tests/bench/test_training_pair.py": 32.0,
    "tests/test_cli_label.py": 30.0,
    "tests/test_packaging.py": 28.0,
    "tests/bench/test_hindsight.py": 27.0,
    "tests/test_cli_errors.py": 22.0,
    "tests/bench/test_process_batch.py": 21.0,
    "tests/bench/test_provenance.py": 20.0,
    "tests/bench/test_envs_batch.py": 18.0,
    "tests/bench/test_envs_perturbations.py": 17.0,
    "tests/bench/test_frontier.py": 17.0,
    "tests/bench/test_train.py": 13.0,
    "tests/test_registry_cli.py": 12.0,
    "tests/bench/test_phases.py": 9.0,
    "tests/bench/test_errors.py": 8.0,
    "tests/integrations/test_lerobot.py": 7.0,
    "tests/test_sampler.py": 7.0,
    "tests/bench/test_reaction.py": 6.0,
    "tests/bench/test_evaluate.py": 6.0,
    "tests/test_layers.py": 6.0,
    "tests/bench/test_modes.py": 5.0,
    "tests/integrations/test_docs.py": 5.0,
    "tests/bench/test_expected_labels.py": 8.0,
    "tests/bench/test_gate_loto.py": 6.0,
    "tests/test_cli_train_seeds.py": 3.0,
    "tests/bench/test_worker_context.py": 3.0,
    "tests/bench/test_phase_contacts.py": 5.0,
}
"""Seconds of pytest per test file, for the order in which xdist hands files out: each file's own total in a
3-worker run of the whole suite beside two busy background processes, halved (about a quiet run's).

The Ray file leads although it uses the least CPU of the long files: most of it waits on Ray (start-up,
kills), which the other workers fill. Only the order depends on these figures, never which tests run or what
they assert; a file not listed counts as ``DEFAULT_FILE_COST_S``, so a new slow file only starts later than
it could.
"""

DEFAULT_FILE_COST_S = 1.0


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """On an xdist worker, put the files longest first (each file's tests keep their order)."""
    if not hasattr(config, "workerinput"):
        return  # a plain run keeps pytest's order
    first_seen: dict[str, int] = {}
    for item in items:
        first_seen.setdefault(item.nodeid.split("::")[0], len(first_seen))

    def key(item: pytest.Item) -> tuple[float, int]:
        path = item.nodeid.split("::")[0]
        return -FILE_COST_S.get(path, DEFAULT_FILE_COST_S), first_seen[path]

    items.sort(key=key)  # stable: the tests of a file stay in their order


def built_once(tmp_path_factory: pytest.TempPathFactory, name: str, build: Callable[[Path], None]) -> Path:
    """``build(path)`` run once per pytest run, however many xdist workers ask; returns the path.

    Under xdist each worker has its own session, so a session fixture alone would build it once per worker:
    the first worker to ask builds it in the run's shared temporary directory under a file lock, the others
    wait for it and read the result. Only for results that the tests read and never change.
    """
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's directory, shared by its workers (each has its own below it)
    path, done = root / name, root / f"{name}.done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            if path.exists():  # a build that failed part-way in another worker
                shutil.rmtree(path)
            build(path)
            done.touch()
    return path


@pytest.fixture(scope="session")
def reduced_smoke_bench(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished ``dvac bench --preset smoke`` run on reduced budgets (1 episode, 2 demonstrations, 15 training
    steps, fixed-4 only, in this process), built once for the files that read it (CLI budgets, labelling)."""
    pytest.importorskip("metaworld")
    pytest.importorskip("torch")

    def build(run_dir: Path) -> None:
        from dvac.cli import main

        assert main(["bench", "--preset", "smoke", "--run-dir", str(run_dir), "--no-progress", "--episodes", "1",
                     "--demos", "2", "--train-steps", "15", "--workers", "1", "--methods", "fixed-4"]) == 0

    return built_once(tmp_path_factory, "reduced-smoke-bench", build)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def point_mass_velocity(target: np.ndarray):
    """The exact flow to a point mass a (t=1 noise): x_t = t*noise + (1-t)*a, so v = (x - a) / t."""

    def velocity(x, t):
        return (x - target) / t[:, None, None]

    return velocity
