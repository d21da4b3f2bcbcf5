"""A progress bar of a run's episodes, fed by polling the episode files (the workers are other processes)."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

from dvac.records import read_jsonl

from .evaluate import WorkUnit

__all__ = ["EpisodeProgress"]


class EpisodeProgress:
    """A progress bar fed by polling the episode files (workers are separate processes)."""

    def __init__(self, units: Sequence[WorkUnit], enabled: bool) -> None:
        self.units = units
        self.total = sum(len(u.seeds) for u in units)
        self.enabled = enabled
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def counts(self) -> tuple[int, int]:
        """(episodes, successes) recorded for the planned seeds (a seed recorded twice counts once)."""
        done = succ = 0
        for u in self.units:
            planned = set(u.seeds)
            path = u.path
            outcome = {int(r["seed"]): bool(r.get("success")) for r in read_jsonl(path) if r.get("seed") in planned}
            done += len(outcome)
            succ += sum(outcome.values())
        return done, succ

    def __enter__(self) -> EpisodeProgress:
        if self.enabled:
            from tqdm.auto import tqdm

            # Episodes recorded by an earlier, interrupted run count from the start, not as this run's rate.
            done, _ = self.counts()
            self._bar = tqdm(total=self.total, initial=done, desc="episodes", unit="ep", dynamic_ncols=True)
            self._thread = threading.Thread(target=self._poll, daemon=True)
            self._thread.start()
        return self

    def _poll(self) -> None:
        while not self._stop.wait(2.0):
            self._refresh()

    def _refresh(self) -> None:
        done, succ = self.counts()
        self._bar.n = done
        self._bar.set_postfix_str(f"success so far {succ}/{done}" if done else "")
        self._bar.refresh()

    def __exit__(self, *exc: Any) -> None:
        if self.enabled:
            self._stop.set()
            if self._thread is not None:
                self._thread.join()
            self._refresh()
            self._bar.close()
