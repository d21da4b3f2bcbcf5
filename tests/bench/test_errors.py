"""Failed writes and malformed inputs raise errors that name the file (and the line and field), and leave
nothing behind.

A full disk is simulated without root: the writer is replaced by one that raises what the real one raises
on ENOSPC (an OSError without a filename; safetensors: a ``SafetensorError`` that is not an OSError), or a
subprocess runs under a file-size limit (``RLIMIT_FSIZE``), where a real write fails with EFBIG.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dvac._oserror import naming_the_file
from dvac.records import EPISODE_FIELDS, read_jsonl

ENOSPC_TEXT = os.strerror(errno.ENOSPC)  # "No space left on device"
SRC = Path(__file__).resolve().parents[2] / "src"


def _listing(directory: Path) -> list[str]:
    return sorted(str(p.relative_to(directory)) for p in directory.rglob("*"))


# -- the helper ---------------------------------------------------------------------------------


def test_naming_the_file_adds_the_path_to_an_os_error_without_one(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(OSError) as caught, naming_the_file(target):
        raise OSError(errno.ENOSPC, ENOSPC_TEXT)
    assert (caught.value.errno, caught.value.strerror, caught.value.filename) == (errno.ENOSPC, ENOSPC_TEXT,
                                                                                 str(target))
    assert isinstance(caught.value.__cause__, OSError) and caught.value.__cause__.filename is None
    with pytest.raises(FileNotFoundError) as caught, naming_the_file(target):  # the errno keeps its subclass
        raise OSError(errno.ENOENT, "No such file or directory")
    assert caught.value.filename == str(target)


def test_naming_the_file_keeps_a_named_error_and_dvac_s_own_messages(tmp_path):
    with pytest.raises(OSError) as caught, naming_the_file(tmp_path / "other"):
        raise PermissionError(errno.EACCES, "Permission denied", "/somewhere/else")
    assert caught.value.filename == "/somewhere/else"
    with pytest.raises(FileNotFoundError) as caught, naming_the_file(tmp_path / "other"):
        raise FileNotFoundError("no dataset directory at x")  # errno None: the CLI prints it as is
    assert caught.value.errno is None and caught.value.filename is None
    assert str(caught.value) == "no dataset directory at x"


# -- checkpoints ----------------------------------------------------------------------------------


def _tiny_model():
    torch = pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    from dvac.bench.policy import FlowPolicy, PolicyConfig

    torch.manual_seed(0)
    config = PolicyConfig(obs_dim=3, action_dim=2, chunk_size=4, width=16, depth=1, num_heads=2)
    return FlowPolicy(config), config


@pytest.mark.parametrize(
    ("message", "code"),
    [("Error while serializing: I/O error: No space left on device (os error 28)", errno.ENOSPC),
     ('Error while serializing: IoError(Os { code: 28, kind: StorageFull, message: "No space left on device" })',
      errno.ENOSPC),
     ("Error while serializing: No space left on device", errno.EIO)],
    ids=["safetensors-0.5+", "older-safetensors", "no-errno"],
)
def test_a_full_disk_while_saving_weights_is_an_os_error_naming_the_file(tmp_path, monkeypatch, message, code):
    model, config = _tiny_model()
    import safetensors.torch
    from safetensors import SafetensorError

    from dvac.bench.policy import save_checkpoint

    def full_disk(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\0" * 100)  # a part of the file, as a real full disk leaves
        raise SafetensorError(message)

    monkeypatch.setattr(safetensors.torch, "save_file", full_disk)
    out = tmp_path / "ckpt"
    with pytest.raises(OSError) as caught:
        save_checkpoint(model, config, out)
    assert caught.value.errno == code
    assert caught.value.filename == str(out / "model.safetensors")
    assert (ENOSPC_TEXT if code == errno.ENOSPC else message) == caught.value.strerror
    assert _listing(out) == []  # neither a temporary file nor a config.json that would vouch for the weights


def test_a_full_disk_while_saving_the_checkpoint_config_names_it(tmp_path, monkeypatch):
    model, config = _tiny_model()
    from dvac.bench.policy import save_checkpoint

    real_write_text = Path.write_text

    def full_disk(self, data, *args, **kwargs):
        if self.name.startswith(".config.json."):
            real_write_text(self, data[:10], *args, **kwargs)
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        return real_write_text(self, data, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full_disk)
    out = tmp_path / "ckpt"
    with pytest.raises(OSError) as caught:
        save_checkpoint(model, config, out)
    assert (caught.value.errno, caught.value.filename) == (errno.ENOSPC, str(out / "config.json"))
    assert _listing(out) == ["model.safetensors"]  # no config.json: not a checkpoint anyone loads


def test_a_real_write_failure_of_safetensors_is_an_os_error(tmp_path):
    """The real library's message (not a hand-written one): a file-size limit makes its write fail."""
    pytest.importorskip("safetensors")
    pytest.importorskip("torch")
    pytest.importorskip("resource")  # POSIX only
    script = textwrap.dedent("""
        import resource, sys
        import torch
        from dvac.bench.policy import FlowPolicy, PolicyConfig, save_checkpoint
        config = PolicyConfig(obs_dim=3, action_dim=2, chunk_size=4, width=64, depth=2, num_heads=2)
        resource.setrlimit(resource.RLIMIT_FSIZE, (16384, 16384))  # the weights are larger
        try:
            save_checkpoint(FlowPolicy(config), config, sys.argv[1])
        except OSError as err:
            print(err.errno, err.filename, err.strerror, sep="|")
    """)
    out = tmp_path / "ckpt"
    done = subprocess.run([sys.executable, "-c", script, str(out)], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(SRC), "PYTHONDONTWRITEBYTECODE": "1"})
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"{errno.EFBIG}|{out / 'model.safetensors'}|{os.strerror(errno.EFBIG)}"
    assert _listing(out) == []


def test_a_full_disk_while_writing_train_result_names_it(tmp_path, monkeypatch):
    model, config = _tiny_model()
    import numpy as np

    import dvac.bench.train.loop as loop
    from dvac.bench.data import Dataset
    from dvac.bench.train import TRAIN_RESULT_FILE, TrainConfig, train
    from dvac.records import atomic_write

    def full_disk(path, write):
        if Path(path).name == TRAIN_RESULT_FILE:
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        return atomic_write(path, write)

    monkeypatch.setattr(loop, "atomic_write", full_disk)
    frames = 12
    dataset = Dataset(observations=np.random.default_rng(0).normal(size=(frames, 3)).astype(np.float32),
                      actions=np.random.default_rng(1).normal(size=(frames, 2)).astype(np.float32),
                      episode_index=np.zeros(frames, dtype=np.int64), frame_index=np.arange(frames, dtype=np.int64),
                      task_index=np.zeros(frames, dtype=np.int64), tasks=("toy",))
    out = tmp_path / "run"
    with pytest.raises(OSError) as caught:
        train(dataset, config, TrainConfig(steps=2, batch_size=8, warmup_steps=0, log_every=1, num_threads=1), out,
              progress=False)
    assert (caught.value.errno, caught.value.filename) == (errno.ENOSPC, str(out / TRAIN_RESULT_FILE))
    assert TRAIN_RESULT_FILE not in _listing(out)  # the run stays unfinished: a rerun trains again


# -- datasets -------------------------------------------------------------------------------------


@pytest.fixture
def table():
    pa = pytest.importorskip("pyarrow")
    return pa.table({"episode_index": [0, 0], "frame_index": [0, 1]})


def test_a_full_disk_while_writing_the_parquet_file_names_the_dataset_file(tmp_path, monkeypatch, table):
    import pyarrow.parquet as pq

    from dvac.bench.data.storage import write_dataset_atomically

    real_write_table = pq.write_table

    def full_disk(data, where, **kwargs):
        real_write_table(data, where, **kwargs)  # the file exists, as a real full disk leaves it
        raise OSError(errno.ENOSPC, ENOSPC_TEXT)

    monkeypatch.setattr(pq, "write_table", full_disk)
    out = tmp_path / "data" / "reach-v3"
    with pytest.raises(OSError) as caught:
        write_dataset_atomically(out, table, {"format": "x"}, overwrite=False)
    assert (caught.value.errno, caught.value.filename) == (errno.ENOSPC, str(out / "data.parquet"))
    assert _listing(tmp_path / "data") == []  # the temporary directory is gone


def test_a_full_disk_while_writing_meta_json_names_it(tmp_path, monkeypatch, table):
    from dvac.bench.data.storage import write_dataset_atomically

    real_write_text = Path.write_text

    def full_disk(self, data, *args, **kwargs):
        if self.name == "meta.json.tmp":
            real_write_text(self, data[:5], *args, **kwargs)
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        return real_write_text(self, data, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full_disk)
    out = tmp_path / "data" / "reach-v3"
    with pytest.raises(OSError) as caught:
        write_dataset_atomically(out, table, {"format": "x"}, overwrite=False)
    assert (caught.value.errno, caught.value.filename) == (errno.ENOSPC, str(out / "meta.json"))
    assert _listing(tmp_path / "data") == []


# -- reports --------------------------------------------------------------------------------------


@pytest.fixture
def tiny_run(tmp_path):
    pytest.importorskip("matplotlib")
    from bench.synthetic import write_synthetic_run

    return write_synthetic_run(tmp_path / "run", tasks=("reach-v3",), methods={
        "fixed-4": {"kind": "fixed", "n": 4},
        "dvac-alpha2": {"kind": "dvac", "alpha": 2.0, "tau": None, "tail": 5, "window": 5, "n_min": 1, "n_max": None},
    }, episodes_per_unit=2, chunk_size=8, max_steps=40, seed=3)


@pytest.mark.parametrize("name", ["summary.json", "report.md", "report.html"])
def test_a_full_disk_while_writing_the_report_names_the_file(tiny_run, monkeypatch, name):
    import dvac.bench.report as report

    monkeypatch.setattr(report, "write_figures", lambda *args: [])  # the figures' own test is below; they are slow
    real_write_text = Path.write_text

    def full_disk(self, data, *args, **kwargs):
        if self.name.startswith(f".{name}."):  # atomic_write's temporary file for that name
            real_write_text(self, data[:5], *args, **kwargs)
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        return real_write_text(self, data, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full_disk)
    with pytest.raises(OSError) as caught:
        report.build_report(tiny_run)
    assert (caught.value.errno, caught.value.filename) == (errno.ENOSPC, str(tiny_run / name))
    assert not [p for p in _listing(tiny_run) if ".tmp" in p]


def test_a_full_disk_while_writing_a_figure_names_the_figure(tiny_run, monkeypatch):
    from matplotlib.figure import Figure

    from dvac.bench.report import build_report

    def full_disk(self, fname, *args, **kwargs):
        Path(fname).write_bytes(b"\x89PNG")
        raise OSError(errno.ENOSPC, ENOSPC_TEXT)

    monkeypatch.setattr(Figure, "savefig", full_disk)
    with pytest.raises(OSError) as caught:
        build_report(tiny_run)
    path = Path(caught.value.filename)  # every atomic write names its own file
    assert caught.value.errno == errno.ENOSPC and path.parent == tiny_run / "figures" and path.suffix == ".png"
    assert not [p for p in _listing(tiny_run) if ".tmp" in p]


# -- recorded episodes ----------------------------------------------------------------------------

FINGERPRINT = {"weights_sha256": "ab" * 32, "eval": {"num_steps": 10}}


def _record(number: int, **changes) -> dict:
    record = {**dict.fromkeys(EPISODE_FIELDS), "seed": number, "success": True, "policy_calls": 3,
              "inference_time_s": 0.01, "fingerprint": FINGERPRINT}
    record.update(changes)
    return record


def _check(path: Path, lines: list[str]) -> None:
    from dvac.bench.fingerprint import check_recorded

    path.write_text("".join(line + "\n" for line in lines))
    check_recorded(path, read_jsonl(path), FINGERPRINT)


def test_well_formed_records_pass(tmp_path):
    _check(tmp_path / "e.jsonl", [json.dumps(_record(1)), json.dumps(_record(2, success=False))])


@pytest.mark.parametrize("line", ["[1, 2]", "3", '"text"', "null"])
def test_a_record_that_is_not_an_object_names_the_file_and_line(tmp_path, line):
    path = tmp_path / "e.jsonl"
    with pytest.raises(ValueError, match="must be a JSON object") as caught:
        _check(path, [json.dumps(_record(1)), "", line])  # a blank line counts as a line, not as a record
    message = str(caught.value)
    assert message.startswith(f"{path}:3: ") and "\n" not in message and "--redo" in message


MISSING = object()


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [("success", MISSING, "lacks field 'success'"),
     ("seed", None, "field 'seed' must be an integer, got seed=null"),
     ("seed", "7", 'field \'seed\' must be an integer, got seed="7"'),
     ("success", "false", 'field \'success\' must be true or false, got success="false"'),
     ("policy_calls", 2.5, "field 'policy_calls' must be an integer, got policy_calls=2.5"),
     ("inference_time_s", None, "field 'inference_time_s' must be a number, got inference_time_s=null")],
    ids=["missing", "null-seed", "string-seed", "string-success", "float-calls", "null-time"],
)
def test_a_record_a_resume_cannot_read_names_the_file_line_and_field(tmp_path, field, value, expected):
    path = tmp_path / "e.jsonl"
    bad = _record(2, **{field: value})
    if value is MISSING:
        del bad[field]
    with pytest.raises(ValueError) as caught:
        _check(path, [json.dumps(_record(1)), json.dumps(bad)])
    message = str(caught.value)
    assert message.startswith(f"{path}:2: ") and expected in message and "\n" not in message


def test_a_record_without_a_fingerprint_is_still_refused_as_stale(tmp_path):
    from dvac.bench.fingerprint import StaleEpisodesError

    old = _record(1)
    del old["fingerprint"]
    with pytest.raises(StaleEpisodesError, match="without a fingerprint"):
        _check(tmp_path / "e.jsonl", [json.dumps(old)])


def test_records_not_read_from_the_file_are_counted(tmp_path):
    from dvac.bench.fingerprint import check_recorded

    path = tmp_path / "absent.jsonl"
    with pytest.raises(ValueError, match=rf"^{path}: record 2: an episode record must be a JSON object, got list"):
        check_recorded(path, [_record(1), [1, 2]], FINGERPRINT)


# -- the write probe ------------------------------------------------------------------------------


def test_a_failed_write_probe_leaves_no_file(tmp_path, monkeypatch):
    from dvac.bench.pipeline import check_writable

    real_write_text = Path.write_text

    def full_disk(self, data, *args, **kwargs):
        if self.name.startswith(".write-probe-"):
            real_write_text(self, "", *args, **kwargs)  # open() created it; the write itself fails
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        return real_write_text(self, data, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full_disk)
    with pytest.raises(ValueError, match=f"is not writable: {ENOSPC_TEXT}"):
        check_writable(tmp_path / "run")
    assert _listing(tmp_path / "run") == []
