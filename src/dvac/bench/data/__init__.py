"""Scripted-expert demonstrations for the benchmark, stored as Parquet; re-exports the public API.

* :mod:`~dvac.bench.data.collection`: DART-noised scripted-expert rollouts and :func:`collect`, which writes a dataset directory;
* :mod:`~dvac.bench.data.episode`: :class:`ExpertEpisode`, the record of one rollout;
* :mod:`~dvac.bench.data.recovery`: which attempts a collection perturbs, for ``meta.json``;
* :mod:`~dvac.bench.data.storage`: the :class:`Dataset` arrays, the Parquet + ``meta.json``
  format (SHA-256 checked, written atomically), :func:`load_dataset` and
  :func:`concatenate_datasets`.
"""

from __future__ import annotations

from dvac.bench.data.collection import (
    DEFAULT_ACTION_NOISE_STD,
    collect,
    rollout_expert,
)
from dvac.bench.data.episode import ExpertEpisode
from dvac.bench.data.storage import (
    DATA_FILE,
    DATASET_FORMAT,
    META_FILE,
    Dataset,
    concatenate_datasets,
    load_dataset,
)

__all__ = [
    "DATASET_FORMAT",
    "DATA_FILE",
    "DEFAULT_ACTION_NOISE_STD",
    "META_FILE",
    "Dataset",
    "ExpertEpisode",
    "collect",
    "concatenate_datasets",
    "load_dataset",
    "rollout_expert",
]
