"""Rendering speed: ms per image, in batches of 1024 states and one state per call, beside
Gymnasium's own `step`.

    python verify/bench_render.py            # writes results/render_speed.md

For each built-in environment and image size, images are rendered exactly as the wrapper
observes them (float32), by `certgym.scene.render` (the definition the bounds bound) and by
`certgym.scene.Renderer` (the same images bit for bit, what the wrapper and the VecEnv call):
in batches of 1024 random states (best of --repeat runs, per image), and one state per call
(median of 300 calls, what one wrapped `step` pays). In the same run, one call of the plain
Gymnasium environment's `step` is timed (mean over 20 000 calls). Goals: at most 0.2 ms per
image at 100 px in batches, and one image per call well under 1 ms at 100 px.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import certgym
from certgym.scene import Renderer, make_scene, render
from certgym.utils import machine_info, timed

SIZES = (10, 25, 50, 100)
BATCH = 1024
# Plausible state spreads (Gymnasium's state vector order) for the benchmark batches.
SPREAD = {
    "cartpole": [2.0, 1.0, 0.2, 1.0],
    "pendulum": [3.14, 4.0],
    "acrobot": [3.14, 3.14, 4.0, 8.0],
}


def step_ms(gym_id: str, n: int = 20_000) -> float:
    env = gym.make(gym_id).unwrapped
    env.reset(seed=0)
    actions = [env.action_space.sample() for _ in range(1000)]
    t = time.perf_counter()
    for i in range(n):
        if env.step(actions[i % 1000])[2]:
            env.reset()
    return (time.perf_counter() - t) / n * 1e3


def one_at_a_time_ms(fn, states) -> float:
    """Median ms of `fn(state)` over the states, one per call (after one warm-up call); the
    median, so that other work on a shared machine moves it little."""
    fn(states[:1])
    times = []
    for k in range(len(states)):
        t = time.perf_counter()
        fn(states[k : k + 1])
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="results/render_speed.md")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for name, gid in certgym.envs.GYM_ID.items():
        gms = step_ms(gid)
        cells = {}
        for size in SIZES:
            scene = make_scene(name, size)
            fast = Renderer(scene)
            states = rng.uniform(-1, 1, (BATCH, len(SPREAD[name]))) * SPREAD[name]
            tensor = torch.as_tensor(states)

            def reference(x, scene=scene):
                return render(scene, torch.as_tensor(x), dtype=torch.float32)

            cells[size] = (
                timed(lambda s=scene, t=tensor: reference(t, s), repeat=args.repeat) / BATCH * 1e3,
                timed(lambda f=fast, x=states: f.render(x), repeat=args.repeat) / BATCH * 1e3,
                one_at_a_time_ms(reference, states[:300]),
                one_at_a_time_ms(fast.render, states[:300]),
            )
        rows.append((gid, cells, gms))
        print(
            gid,
            " ".join(f"{s}px {c[1]:.4f}/{c[3]:.4f} ms" for s, c in cells.items()),
            f"step {gms:.4f} ms",
            flush=True,
        )
    head = " | ".join(f"{s} px" for s in SIZES)
    lines = [
        "# Rendering speed",
        "",
        "Milliseconds per image, rendered exactly as the wrapper observes them (float32), by",
        "`certgym.scene.render` (the definition the bounds bound) and by `certgym.scene.Renderer`",
        "(the same images bit for bit; what the wrapper and `BatchedVecEnv` call). `Gymnasium",
        "step` is one call of the plain environment's `step` (mean of 20 000 calls), measured in",
        "the same run.",
        "",
        f"Machine: {machine_info()}; load average {os.getloadavg()[0]:.1f} at the end",
        "",
        f"## Batches of {BATCH} random states (best of {args.repeat} runs, per image)",
        "",
        f"| env | renderer | {head} | Gymnasium step |",
        "|---|---|" + "---|" * len(SIZES) + "---|",
    ]
    for gid, cells, gms in rows:
        for k, label in ((0, "render"), (1, "Renderer")):
            vals = " | ".join(f"{cells[s][k]:.4f}" for s in SIZES)
            lines.append(f"| {gid} | {label} | {vals} | {gms:.4f} |")
    lines += [
        "",
        "## One state per call (median of 300 calls): what one wrapped `step` pays",
        "",
        f"| env | renderer | {head} |",
        "|---|---|" + "---|" * len(SIZES),
    ]
    for gid, cells, _ in rows:
        for k, label in ((2, "render"), (3, "Renderer")):
            vals = " | ".join(f"{cells[s][k]:.4f}" for s in SIZES)
            lines.append(f"| {gid} | {label} | {vals} |")
    batch_ok = all(cells[100][1] <= 0.2 for _, cells, _ in rows)
    one_ok = all(cells[100][3] <= 1.0 for _, cells, _ in rows)
    lines += [
        "",
        f"Goal, at most 0.2 ms per image at 100 px in batches (Renderer): "
        f"{'met' if batch_ok else 'NOT met'} on this machine.",
        f"Goal, one image per call at most 1 ms at 100 px (Renderer): "
        f"{'met' if one_ok else 'NOT met'} on this machine.",
        "",
        "Reproduce: `python verify/bench_render.py`.",
    ]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
