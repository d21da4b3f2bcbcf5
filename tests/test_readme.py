"""The README's library quick start runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

import dvac

README = Path(__file__).resolve().parents[1] / "README.md"


def test_quick_start_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python block"
    namespace: dict = {}
    exec(compile(blocks[0], "README quick start", "exec"), namespace)  # noqa: S102 - our own README
    n_exec, res = namespace["n_exec"], namespace["res"]
    assert n_exec.shape == (8,) and n_exec.dtype.kind == "i"
    assert ((n_exec >= 1) & (n_exec <= 16)).all()
    assert res.variance.shape == (8, 16) and (res.variance > 1e-6).all()  # the error term leaves a signal
    np.testing.assert_array_equal(n_exec, dvac.DVAC(alpha=2.0).decide(res.variance))
