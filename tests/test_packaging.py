"""The core works with NumPy and array-api-compat alone: no torch, no simulator, no plotting."""

from __future__ import annotations

import subprocess
import sys
import venv
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
CORE_USE = """
import sys
import numpy as np
import dvac
res = dvac.sample(lambda x, t: x * 0.5, np.random.default_rng(0).normal(size=(2, 8, 3)), 6, tail=3)
print(dvac.DVAC().decide(res.variance).tolist())
heavy = [m for m in ("torch", "jax", "scipy", "matplotlib", "metaworld", "mujoco", "tyro") if m in sys.modules]
assert not heavy, heavy
"""


@pytest.mark.slow
def test_core_in_a_numpy_only_environment(tmp_path):
    env_dir = tmp_path / "numpy-only"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    install = subprocess.run([str(python), "-m", "pip", "install", "-q", "numpy", "array-api-compat"],
                             capture_output=True, text=True, timeout=300)
    if install.returncode != 0:
        pytest.skip(f"could not install numpy into a fresh venv (no package index?): {install.stderr[-300:]}")
    out = subprocess.run([str(python), "-c", CORE_USE], capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(SRC), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    decisions = eval(out.stdout.strip())  # noqa: S307 - our own subprocess's printed list
    assert len(decisions) == 2 and all(1 <= n <= 8 for n in decisions)
    missing = subprocess.run([str(python), "-c", "import torch"], capture_output=True, timeout=60)
    assert missing.returncode != 0  # the environment really lacks torch


def test_importing_the_bench_package_loads_no_framework():
    code = ("import sys, dvac, dvac.bench, dvac.cli; "
            "bad = [m for m in ('torch', 'metaworld', 'mujoco', 'matplotlib', 'scipy') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
