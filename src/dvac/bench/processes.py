"""Process plumbing shared by the runners: thread counts of workers.

The lowest of the runner modules: it imports only the standard library (torch lazily), so that both
:mod:`dvac.bench.runner` and :mod:`dvac.bench.ray_runner` use it without importing each other.
"""

from __future__ import annotations

import os

__all__ = ["set_worker_threads"]


def set_worker_threads(threads: int) -> None:
    """One BLAS/torch thread count for a worker process (several workers on few cores: 1 avoids oversubscription)."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["MKL_NUM_THREADS"] = str(threads)
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # pragma: no cover - torch is a bench dependency
        pass
