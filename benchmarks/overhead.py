"""Overhead of variance capture: dvac.sample (with the tail estimates and variance) vs a plain Euler loop.

Measured side by side in one run on the same inputs (machines are noisy; only the ratio is meaningful):
an MLP velocity field of about 1M parameters, B=8, H=16, D=7, M=10, L=5. Prints the time ratio (target
<= 1.02) and the extra memory the capture holds (O(L*B*H*D), not O(M*B*H*D)).

Run: ``python benchmarks/overhead.py [--repeats 200]``.
"""

from __future__ import annotations

import argparse
import time

import torch

import dvac

B, H, D, M, L = 8, 16, 7, 10, 5


def make_mlp() -> torch.nn.Module:
    width = 700  # (H*D + 1) * width + 2 * width^2 + width * H*D: about 1.1M parameters
    return torch.nn.Sequential(
        torch.nn.Linear(H * D + 1, width), torch.nn.GELU(),
        torch.nn.Linear(width, width), torch.nn.GELU(),
        torch.nn.Linear(width, width), torch.nn.GELU(),
        torch.nn.Linear(width, H * D),
    )


def plain_euler(velocity, noise: torch.Tensor, num_steps: int) -> torch.Tensor:
    """The baseline: LeRobot-style Euler integration that keeps nothing but x."""
    x, dt = noise, -1.0 / num_steps
    for i in range(num_steps):
        t = torch.full((noise.shape[0],), 1.0 - i / num_steps)
        x = x + dt * velocity(x, t)
    return x


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=200, help="timed calls per method (default 200)")
    args = parser.parse_args()
    torch.manual_seed(0)
    mlp = make_mlp().eval()
    params = sum(p.numel() for p in mlp.parameters())

    def velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return mlp(torch.cat([x.reshape(x.shape[0], -1), t[:, None]], dim=1)).reshape(x.shape)

    noise = torch.randn(B, H, D)
    with torch.inference_mode():
        ref = plain_euler(velocity, noise, M)
        res = dvac.sample(velocity, noise, M, tail=L)
        assert torch.allclose(ref, res.actions, atol=1e-6), "dvac.sample must return the plain Euler chunk"
        for _ in range(20):  # warm-up
            plain_euler(velocity, noise, M)
            dvac.sample(velocity, noise, M, tail=L)
        plain, captured = [], []
        for _ in range(args.repeats):  # interleaved, so drift hits both alike
            t0 = time.perf_counter()
            plain_euler(velocity, noise, M)
            t1 = time.perf_counter()
            dvac.sample(velocity, noise, M, tail=L)
            t2 = time.perf_counter()
            plain.append(t1 - t0)
            captured.append(t2 - t1)
    plain.sort()
    captured.sort()
    med_plain, med_cap = plain[len(plain) // 2], captured[len(captured) // 2]
    elem = noise.element_size()
    held = (L * B * H * D + B * H) * elem
    full = M * B * H * D * elem
    print(f"velocity MLP: {params / 1e6:.2f}M parameters; B={B} H={H} D={D} M={M} L={L}; {args.repeats} calls each")
    print(f"plain Euler   median {med_plain * 1e3:8.3f} ms")
    print(f"dvac.sample   median {med_cap * 1e3:8.3f} ms")
    print(f"time ratio (dvac.sample / plain): {med_cap / med_plain:.3f}   (target <= 1.02)")
    print(f"extra memory held: {held} bytes after return = L*B*H*D estimates + B*H variance; at most L estimates "
          f"live during the loop, plus their stacked copy at the end (all M estimates would be {full} bytes)")


if __name__ == "__main__":
    main()
