"""Observation-bound runtime and tightness at 10, 25, 50 and 100 px, beside the paper's Table.

    python verify/bench_observation.py     # writes results/observation_runtime.{json,md}
                                           # and results/observation_bounds_<env>_100px.png
    python verify/bench_observation.py --base 55cca63   # the commit to compare with (default)

Same run, before and after (100 px): the base commit's tree is exported with `git archive`
into a temporary folder and a worker subprocess times the 100 px bounds of every mode on it
and on this checkout in turn (`--rounds` times each, the order swapped every round; best per
side), so both sides see the same machine load. Each worker computes every bound once before
it times any.

Boxes (velocities fixed): Pendulum theta in [40, 45] deg; Acrobot theta1 in [45, 50] deg and
theta2 in [10, 13] deg (the paper's example); CartPole x in [-0.1, 0.1] and theta in [-3, 3]
deg. For each environment and size, one step's observation bounds are timed (best of
--repeat runs after a warm-up) in the default `state` mode and, in the same run, in the
paper's `mu` route (`paper`), in `joint` mode and as plain interval bounds (`ibp`).

`mean_width` is the mean over pixels (and RGB) of upper minus lower, evaluated at sampled
states of the box; `sampled_range` is the mean over pixels of max - min over those samples.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

d2r = math.radians
SIZES = (10, 25, 50, 100)
BOXES = {
    "Pendulum": ("pendulum", [d2r(40), 0.0], [d2r(45), 0.0]),
    "CartPole": ("cartpole", [-0.1, 0.0, d2r(-3), 0.0], [0.1, 0.0, d2r(3), 0.0]),
    "Acrobot": ("acrobot", [d2r(45), d2r(10), 0.0, 0.0], [d2r(50), d2r(13), 0.0, 0.0]),
}
PAPER_SECONDS = {  # the paper's Table (i9 CPU with an RTX 4090), seconds per observation bound
    "Pendulum": {10: 0.12, 25: 0.36, 50: 1.13, 100: 4.32},
    "CartPole": {10: 2.48, 25: 4.83, 50: 5.96, 100: 17.28},
    "Acrobot": {10: 2.34, 25: 4.92, 50: 6.03, 100: 26.20},
}


def worker(repeat: int) -> None:
    """Seconds of the 100 px bounds per env and mode with the certgym found on sys.path
    (best of `repeat` after a warm-up), printed as JSON."""
    from certgym.bounds import Box
    from certgym.perception import OBSERVATION_MODES, observation_bounds
    from certgym.scene import make_scene
    from certgym.utils import timed

    jobs = {env: (make_scene(name, 100), Box(lo, hi)) for env, (name, lo, hi) in BOXES.items()}
    # One pass over every bound before any timing: the first large allocations of a fresh
    # process (page faults, malloc's thresholds settling) would otherwise land on whichever
    # env is timed first.
    for scene, box in jobs.values():
        for m in OBSERVATION_MODES:
            observation_bounds(scene, box, mode=m)
    out = {}
    for env, (scene, box) in jobs.items():
        out[env] = {
            m: timed(lambda m=m, s=scene, b=box: observation_bounds(s, b, mode=m), repeat=repeat)
            for m in OBSERVATION_MODES
        }
    print(json.dumps(out))


# glibc malloc pinned: no mmap per large block and no trimming, so freed memory is reused
# instead of being page-faulted in again. With the default settings a 100 px bound spends a
# varying share of its time in page faults (malloc's mmap threshold adapts to the history of
# the process), which spreads one process's timings by 20-40%.
PINNED_MALLOC = {
    "MALLOC_MMAP_THRESHOLD_": str(2**30),
    "MALLOC_TRIM_THRESHOLD_": str(2**40),
    "MALLOC_TOP_PAD_": str(2**28),
}


def compare(base: str, rounds: int, repeat: int, extra_env: dict | None = None) -> dict:
    """{"base": {env: {mode: s}}, "now": ...}: best of `rounds` interleaved worker runs, with
    `extra_env` in the workers' environment."""
    best: dict = {"base": {}, "now": {}}
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", base], capture_output=True, check=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        order = (("base", Path(tmp)), ("now", ROOT))
        for r in range(rounds):
            for side, root in order if r % 2 == 0 else order[::-1]:
                with tempfile.TemporaryDirectory() as cwd:
                    res = subprocess.run(
                        [sys.executable, str(Path(__file__).resolve()), "--worker"]
                        + ["--repeat", str(repeat)],
                        cwd=cwd,
                        env=dict(os.environ, PYTHONPATH=str(root), **(extra_env or {})),
                        capture_output=True,
                        text=True,
                        check=True,
                    )
                got = json.loads(res.stdout.strip().splitlines()[-1])
                for env, modes in got.items():
                    mine = best[side].setdefault(env, {})
                    for m, sec in modes.items():
                        mine[m] = min(sec, mine.get(m, math.inf))
            print(f"comparison round {r + 1}/{rounds} done", file=sys.stderr)
    return best


def measure(scene, box, mode, z, repeat):
    from certgym.perception import observation_bounds
    from certgym.utils import timed

    seconds = timed(lambda: observation_bounds(scene, box, mode=mode), repeat=repeat)
    b = observation_bounds(scene, box, mode=mode)
    widths = []
    for k in range(0, z.shape[1], 250):
        lo, hi = b.evaluate(z[:, k : k + 250])
        widths.append((hi - lo).mean().item())
    return seconds, sum(widths) / len(widths)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--out", default="results")
    parser.add_argument("--base", default="55cca63", help="commit to compare with; 'none' skips")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker(args.repeat)
        return
    import torch

    from certgym.bounds import Box
    from certgym.perception import OBSERVATION_MODES as MODES
    from certgym.perception import observation_bounds
    from certgym.plotting import observation_bounds_figure, save_figure
    from certgym.scene import make_scene, render
    from certgym.utils import machine_info, progress

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table: dict = {}
    jobs = [(env, size) for env in BOXES for size in SIZES]
    for env, size in progress(jobs, desc="observation bounds"):
        name, lo, hi = BOXES[env]
        scene = make_scene(name, size)
        box = Box(lo, hi)
        z = box.sample(args.samples, generator=torch.Generator().manual_seed(0))
        img = render(scene, z[0]).image
        sampled = (img.amax(0) - img.amin(0)).mean().item()
        row = {}
        for mode in MODES:
            s, w = measure(scene, box, mode, z, args.repeat)
            row[mode] = {"seconds": s, "mean_width": w}
        table.setdefault(env, {})[str(size)] = {
            "seconds": row["state"]["seconds"],
            "mean_width": row["state"]["mean_width"],
            "sampled_range": sampled,
            "mode": "state",
            "paper_seconds_table": PAPER_SECONDS[env][size],
            "speedup_vs_paper_table": PAPER_SECONDS[env][size] / row["state"]["seconds"],
            "modes": row,
        }
        print(
            f"{env:9s} {size:3d}px  state {row['state']['seconds']:.4f}s  width "
            + "  ".join(f"{m} {row[m]['mean_width']:.5f}" for m in MODES)
            + f"  sampled {sampled:.5f}"
        )
    cmps = {}
    if args.base != "none":
        for alloc, extra in (("default", None), ("pinned", PINNED_MALLOC)):
            cmps[alloc] = compare(args.base, args.rounds, args.repeat, extra)
        table["base_comparison"] = {
            "base": args.base,
            "rounds": args.rounds,
            "pinned_malloc": PINNED_MALLOC,
            **cmps,
        }
    (out / "observation_runtime.json").write_text(json.dumps(table, indent=2) + "\n")

    head = " | ".join(f"{s} px" for s in SIZES)
    lines = [
        "# Observation bounds: runtime and tightness",
        "",
        "One step's pixel-wise linear bounds on the whole observation (every entity, blended), for",
        "the paper's boxes (velocities fixed). Seconds are best of "
        f"{args.repeat} runs after a warm-up; widths",
        f"are evaluated at {args.samples} sampled states of the box. Reproduce: "
        "`python verify/bench_observation.py`.",
        "",
        f"Machine: {machine_info()}. The paper's figures are from an i9 CPU with an RTX 4090.",
        "",
        "## Seconds per observation bound: certgym (`state` mode) / the paper's Table",
        "",
        f"| env | {head} |",
        "|---|" + "---|" * len(SIZES),
    ]
    for env in BOXES:
        cells = []
        for s in SIZES:
            r = table[env][str(s)]
            speedup = r["speedup_vs_paper_table"]
            cells.append(f"{r['seconds']:.4f} / {r['paper_seconds_table']:.2f} ({speedup:.0f}x)")
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    ok = all(table[env]["100"]["speedup_vs_paper_table"] >= 100 for env in BOXES)
    lines += [
        "",
        f"Goal (at 100 px, at least 100x faster than the paper in the default mode): "
        f"{'met' if ok else 'NOT met'} on this machine.",
        "",
        "## Tightness and the other modes (same run)",
        "",
        "Mean width = mean over pixels of upper - lower at sampled states; the sampled range is",
        "the mean over pixels of max - min of the true render over the same samples.",
        "",
        "| env | px | state: s / width | paper (mu): s / width | joint: s / width "
        "| IBP: s / width | sampled range |",
        "|---|---|---|---|---|---|---|",
    ]
    for env in BOXES:
        for s in SIZES:
            r = table[env][str(s)]
            m = r["modes"]
            cells = " | ".join(f"{m[k]['seconds']:.4f} / {m[k]['mean_width']:.5f}" for k in MODES)
            lines.append(f"| {env} | {s} | {cells} | {r['sampled_range']:.5f} |")
    if cmps:
        pinned = ", ".join(f"{k}={v}" for k, v in PINNED_MALLOC.items())
        lines += [
            "",
            f"## 100 px: this checkout beside commit `{args.base}` (same run)",
            "",
            "Seconds per 100 px observation bound, best of "
            f"{args.repeat} timings per worker run and of {args.rounds} worker runs per side,",
            "the two sides alternating (see the script's docstring). Base: before directed",
            "rounding (issue 10); now: with it. Each comparison runs twice: with glibc malloc's",
            "default settings (as a user runs it), and with it pinned",
            f"(`{pinned}`), which stops",
            "the page faults of re-allocated large blocks. Those page faults make a process's",
            "timings spread by 20-40% with the default settings, so the pinned columns show",
            "what the arithmetic itself costs.",
            "",
            "| env | mode | base (s) | now (s) | now / base | pinned: base (s) | pinned: now (s) "
            "| pinned: now / base |",
            "|---|---|---|---|---|---|---|---|",
        ]
        worst = {alloc: 0.0 for alloc in cmps}
        for env in BOXES:
            for m in MODES:
                cells = []
                for alloc, cmp in cmps.items():
                    b, n = cmp["base"][env][m], cmp["now"][env][m]
                    if m == "state":
                        worst[alloc] = max(worst[alloc], n / b)
                    cells.append(f"{b:.4f} | {n:.4f} | {n / b:.2f}")
                lines.append(f"| {env} | {m} | " + " | ".join(cells) + " |")
        verdict = {k: "met" if v <= 1.10 else "NOT met" for k, v in worst.items()}
        lines += [
            "",
            "Default (`state`) mode at 100 px, worst now / base (goal: at most 1.10): "
            f"{worst['default']:.2f} with the default malloc ({verdict['default']}), "
            f"{worst['pinned']:.2f} with it pinned ({verdict['pinned']}), on this machine.",
        ]
    (out / "observation_runtime.md").write_text("\n".join(lines) + "\n")

    for env in ("Acrobot", "CartPole"):
        name, lo, hi = BOXES[env]
        scene = make_scene(name, 100)
        box = Box(lo, hi)
        b = observation_bounds(scene, box)
        z = box.centre[0]
        fig = observation_bounds_figure(b, z, title=f"{env} at 100 px: bounds at the box centre")
        save_figure(fig, out / f"observation_bounds_{name}_100px.png")
    print(f"wrote {out / 'observation_runtime.json'}, {out / 'observation_runtime.md'} and figures")


if __name__ == "__main__":
    main()
