"""The command line's errors for a full disk and for malformed recorded episodes: one line that names the
file (and the line and field), exit status 1 for a failed write and 2 for bad input, and no traceback.

A full disk is simulated without root: the writer is replaced by one that raises what the real one raises
on ENOSPC, or ``python -m dvac.cli`` runs under a file-size limit (``RLIMIT_FSIZE``), where a real write
fails with EFBIG.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dvac.cli import main

pytest.importorskip("metaworld")

ENOSPC_TEXT = os.strerror(errno.ENOSPC)  # "No space left on device"
SRC = Path(__file__).resolve().parents[1] / "src"


def _one_line(err: str) -> str:
    """The error: one line (the "[dvac] ..." progress log lines before it aside)."""
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("[dvac] ")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from dvac.bench.data import collect

    return collect("reach", 1, seed=0, out_dir=tmp_path_factory.mktemp("data") / "reach")


def _train_args(dataset: Path, out: Path) -> list[str]:
    return ["train", str(dataset), "--preset", "smoke", "--steps", "2", "--out", str(out)]


def test_a_full_disk_while_saving_the_checkpoint_is_one_line_and_status_1(dataset, tmp_path, monkeypatch, capsys):
    pytest.importorskip("torch")
    import safetensors.torch
    from safetensors import SafetensorError

    def full_disk(tensors, filename, metadata=None):
        raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr(safetensors.torch, "save_file", full_disk)
    out = tmp_path / "ckpt"
    assert main(_train_args(dataset, out)) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.splitlines()[-1] == f"dvac train: error: cannot read or write {out / 'model.safetensors'}: {ENOSPC_TEXT}"
    assert sorted(p.name for p in out.iterdir()) == []


def test_dvac_train_under_a_file_size_limit_prints_one_line(dataset, tmp_path):
    """``python -m dvac.cli train`` itself, with a real failing write (the weights exceed the limit)."""
    pytest.importorskip("torch")
    resource = pytest.importorskip("resource")
    out = tmp_path / "ckpt"

    def limit_file_size() -> None:  # in the child, before exec; Python ignores SIGXFSZ, so write() fails
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))  # the default-size weights are ~4 MB

    done = subprocess.run(
        [sys.executable, "-m", "dvac.cli", *_train_args(dataset, out)], capture_output=True, text=True,
        timeout=600, preexec_fn=limit_file_size,
        env={**os.environ, "PYTHONPATH": str(SRC), "PYTHONDONTWRITEBYTECODE": "1", "OMP_NUM_THREADS": "1"},
    )
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr  # before the error line: training's progress bar only
    assert done.stderr.splitlines()[-1] == (
        f"dvac train: error: cannot read or write {out / 'model.safetensors'}: {os.strerror(errno.EFBIG)}")
    assert sorted(p.name for p in out.iterdir()) == []  # no temporary file, no config.json


def test_a_full_disk_while_collecting_names_the_dataset_file(tmp_path, monkeypatch, capsys):
    import pyarrow.parquet as pq

    def full_disk(table, where, **kwargs):
        raise OSError(errno.ENOSPC, ENOSPC_TEXT)

    monkeypatch.setattr(pq, "write_table", full_disk)
    out = tmp_path / "data" / "reach"
    assert main(["collect", "reach", "--episodes", "1", "--out", str(out)]) == 1
    line = _one_line(capsys.readouterr().err)
    assert line == f"dvac collect: error: cannot read or write {out / 'data.parquet'}: {ENOSPC_TEXT}"
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["reach"]  # the empty --out, nothing else
    assert list(out.iterdir()) == []


def test_a_full_disk_while_reporting_names_the_file(tmp_path, monkeypatch, capsys):
    pytest.importorskip("matplotlib")
    from bench.synthetic import write_synthetic_run

    run_dir = write_synthetic_run(tmp_path / "run", tasks=("reach-v3",), methods={"fixed-4": {"kind": "fixed", "n": 4}},
                                  episodes_per_unit=2, chunk_size=8, max_steps=40)
    real_write_text = Path.write_text

    def full_disk(self, data, *args, **kwargs):
        if self.name.startswith(".summary.json."):
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        return real_write_text(self, data, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full_disk)
    assert main(["report", str(run_dir)]) == 1
    line = _one_line(capsys.readouterr().err)
    assert line == f"dvac report: error: cannot read or write {run_dir / 'summary.json'}: {ENOSPC_TEXT}"


# -- malformed recorded episodes on resume ------------------------------------------------------


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A finished two-episode evaluation of a tiny policy: its checkpoint, run directory and episode file."""
    pytest.importorskip("torch")
    from bench.policies import TINY, make_checkpoint

    root = tmp_path_factory.mktemp("eval")
    checkpoint = make_checkpoint(root / "policy", tasks=["reach-v3"], **TINY)
    run_dir = root / "run"
    args = _eval_args(checkpoint, run_dir)
    assert main(args) == 0
    path = run_dir / "episodes" / "reach-v3__clean__fixed-2.jsonl"
    return args, path, path.read_text()


def _eval_args(checkpoint: Path, run_dir: Path) -> list[str]:
    return ["eval", "--checkpoint", str(checkpoint), "--task", "reach", "--run-dir", str(run_dir), "--episodes", "2",
            "--max-episode-steps", "10", "--num-envs", "2", "--workers", "1", "--num-steps", "4",
            "--methods", "fixed-2", "--no-progress"]


@pytest.mark.parametrize(
    ("damage", "expected"),
    [(lambda lines: [lines[0], json.dumps({k: v for k, v in json.loads(lines[1]).items() if k != "success"})],
      ":2: episode record lacks field 'success'"),
     (lambda lines: ["[1, 2]", lines[1]], ":1: an episode record must be a JSON object, got list [1,2]"),
     (lambda lines: [lines[0], "3"], ":2: an episode record must be a JSON object, got int 3")],
    ids=["missing-field", "a-list", "a-number"],
)
def test_a_malformed_recorded_episode_is_one_line_naming_file_line_and_field(recorded, capsys, damage, expected):
    args, path, original = recorded
    try:
        path.write_text("".join(line + "\n" for line in damage(original.splitlines())))
        capsys.readouterr()
        assert main(args) == 2
        line = _one_line(capsys.readouterr().err)
        assert line.startswith(f"dvac eval: error: {path}{expected}"), line
        assert "--redo" in line
    finally:
        path.write_text(original)
