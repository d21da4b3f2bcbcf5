"""DVAC on an exact, analytic flow: a demonstration of the library that needs only NumPy.

The "policy" is the exact flow-matching velocity field of a data distribution made of two action chunks
(two point masses) that agree on the first ``split`` future actions and then diverge, as at a decision
point before contact. With x_t = t * noise + (1 - t) * a (t = 1 noise), the exact velocity is
v(x, t) = (x - E[a | x_t]) / t, so the clean estimate z = x - t v is the posterior mean E[a | x_t]: it
settles early where the modes agree and keeps moving where they differ. DVAC therefore executes the
agreed prefix and replans at the divergence, without knowing anything about the data.

Run: ``python benchmarks/demo_analytic.py`` (or ``make demo``).
"""

from __future__ import annotations

import numpy as np

import dvac

H, D, M = 16, 4, 10


def two_mode_chunks(split: int, gap: float, jitter: float = 0.01) -> np.ndarray:
    """Two chunks (2, H, D): a shared straight-line approach (up to a small ``jitter`` between the modes,
    the ordinary spread of free motion, growing with k), then +-gap apart from future index ``split``."""
    k = np.arange(H, dtype=np.float64)[:, None]
    base = np.concatenate([0.05 * k, np.zeros((H, D - 1))], axis=1)
    offset = jitter * (1 + k / H) + np.where(k >= split, gap * (k - split + 1) / H, 0.0)
    return np.stack([base + offset, base - offset])


def mixture_velocity(modes: np.ndarray):
    """Exact velocity of the flow to a uniform mixture of point masses ``modes`` (B, J, H, D), t=1 noise."""

    def velocity(x: np.ndarray, t: np.ndarray) -> np.ndarray:
        tt = t[:, None, None, None]
        sq = ((x[:, None] - (1 - tt) * modes) ** 2).sum(axis=(2, 3)) / (2 * t[:, None] ** 2)
        w = np.exp(-(sq - sq.min(axis=1, keepdims=True)))
        w /= w.sum(axis=1, keepdims=True)
        posterior_mean = (w[:, :, None, None] * modes).sum(axis=1)
        return (x - posterior_mean) / t[:, None, None]

    return velocity


def main() -> None:
    rng = np.random.default_rng(0)
    num_envs, num_chunks = 3, 6
    # Environment b moves freely for its first chunks, then reaches a decision point (contact) whose modes
    # diverge at future index split_b. Environment 2 never reaches one.
    contact_from = [3, 4, num_chunks]
    split = [6, 10, H]
    adaptive = dvac.DVAC(alpha=2.0)  # the paper's defaults: L=5, window m=5, N_min=1, N_max=H
    print(f"DVAC on an exact two-mode flow: B={num_envs} environments, H={H}, D={D}, M={M} Euler steps, L=5")
    print("Each row is one chunk: V(k) as a bar (scaled per row), the adaptive tau and N_exec.\n")
    for chunk in range(num_chunks):
        modes = np.stack(
            [two_mode_chunks(split[b] if chunk >= contact_from[b] else H, gap=0.15) for b in range(num_envs)]
        )  # (B, 2, H, D)
        res = dvac.sample(mixture_velocity(modes), rng.normal(size=(num_envs, H, D)), M, tail=5)
        d = adaptive.decide_detailed(res.variance)
        for b in range(num_envs):
            v = res.variance[b]
            bars = "".join(" .:-=+*#%@"[min(9, int(9 * x / (v.max() + 1e-300)))] for x in v)
            phase = f"contact, modes split at k={split[b]:2d}" if chunk >= contact_from[b] else "free motion"
            print(f"chunk {chunk} env {b} {phase:32s} V(k) |{bars}|  tau={d.tau[b]:.2e}  N_exec={d.n_exec[b]:2d}")
        print()
    print("When a decision point first appears, its variance stands out against the environment's own recent")
    print("window and the prefix ends at the split. Once the window has absorbed the new scale, later chunks run")
    print("longer: the threshold is relative to the recent past, not absolute. Sampling noise still cuts the odd")
    print("free-motion chunk short; a fixed horizon would run the same N everywhere.")

if __name__ == "__main__":
    main()
