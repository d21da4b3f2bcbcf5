"""Fixed cost of the variance capture: ``dvac.sample(..., tail=L)`` + ``DVAC.decide`` vs a plain Euler loop.

Measured side by side in one run, calls interleaved, at B=8, H=16, D=7, M=10, L=5, for NumPy and torch
(CPU) and three velocity fields:

* ``trivial``: ``v = 0.5 * x`` (one array op), so the difference is the capture's fixed cost alone;
* ``MLP``: the benchmark's ~1.1M-parameter MLP (the same weights in NumPy and torch);
* ``MLP x10``: a ~11M-parameter MLP (width x ~3.2), where the fixed cost should vanish in the ratio.

For each it prints the median plain-Euler time, the median paired difference (capture + decision minus
plain, in microseconds; target <= 20 us), the A/A floor (the same difference between two identical plain
calls: what the column can resolve) and the time ratio (target <= 1.02 with the MLP). The memory line
measures (NumPy, tracemalloc) the peak bytes the capture holds beyond the plain loop, against
L*B*H*D values.

``--compare-ref REV`` also times the capture and decision of an earlier commit (``src/dvac/sampler.py`` and
``src/dvac/rule.py`` as git holds them at REV, loaded beside today's modules) in the same rounds, so the
before and after columns come from one run on one machine, and checks that both return the same bits.

``--breakdown`` times instead sample() and decide() alone and the unit costs of the NumPy and torch calls
they make at these shapes: what the fixed cost is made of.

Run: ``python benchmarks/overhead.py [--repeats 300] [--compare-ref REV] [--breakdown]``. On a shared machine the numbers
are contaminated: compare the columns of one run only.
"""

from __future__ import annotations

import os

# One BLAS thread, like the one torch thread below: NumPy's MLP matmuls would otherwise spread over both
# cores (and spin between calls), which is not the single-threaded cost this script compares.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402  (after the thread settings, which must precede NumPy's import)
import importlib.util  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
import types  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

import dvac  # noqa: E402

B, H, D, M, L = 8, 16, 7, 10, 5


def make_mlp(width: int = 700) -> torch.nn.Module:
    """(H*D + 1) * width + 2 * width^2 + width * H*D parameters: 1.1M at width 700, 11M at width 2300."""
    return torch.nn.Sequential(
        torch.nn.Linear(H * D + 1, width), torch.nn.GELU(),
        torch.nn.Linear(width, width), torch.nn.GELU(),
        torch.nn.Linear(width, width), torch.nn.GELU(),
        torch.nn.Linear(width, H * D),
    )


def torch_velocity(mlp: torch.nn.Module) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    def velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return mlp(torch.cat([x.reshape(x.shape[0], -1), t[:, None]], dim=1)).reshape(x.shape)

    return velocity


def numpy_velocity(mlp: torch.nn.Module) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The same MLP in NumPy float32 (GELU in its tanh form: the cost, not the bits, is measured here)."""
    layers = [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
              for m in mlp if isinstance(m, torch.nn.Linear)]
    from math import sqrt

    def gelu(a: np.ndarray) -> np.ndarray:
        return 0.5 * a * (1.0 + np.tanh(np.float32(sqrt(2.0 / np.pi)) * (a + np.float32(0.044715) * a**3)))

    def velocity(x: np.ndarray, t: np.ndarray) -> np.ndarray:
        h = np.concatenate([x.reshape(x.shape[0], -1), t[:, None]], axis=1)
        for i, (w, b) in enumerate(layers):
            h = h @ w + b
            if i < len(layers) - 1:
                h = gelu(h)
        return h.reshape(x.shape)

    return velocity


def plain_euler(velocity: Callable[[Any, Any], Any], noise: Any, num_steps: int, full: Callable[..., Any]) -> Any:
    """The baseline: LeRobot-style Euler integration that keeps nothing but x."""
    x, dt = noise, -1.0 / num_steps
    for i in range(num_steps):
        x = x + dt * velocity(x, full((noise.shape[0],), 1.0 - i / num_steps, dtype=noise.dtype))
    return x


def load_reference(rev: str) -> types.SimpleNamespace:
    """``sample`` and ``DVAC`` of commit ``rev``: its sampler.py and rule.py, loaded as extra modules of
    today's ``dvac`` package (their relative imports resolve to today's helpers, which they share)."""
    root = Path(__file__).resolve().parent.parent
    found = {}
    for name in ("sampler", "rule"):
        try:
            source = subprocess.run(["git", "-C", str(root), "show", f"{rev}:src/dvac/{name}.py"], check=True,
                                    capture_output=True, text=True).stdout
        except (OSError, subprocess.CalledProcessError) as err:
            raise SystemExit(f"--compare-ref {rev!r}: cannot read src/dvac/{name}.py at that commit with git "
                             f"({(getattr(err, 'stderr', '') or str(err)).strip()})") from None
        module_name = f"dvac._reference_{name}"
        module = importlib.util.module_from_spec(importlib.util.spec_from_loader(module_name, loader=None))
        module.__package__ = "dvac"
        sys.modules[module_name] = module  # dataclasses resolve their module by name
        exec(compile(source, f"{rev}:src/dvac/{name}.py", "exec"), module.__dict__)
        found[name] = module
    return types.SimpleNamespace(sample=found["sampler"].sample, DVAC=found["rule"].DVAC)


def same_bits(a: Any, b: Any) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def check_reference(velocity: Callable[[Any, Any], Any], noise: Any, ref: types.SimpleNamespace) -> None:
    """Today's sample + decide and the reference's give the same bits over a few chunks of fresh noise."""
    today, before = dvac.DVAC(alpha=2.0), ref.DVAC(alpha=2.0)
    for k in range(12):  # past the window's fill: the steady-state path too
        x0 = noise * (1.0 + 0.05 * k)
        a, b = dvac.sample(velocity, x0, M, tail=L), ref.sample(velocity, x0, M, tail=L)
        for field in ("actions", "estimates", "times", "variance"):
            assert same_bits(getattr(a, field), getattr(b, field)), f"{field} differs from the reference"
        assert same_bits(today.decide(a.variance), before.decide(b.variance)), "decisions differ"


def measure(velocity: Callable[[Any, Any], Any], noise: Any, full: Callable[..., Any], repeats: int,
            ref: types.SimpleNamespace | None = None, clock: Callable[[], float] = time.perf_counter) -> dict[str, float]:
    """Median plain time, median paired (capture + decide - plain) difference and the A/A noise floor.

    Three calls per round (plain, a second plain, captured; a fourth, the reference's capture, with ``ref``),
    in an order drawn afresh each round (seeded): the floor is the median paired difference of the two
    identical plain calls, the resolution of the difference column. A fixed rotation would not do: a call
    that always follows the same other one runs on its warm or its cold caches (measured: an A/A floor of
    -35 us and a 13 us gap between two copies of one capture, torch, trivial field, loaded machine).
    """
    rule = dvac.DVAC(alpha=2.0)

    def plain() -> None:
        plain_euler(velocity, noise, M, full)

    def captured() -> None:
        rule.decide(dvac.sample(velocity, noise, M, tail=L).variance)

    calls = [("plain", plain), ("again", plain), ("captured", captured)]
    if ref is not None:
        ref_rule = ref.DVAC(alpha=2.0)

        def reference() -> None:
            ref_rule.decide(ref.sample(velocity, noise, M, tail=L).variance)

        calls.append(("reference", reference))
    for _ in range(max(10, repeats // 10)):  # warm-up; the rules' windows fill (steady state)
        for _, fn in calls:
            fn()
    spent_all: dict[str, list[float]] = {name: [] for name, _ in calls}
    n = len(calls)
    order = np.random.default_rng(0)
    for _ in range(repeats):  # a fresh order each round: drift and cache effects hit every call alike
        for j in order.permutation(n):
            name, fn = calls[j]
            t0 = clock()
            fn()
            spent_all[name].append(clock() - t0)
    plain_s = np.asarray(spent_all["plain"])
    med_plain = float(np.median(plain_s))
    out = {"plain": med_plain, "floor": float(np.median(np.asarray(spent_all["again"]) - plain_s))}
    for name, key in (("captured", "diff"), ("reference", "ref_diff")):
        if name in spent_all:
            out[key] = float(np.median(np.asarray(spent_all[name]) - plain_s))
            out[key.replace("diff", "ratio")] = (med_plain + out[key]) / med_plain
    return out


def memory_line() -> str:
    """Peak bytes (tracemalloc, NumPy float32) held by sample(tail=L) beyond a plain Euler loop."""
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(B, H, D)).astype(np.float32)

    def velocity(x: np.ndarray, t: np.ndarray) -> np.ndarray:
        return 0.5 * x

    def peak(fn: Callable[[], Any]) -> int:
        tracemalloc.start()
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        keep = fn()
        top = tracemalloc.get_traced_memory()[1] - base
        tracemalloc.stop()
        del keep
        return top

    peak(lambda: dvac.sample(velocity, noise, M, tail=L))  # warm caches (first calls allocate lookup tables)
    plain = peak(lambda: plain_euler(velocity, noise, M, np.full))
    captured = peak(lambda: dvac.sample(velocity, noise, M, tail=L))
    unit = L * B * H * D * noise.itemsize
    return (f"memory (NumPy float32): peak {captured} bytes during sample(tail={L}) vs {plain} for the plain loop: "
            f"{captured - plain} bytes more = {(captured - plain) / unit:.2f} x L*B*H*D*4 = {unit} bytes "
            f"(all M estimates would be {M * B * H * D * noise.itemsize} bytes)")


UNIT_REPEATS = 10


def _repeated(fn: Callable[[], Any]) -> Callable[[], None]:
    def calls() -> None:
        for _ in range(UNIT_REPEATS):
            fn()

    return calls


def breakdown(repeats: int, clock: Callable[[], float]) -> None:
    """Print what the fixed cost is made of: sample() and decide() alone, and the unit costs of the calls they
    make at these shapes (trivial field), each the median over ``repeats`` rounds in a fresh order each round."""
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(B, H, D)).astype(np.float32)
    noise_t = torch.from_numpy(noise.copy())
    steps = [rng.normal(size=(B, H, D)).astype(np.float32) for _ in range(L)]
    steps_t = [torch.from_numpy(a) for a in steps]
    flat = np.concatenate(steps).reshape(L, B * H * D)
    per_dim = flat[0].reshape(B * H, D).copy()
    scratch, small, deviations = np.empty_like(steps[0]), np.empty(B * H, dtype=np.float32), np.empty_like(flat)
    window = rng.random((B, 5 * H)).astype(np.float32)
    rules = {"numpy": dvac.DVAC(alpha=2.0), "torch": dvac.DVAC(alpha=2.0)}
    variances = {"numpy": dvac.sample(lambda x, t: 0.5 * x, noise, M, tail=L).variance,
                 "torch": dvac.sample(lambda x, t: 0.5 * x, noise_t, M, tail=L).variance}
    for fw, rule in rules.items():
        for _ in range(10):  # the window fills: the steady decision is timed
            rule.decide(variances[fw])
    numpy_calls: dict[str, Callable[[], Any]] = {
        "plain Euler loop (M steps, np.full per step)": lambda: plain_euler(lambda x, t: 0.5 * x, noise, M, np.full),
        "dvac.sample(tail=L)": lambda: dvac.sample(lambda x, t: 0.5 * x, noise, M, tail=L),
        "DVAC.decide (steady)": lambda: rules["numpy"].decide(variances["numpy"]),
        "unit: np.add(a, b, out=c), (B, H, D)": _repeated(lambda: np.add(steps[0], steps[1], out=scratch)),
        "unit: np.subtract(a, b, out=c), (L, B*H*D) - (B*H*D,)": _repeated(lambda: np.subtract(flat, flat[0], out=deviations)),
        "unit: np.add.reduce over L, (L, B*H*D)": _repeated(lambda: np.add.reduce(flat, axis=0)),
        "unit: np.add.reduce over D, (B*H, D)": _repeated(lambda: np.add.reduce(per_dim, axis=1, out=small)),
        "unit: np.add.reduce over m*H, (B, m*H)": _repeated(lambda: np.add.reduce(window, axis=1)),
        "unit: np.concatenate of L (B, H, D)": _repeated(lambda: np.concatenate(steps)),
        "unit: np.full((B,), t), float32": _repeated(lambda: np.full((B,), 0.5, dtype=np.float32)),
    }
    torch_calls: dict[str, Callable[[], Any]] = {
        "plain Euler loop (M steps, torch.full per step)": lambda: plain_euler(lambda x, t: 0.5 * x, noise_t, M,
                                                                                  torch.full),
        "dvac.sample(tail=L)": lambda: dvac.sample(lambda x, t: 0.5 * x, noise_t, M, tail=L),
        "DVAC.decide (steady)": lambda: rules["torch"].decide(variances["torch"]),
        "unit: torch.stack of L (B, H, D) + .numpy()": _repeated(lambda: torch.stack(steps_t).numpy()),
        "unit: tensor.numpy()": _repeated(lambda: noise_t.numpy()),
        "unit: torch.from_numpy": _repeated(lambda: torch.from_numpy(noise)),
    }
    print(f"breakdown (B={B} H={H} D={D} M={M} L={L}, trivial field; per framework, the median of {repeats} rounds "
          f"in a fresh order; a unit is timed over {UNIT_REPEATS} calls in a row, warm: a floor of its cost in situ)")
    for framework, calls in (("NumPy", numpy_calls), ("torch", torch_calls)):
        names = list(calls)
        for _ in range(max(10, repeats // 10)):
            for name in names:
                calls[name]()
        spent: dict[str, list[float]] = {name: [] for name in names}
        order = np.random.default_rng(1)
        for _ in range(repeats):
            for j in order.permutation(len(names)):
                t0 = clock()
                calls[names[j]]()
                spent[names[j]].append(clock() - t0)
        for name in names:
            per_call = np.median(spent[name]) / (UNIT_REPEATS if name.startswith("unit") else 1)
            print(f"  {framework:5s} {name:56s} {per_call * 1e6:8.2f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=300, help="timed calls per method and case (default 300)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--compare-ref", metavar="REV", default=None,
                        help="also time the capture + decision of git commit REV, side by side (e.g. main)")
    parser.add_argument("--cases", default="trivial,MLP,MLP x10",
                        help="comma-separated velocity fields to time (default all: trivial,MLP,MLP x10)")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="wall: time.perf_counter (default; on a quiet machine); cpu: time.process_time, this "
                             "process's CPU time, which a machine loaded by others inflates less (it still "
                             "shares caches and memory bandwidth with them)")
    parser.add_argument("--breakdown", action="store_true",
                        help="instead: time sample() and decide() alone and the unit costs of the calls they make")
    args = parser.parse_args()
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.breakdown:
        torch.set_num_threads(args.threads)
        with torch.inference_mode():
            breakdown(args.repeats, clock)
        return
    before_code = None if args.compare_ref is None else load_reference(args.compare_ref)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    widths = {"trivial": None, "MLP": 700, "MLP x10": 2300}
    cases = [c.strip() for c in args.cases.split(",")]
    if not cases or any(c not in widths for c in cases):
        parser.error(f"--cases must name some of {sorted(widths)}, got --cases {args.cases!r}")
    models = {}
    for name, width in widths.items():  # built in this order whatever is timed: the same weights each run
        model = None if width is None else make_mlp(width).eval()
        if name in cases:
            models[name] = model
    rng = np.random.default_rng(0)
    noise_np = rng.normal(size=(B, H, D)).astype(np.float32)
    noise_t = torch.from_numpy(noise_np.copy())
    print(f"B={B} H={H} D={D} M={M} L={L}; {args.repeats} interleaved calls per case; torch threads {args.threads}; "
          f"{args.clock} clock; "
          "difference = median of paired (sample + decide) - plain"
          + ("" if before_code is None else f"; 'before' = the same at commit {args.compare_ref}"))
    with torch.inference_mode():
        for name, mlp in models.items():
            params = 0 if mlp is None else sum(p.numel() for p in mlp.parameters())
            for framework in ("numpy", "torch"):
                if framework == "numpy":
                    velocity = (lambda x, t: 0.5 * x) if mlp is None else numpy_velocity(mlp)
                    noise, full = noise_np, np.full
                else:
                    velocity = (lambda x, t: 0.5 * x) if mlp is None else torch_velocity(mlp)
                    noise, full = noise_t, torch.full
                ref = plain_euler(velocity, noise, M, full)
                got = dvac.sample(velocity, noise, M, tail=L).actions
                assert np.array_equal(np.asarray(ref), np.asarray(got)), "dvac.sample must return the plain chunk"
                if before_code is not None:
                    check_reference(velocity, noise, before_code)
                m = measure(velocity, noise, full, args.repeats, before_code, clock)
                before = "" if before_code is None else (f"; before {m['ref_diff'] * 1e6:+7.1f} us, "
                                                 f"ratio {m['ref_ratio']:.3f}")
                print(f"  {name:8s} ({params / 1e6:5.2f}M) {framework:5s}: plain {m['plain'] * 1e6:9.1f} us, "
                      f"capture + decide {m['diff'] * 1e6:+7.1f} us (target <= 20; A/A floor {m['floor'] * 1e6:+6.1f}), "
                      f"ratio {m['ratio']:.3f}"
                      + ("   (target <= 1.02)" if name == "MLP" else "") + before)
    print(memory_line())


if __name__ == "__main__":
    main()
