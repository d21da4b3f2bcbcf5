"""CPU time of one evaluation policy call by its number of rows: full 8-row passes (A) vs compute blocks (B).

:class:`~dvac.bench.policy.FlowChunkPolicy` with ``batch_block=8`` used to run every call on padded passes of
8 rows; it now runs a call's leftover rows on passes of ``compute_block`` rows where that gives the same bits
(4 on the 2-core machine). Both sides run the benchmark's architecture (random weights, M = 10, L = 5, one
torch thread) on the same inputs, interleaved call by call (A, B, A, B, ...) so that a loaded machine slows
both alike; the median CPU time (``time.process_time``) of each side is printed per row count, and every
B output is checked bit for bit against A's.

Run: ``python benchmarks/policy_blocks.py [--calls 20] [--rows 1 2 3 4 5 8]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from dvac.bench.policy import FlowChunkPolicy, FlowPolicy, PolicyConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=20, help="calls per side and row count (default 20)")
    parser.add_argument("--rows", type=int, nargs="+", default=[1, 2, 3, 4, 5, 8])
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = FlowPolicy(PolicyConfig(obs_dim=39, action_dim=4))
    for p in model.parameters():  # nonzero output layers, so every output depends on every input
        torch.nn.init.normal_(p, std=0.05)
    a = FlowChunkPolicy(model, num_steps=10, tail=5, batch_block=8)
    a._compute_block = (torch.get_num_threads(), 8)  # A: the full 8-row passes
    b = FlowChunkPolicy(model, num_steps=10, tail=5, batch_block=8)
    t0 = time.process_time()
    block = b.compute_block
    print(f"compute_block {block} (probe {time.process_time() - t0:.2f} s CPU); median CPU ms per call, "
          f"{args.calls} interleaved calls per side")
    rng = np.random.default_rng(0)
    for rows in args.rows:
        obs = rng.normal(size=(rows, 39)).astype(np.float32)
        noise = rng.normal(size=(rows, 16, 4)).astype(np.float32)
        times: dict[str, list[float]] = {"A": [], "B": []}
        for _ in range(args.calls):
            for side, policy in (("A", a), ("B", b)):
                t0 = time.process_time()
                out = policy.predict_chunk(obs, noise=noise)
                times[side].append(time.process_time() - t0)
                if side == "A":
                    ref = out
                elif out.actions.tobytes() != ref.actions.tobytes() or out.variance.tobytes() != ref.variance.tobytes():
                    raise SystemExit(f"{rows} rows: B's output differs from A's")
        ma, mb = (1000 * statistics.median(times[s]) for s in ("A", "B"))
        print(f"  {rows} row(s): A (8-row passes) {ma:7.2f} ms, B (compute blocks) {mb:7.2f} ms, B / A {mb / ma:.3f}; "
              "outputs identical", flush=True)


if __name__ == "__main__":
    main()
