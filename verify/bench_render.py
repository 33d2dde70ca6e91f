"""Rendering speed: ms per image for batches of 1024 states, beside Gymnasium's own `step`.

    python verify/bench_render.py            # writes results/render_speed.md

For each built-in environment and image size, the batch is rendered exactly as the wrapper
observes it (float32 output with the velocity components appended). In the same run, one
call of the plain Gymnasium environment's `step` is timed (mean over 20 000 calls), so the two
columns come from the same machine and the same moment. Goal: at most 0.2 ms per image at
100 px, so rendering never dominates PPO training.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import certgym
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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="results/render_speed.md")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for name, gid in certgym.envs.GYM_ID.items():
        gms = step_ms(gid)
        per = []
        for size in SIZES:
            env = certgym.make_env(name, image_size=size)
            states = rng.uniform(-1, 1, (BATCH, len(SPREAD[name]))) * SPREAD[name]
            per.append(
                timed(lambda env=env, states=states: env.observe(states), repeat=args.repeat)
                / BATCH
                * 1e3
            )
        rows.append((gid, per, gms))
        print(
            gid,
            " ".join(f"{s}px {p:.4f} ms" for s, p in zip(SIZES, per, strict=True)),
            f"step {gms:.4f} ms",
        )
    head = " | ".join(f"{s} px" for s in SIZES)
    lines = [
        "# Rendering speed",
        "",
        f"Milliseconds per image, rendering batches of {BATCH} random states exactly as the",
        "wrapper observes them (float32, velocities appended), best of "
        f"{args.repeat} runs. `Gymnasium step` is",
        "one call of the plain environment's `step` (mean of 20 000 calls), measured in the same",
        "run.",
        "",
        f"Machine: {machine_info()}",
        "",
        f"| env | {head} | Gymnasium step | 100 px image / step |",
        "|---|" + "---|" * len(SIZES) + "---|---|",
    ]
    for gid, per, gms in rows:
        cells = " | ".join(f"{p:.4f}" for p in per)
        lines.append(f"| {gid} | {cells} | {gms:.4f} | {per[-1] / gms:.1f}x |")
    ok = all(per[-1] <= 0.2 for _, per, _ in rows)
    lines += [
        "",
        f"Goal (at most 0.2 ms per image at 100 px): {'met' if ok else 'NOT met'} on this machine.",
        "",
        "Reproduce: `python verify/bench_render.py`.",
    ]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
