"""Bound-engine throughput: ns per element per op for 10^6 elements, this commit beside a base.

    python verify/bench_bounds.py                  # writes results/bounds_throughput.md
    python verify/bench_bounds.py --base 55cca63   # the commit to compare with (default)

Each op is applied to LinearBounds of 10^6 elements over a 2-variable box (the linear part and
its interval), to an Interval of the same size (interval arithmetic alone), and plain torch
evaluates the same op on 10^6 float64 values. Best of 3 runs each.

Same run, before and after: the base commit's tree is exported (`git archive`) into a
temporary folder, and this script runs itself as a worker subprocess, alternately on the base
tree and on this checkout (`--rounds` times each, the order swapped every round); the table
keeps each side's best round. Both sides time the same ops with the same script.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
N = 1_000_000
SUMMARY = ("add", "mul (McCormick)", "sin", "tanh", "relu")  # the ops the goal is stated on


def _ops():
    import torch

    from certgym.bounds import ops

    return {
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


def worker(clock: str, threads: int) -> None:
    """Time every op with the certgym found on sys.path; print {op: [linear, interval, torch]}
    in ns per element as JSON. `clock`: "wall" (perf_counter) or "cpu" (process time, which a
    loaded machine disturbs less; use with threads=1, as idle OpenMP threads spin)."""
    import time

    import torch

    from certgym.bounds import DTYPE, Box, LinearBounds

    if threads > 0:
        torch.set_num_threads(threads)
    now = time.perf_counter if clock == "wall" else time.process_time

    def timed(fn, repeat=3, warmup=1):
        for _ in range(warmup):
            fn()
        best = float("inf")
        for _ in range(repeat):
            t = now()
            fn()
            best = min(best, now() - t)
        return best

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
    out = {}
    for name, (bounded, plain) in _ops().items():
        t_lin = timed(lambda b=bounded: b(x, y))
        t_ibp = timed(lambda b=bounded: b(ix, iy))
        t_torch = timed(lambda p=plain: p(tx, ty))
        out[name] = [t / N * 1e9 for t in (t_lin, t_ibp, t_torch)]
    print(json.dumps(out))


def _run(code_root: Path, clock: str, threads: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(code_root))
    with tempfile.TemporaryDirectory() as cwd:  # so that nothing else is importable
        res = subprocess.run(
            [sys.executable, str(Path(__file__).resolve()), "--worker"]
            + ["--clock", clock, "--threads", str(threads)],
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
    return json.loads(res.stdout.strip().splitlines()[-1])


def export(commit: str, dest: Path) -> None:
    """The tree of `commit` of this repository, written into `dest` (no git state changes)."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", commit], capture_output=True, check=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="results/bounds_throughput.md")
    parser.add_argument("--base", default="55cca63", help="commit to compare with")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker(args.clock, args.threads)
        return
    from certgym.utils import machine_info

    best: dict = {"base": {}, "now": {}}
    with tempfile.TemporaryDirectory() as tmp:
        base_root = Path(tmp)
        export(args.base, base_root)
        for r in range(args.rounds):
            order = (("base", base_root), ("now", ROOT))
            for side, root in order if r % 2 == 0 else order[::-1]:
                got = _run(root, args.clock, args.threads)
                for op, vals in got.items():
                    prev = best[side].get(op)
                    if prev is not None:
                        vals = [min(a, b) for a, b in zip(prev, vals, strict=True)]
                    best[side][op] = vals
            print(f"round {r + 1}/{args.rounds} done", file=sys.stderr)
    base, now = best["base"], best["now"]
    rows = []
    for op in now:
        b, n = base[op], now[op]
        rows.append((op, b, n))
        print(f"{op:16s} linear {b[0]:8.1f} -> {n[0]:8.1f} ns ({n[0] / b[0]:.2f}x)")
    ratios = [now[op][0] / base[op][0] for op in SUMMARY]
    worst = max(ratios)
    lines = [
        "# Bound-engine throughput",
        "",
        f"Nanoseconds per element, ops applied to {N:,} elements (float64). `LinearBounds`: linear",
        "bounds over a 2-variable box with their interval; `Interval`: interval arithmetic only;",
        "`torch`: the plain op on values. Best of 3 timings per worker run, best of "
        f"{args.rounds} worker runs",
        f"per side. **Base** is commit `{args.base}` (before directed rounding), **now** this",
        "checkout, measured in the same run: the script exports the base tree with `git archive`",
        "and runs itself as a subprocess on each tree in turn, alternating the order every round.",
        "",
        f"Machine: {machine_info()}. Clock: {args.clock} time"
        + (f", torch with {args.threads} thread(s) in the workers" if args.threads else "")
        + ".",
        "",
        "| op | LinearBounds base (ns) | LinearBounds now (ns) | now / base | Interval base (ns) "
        "| Interval now (ns) | torch (ns) | LinearBounds / torch |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for op, b, n in rows:
        lines.append(
            f"| {op} | {b[0]:.1f} | {n[0]:.1f} | {n[0] / b[0]:.2f} | {b[1]:.1f} | {n[1]:.1f} "
            f"| {n[2]:.2f} | {n[0] / n[2]:.0f}x |"
        )
    lines += [
        "",
        "Directed rounding (issue 10) on the five ops the goal names ("
        + ", ".join(SUMMARY)
        + "): LinearBounds now / base = "
        + ", ".join(f"{r:.2f}" for r in ratios)
        + f"; worst {worst:.2f} (goal: at most 1.15): {'met' if worst <= 1.15 else 'NOT met'}"
        " on this machine.",
        "",
        "Reproduce: `python verify/bench_bounds.py --base "
        + f"{args.base} --rounds {args.rounds} --clock {args.clock}"
        + (f" --threads {args.threads}" if args.threads else "")
        + "`.",
    ]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
