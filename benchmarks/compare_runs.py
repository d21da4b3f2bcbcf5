"""Are two benchmark runs the same result? Episode records line by line (wall-clock fields aside), data and weights.

Compares run directories A and B (e.g. the same ``dvac bench`` command run with two versions of the code):

* ``episodes/*.jsonl``: the same unit files, and in each the same episode lines in the same order, equal as
  JSON after dropping the wall-clock fields (:data:`WALL_CLOCK_FIELDS`: measured seconds, which differ
  between any two runs); every other field (success, steps, calls, exec lengths, traces with their
  variances, fingerprints) must be equal;
* ``data/`` and ``checkpoints/``: every file's SHA-256 (the Parquet demonstrations, the weights), except
  JSON documents, which are compared parsed, without their wall-clock fields and locations
  (:data:`TIMED_KEYS`: the collection's and training's seconds and samples per second, the checkpoint's
  directory) and with each run's own directory replaced by ``<run>``.

Prints one line per difference (the first few per file) and a summary; exit code 0 only when the runs match.

Run: ``python benchmarks/compare_runs.py RUN_A RUN_B``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

WALL_CLOCK_FIELDS = frozenset({"inference_time_s", "sim_time_s", "latency_s"})
"""Fields of an episode record (or of its trace entries) that hold measured seconds."""

TIMED_KEYS = frozenset({"wall_time_s", "samples_per_s", "collection_time_s", "checkpoint_dir"})
"""Keys of the JSON documents under data/ and checkpoints/ that hold measured wall-clock quantities, or where
a file was written (``checkpoint_dir``: a run may reuse another's copied checkpoint)."""

MAX_SHOWN = 5


def _strip(value: Any, drop: Any) -> Any:
    """``value`` (parsed JSON) without the keys ``drop(key)`` selects, at every depth."""
    if isinstance(value, dict):
        return {k: _strip(v, drop) for k, v in value.items() if not drop(k)}
    if isinstance(value, list):
        return [_strip(v, drop) for v in value]
    return value


def _episode_key(key: str) -> bool:
    return key in WALL_CLOCK_FIELDS


def _timed_key(key: str) -> bool:
    return key in TIMED_KEYS


def _json_document(path: Path, run: Path) -> Any:
    """A JSON file parsed, without its wall-clock keys, its run directory written as ``<run>``."""
    text = path.read_text().replace(json.dumps(str(run.resolve()))[1:-1], "<run>")
    return _strip(json.loads(text.replace(json.dumps(str(run))[1:-1], "<run>")), _timed_key)


def compare_episodes(a: Path, b: Path) -> tuple[list[str], int]:
    """Differences between the two runs' episode files, and the number of episode lines compared."""
    problems: list[str] = []
    files_a = {p.name for p in (a / "episodes").glob("*.jsonl")}
    files_b = {p.name for p in (b / "episodes").glob("*.jsonl")}
    for name in sorted(files_a ^ files_b):
        problems.append(f"episodes/{name}: only in {'A' if name in files_a else 'B'}")
    lines = 0
    for name in sorted(files_a & files_b):
        rows_a = (a / "episodes" / name).read_text().splitlines()
        rows_b = (b / "episodes" / name).read_text().splitlines()
        if len(rows_a) != len(rows_b):
            problems.append(f"episodes/{name}: {len(rows_a)} lines in A, {len(rows_b)} in B")
        shown = 0
        for i, (ra, rb) in enumerate(zip(rows_a, rows_b, strict=False)):
            lines += 1
            ja, jb = _strip(json.loads(ra), _episode_key), _strip(json.loads(rb), _episode_key)
            if ja != jb and shown < MAX_SHOWN:
                fields = sorted(k for k in set(ja) | set(jb) if ja.get(k) != jb.get(k))
                problems.append(f"episodes/{name} line {i + 1} (seed {ja.get('seed')}): differs in {fields}")
                shown += 1
    return problems, lines


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def compare_files(a: Path, b: Path, folder: str) -> tuple[list[str], int]:
    """Differences between every file under ``folder`` of the two runs, and the number of files compared."""
    problems: list[str] = []
    rel_a = {p.relative_to(a) for p in (a / folder).rglob("*") if p.is_file()}
    rel_b = {p.relative_to(b) for p in (b / folder).rglob("*") if p.is_file()}
    for rel in sorted(rel_a ^ rel_b):
        problems.append(f"{rel}: only in {'A' if rel in rel_a else 'B'}")
    for rel in sorted(rel_a & rel_b):
        if rel.suffix == ".json":
            ja, jb = _json_document(a / rel, a), _json_document(b / rel, b)
            if ja != jb:
                fields = sorted(k for k in set(ja) | set(jb) if ja.get(k) != jb.get(k)) if isinstance(ja, dict) else []
                problems.append(f"{rel}: differs (wall-clock entries aside) in {fields}")
        elif _sha256(a / rel) != _sha256(b / rel):
            problems.append(f"{rel}: SHA-256 differs")
    return problems, len(rel_a & rel_b)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_a", type=Path)
    parser.add_argument("run_b", type=Path)
    args = parser.parse_args()
    for run in (args.run_a, args.run_b):
        if not (run / "episodes").is_dir():
            print(f"error: {run} has no episodes/ folder (not a run directory?)", file=sys.stderr)
            return 2
    problems, lines = compare_episodes(args.run_a, args.run_b)
    counts = [f"{lines} episode lines"]
    for folder in ("data", "checkpoints"):
        found, n = compare_files(args.run_a, args.run_b, folder)
        problems += found
        counts.append(f"{n} files under {folder}/")
    for line in problems:
        print(line)
    verdict = "IDENTICAL" if not problems else f"{len(problems)} DIFFERENCE(S)"
    print(f"{verdict}: compared {', '.join(counts)} (ignoring {sorted(WALL_CLOCK_FIELDS)} in episodes)")
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
