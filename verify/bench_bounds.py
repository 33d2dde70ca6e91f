"""Bound-engine throughput: ns per element per op for 10^6 elements.

    python verify/bench_bounds.py            # writes results/bounds_throughput.md

Each op is applied to LinearBounds of 10^6 elements over a 2-variable box (the linear part and
its interval), to an Interval of the same size (interval arithmetic alone), and, in the same
run, plain torch evaluates the same op on 10^6 float64 values. Best of 3 runs each.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from certgym.bounds import DTYPE, Box, LinearBounds, ops
from certgym.utils import machine_info, timed

N = 1_000_000

OPS = {
    "add": (lambda a, b: a + b, lambda a, b: a + b),
    "scale": (lambda a, b: a * 2.5, lambda a, b: a * 2.5),
    "mul (McCormick)": (lambda a, b: a * b, lambda a, b: a * b),
    "div": (lambda a, b: a / (ops.square(b) + 1.0), lambda a, b: a / (b * b + 1.0)),
    "square": (lambda a, b: ops.square(a), lambda a, b: torch.square(a)),
    "reciprocal": (
        lambda a, b: ops.reciprocal(ops.square(a) + 0.5),
        lambda a, b: 1.0 / (a * a + 0.5),
    ),
    "sin": (lambda a, b: ops.sin(a), lambda a, b: torch.sin(a)),
    "cos": (lambda a, b: ops.cos(a), lambda a, b: torch.cos(a)),
    "tanh": (lambda a, b: ops.tanh(a), lambda a, b: torch.tanh(a)),
    "sigmoid": (lambda a, b: ops.sigmoid(a), lambda a, b: torch.sigmoid(a)),
    "relu": (lambda a, b: ops.relu(a), lambda a, b: torch.relu(a)),
    "clamp": (lambda a, b: ops.clamp(a, -0.5, 0.5), lambda a, b: a.clamp(-0.5, 0.5)),
    "abs": (lambda a, b: ops.abs(a), lambda a, b: a.abs()),
    "f32": (lambda a, b: ops.f32(a), lambda a, b: a.float().double()),
}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="results/bounds_throughput.md")
    args = parser.parse_args(argv)
    g = torch.Generator().manual_seed(0)
    box = Box([-0.3, -0.2], [0.3, 0.2])

    def inputs():
        A = torch.randn(1, N, 2, generator=g, dtype=DTYPE)
        b = torch.randn(1, N, generator=g, dtype=DTYPE)
        return LinearBounds(A, b - 0.05, A, b + 0.05, box)

    x, y = inputs(), inputs()
    ix, iy = x.interval(), y.interval()
    tx = 0.5 * (x.lo + x.hi)[0]
    ty = 0.5 * (y.lo + y.hi)[0]
    rows = []
    for name, (bounded, plain) in OPS.items():
        t_lin = timed(lambda b=bounded: b(x, y))
        t_ibp = timed(lambda b=bounded: b(ix, iy))
        t_torch = timed(lambda p=plain: p(tx, ty))
        rows.append((name, t_lin, t_ibp, t_torch))
        print(
            f"{name:16s} linear {t_lin / N * 1e9:8.1f} ns  interval {t_ibp / N * 1e9:8.1f} ns  "
            f"torch {t_torch / N * 1e9:6.2f} ns"
        )
    lines = [
        "# Bound-engine throughput",
        "",
        f"Nanoseconds per element, ops applied to {N:,} elements (float64). `LinearBounds`: linear",
        "bounds over a 2-variable box with their interval; `Interval`: interval arithmetic only;",
        "`torch`: the plain op on values, measured in the same run. Best of 3 runs.",
        "",
        f"Machine: {machine_info()}",
        "",
        "| op | LinearBounds (ns) | Interval (ns) | torch (ns) | LinearBounds / torch |",
        "|---|---|---|---|---|",
    ]
    for name, a, b, c in rows:
        lines.append(
            f"| {name} | {a / N * 1e9:.1f} | {b / N * 1e9:.1f} | {c / N * 1e9:.2f} | {a / c:.0f}x |"
        )
    lines += ["", "Reproduce: `python verify/bench_bounds.py`."]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
