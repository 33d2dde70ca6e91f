"""The sampled soundness check's speed: this checkout against a base commit, in one run.

    python verify/bench_sampling.py [--base 55cca63]      # writes results/sampling_speed.md
    python verify/bench_sampling.py --env pendulum        # results/sampling_speed_pendulum.md

The main command's sampled check (`python verify/verify.py env=cartpole`: the shipped CartPole
25 px policy, 2000 trajectories, T = 10, from the paper's box; `--env` takes another built-in
env's shipped 25 px policy and paper's box, from conf/env) rolls the real closed loop: the
wrapper's renderer, the SB3 policy and Gymnasium's step. This script times exactly that stage
(`simulate`) with this checkout's code and with the base commit's (its tree extracted with `git
archive` into a temporary folder), each in its own subprocess, alternating, best of `--repeat`.
Both runs use the same samples, and the final states are compared (they must agree).

`--app N` also runs the main command itself N times in each tree, alternating (each tree's
own `python verify/verify.py env=...`, with its own shipped policy and settings), and reports
the sampling stage's seconds that the command records (`timings_s.sampling` in reach.json):
the stage as a user meets it, cold, in the app's process.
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

# runs inside a subprocess whose sys.path starts with one code tree
WORKER = r"""
import json, sys, time
import numpy as np, torch
torch.set_num_threads(int(sys.argv[2]))
from stable_baselines3 import PPO
from certgym.envs import make_env
try:  # this checkout
    from certgym.reach.check import simulate
    from certgym.reach.step import Deployed as Pol
    from certgym.dynamics import get_system
except ImportError:  # the base commit: certgym/reach.py
    from certgym.reach import simulate, _Policy as Pol
    from certgym.dynamics import get_system
model = PPO.load(sys.argv[1], device="cpu")
name, lo, hi = json.loads(sys.argv[3])
env = make_env(name, image_size=25)
system = get_system(name)
rng = np.random.default_rng(0)
lo, hi = np.array(lo), np.array(hi)
x0 = lo + rng.random((2000, lo.size)) * (hi - lo)
pol = Pol(model, None)
try:  # the main command's set-up and run keep freed memory in the process (this checkout)
    from certgym.utils import kept_heap
except ImportError:  # the base commit had no such block
    from contextlib import nullcontext as kept_heap
simulate(pol, system, env, x0[:50], 2, np.random.default_rng(1))  # warm-up
with kept_heap():
    t = time.perf_counter()
    out = simulate(pol, system, env, x0, 10, np.random.default_rng(1))
    dt = time.perf_counter() - t
print(json.dumps({"seconds": dt, "final": out[-1].tolist()}))
"""


def _python(tree: Path, args: list, env: dict) -> str:
    """Python with these arguments in one code tree (first on its path); its stdout."""
    proc = subprocess.run(
        [sys.executable, *args],
        cwd=tree,
        env={**env, "PYTHONPATH": str(tree)},
        capture_output=True,
        text=True,
        timeout=1800,
    )
    if proc.returncode:
        raise RuntimeError(proc.stderr[-3000:])
    return proc.stdout


def run(tree: Path, policy: str, threads: int, case: str) -> dict:
    env = {"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": str(threads)}
    out = _python(tree, ["-c", WORKER, policy, str(threads), case], env)
    return json.loads(out.strip().splitlines()[-1])


def run_app(tree: Path, env_name: str, out: Path) -> float:
    """The main command in one tree; the sampling stage's seconds it records."""
    env = dict(os.environ)
    env.pop("OMP_NUM_THREADS", None)  # (each tree's app sets its own threads, or torch's)
    _python(tree, ["verify/verify.py", f"env={env_name}", f"hydra.run.dir={out}"], env)
    return float(json.loads((out / "reach.json").read_text())["timings_s"]["sampling"])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--base", default="55cca63")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=sorted({1, os.cpu_count() or 1}),
        help="torch thread counts to time at (default: 1 and the cores, which is what the "
        "main command uses: threads=auto)",
    )
    parser.add_argument("--env", default="cartpole", choices=("cartpole", "pendulum", "acrobot"))
    parser.add_argument("--out", default="results")
    parser.add_argument(
        "--app",
        type=int,
        default=0,
        metavar="N",
        help="also run the main command itself N times in each tree, alternating, and report "
        "the sampling stage's seconds it records",
    )
    args = parser.parse_args(argv)
    import numpy as np
    from omegaconf import OmegaConf

    from certgym.utils import machine_info

    policy = str(ROOT / "results" / "policies" / f"{args.env}_25px.zip")
    from certgym.dynamics import get_system

    box = OmegaConf.load(ROOT / "conf" / "env" / f"{args.env}.yaml").initial_box
    names = get_system(args.env).state_names  # the box in the state vector's order
    lo, hi = ([float(box[n][k]) for n in names] for k in (0, 1))
    case = json.dumps([args.env, lo, hi])
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        base.mkdir()
        archive = subprocess.run(
            ["git", "archive", args.base], cwd=ROOT, capture_output=True, check=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
        rows, same = [], 0.0
        for threads in args.threads:
            times = {"base": [], "this": []}
            finals = {}
            for _ in range(args.repeat):
                for side, tree in (("base", base), ("this", ROOT)):
                    r = run(tree, policy, threads, case)
                    times[side].append(r["seconds"])
                    finals[side] = np.asarray(r["final"])
            same = max(same, float(np.abs(finals["base"] - finals["this"]).max()))
            rows.append((threads, times))
        app = {"base": [], "this": []}
        for k in range(args.app):
            for side, tree in (("base", base), ("this", ROOT)):
                app[side].append(run_app(tree, args.env, Path(tmp) / f"app_{side}_{k}"))
    lines = [
        "# The sampled soundness check: seconds",
        "",
        f"The sampled check of `python verify/verify.py env={args.env}` ({args.env} 25 px, the "
        "shipped policy, the paper's box, 2000 trajectories,",
        "T = 10: the wrapper's renderer, SB3's predict, Gymnasium's step), timed with the base",
        f"commit's code and this checkout's, alternating in one run, best of {args.repeat}, at "
        "each torch thread count (the main command uses `threads=auto`: here, every core).",
        "",
        f"Machine: {machine_info()}",
        "",
        "| torch threads | base commit " + args.base + " (best) | this checkout (best) | "
        "speed-up | speed-up of the medians | all runs, base | all runs, this |",
        "|---|---|---|---|---|---|---|",
    ]
    for threads, times in rows:
        tb, tt = min(times["base"]), min(times["this"])
        mb, mt = np.median(times["base"]), np.median(times["this"])
        lines.append(
            f"| {threads} | {tb:.3f} | {tt:.3f} | {tb / tt:.1f}x | {mb / mt:.1f}x | "
            f"{', '.join(f'{t:.3f}' for t in times['base'])} | "
            f"{', '.join(f'{t:.3f}' for t in times['this'])} |"
        )
    if args.app:
        tb, tt = min(app["base"]), min(app["this"])
        mb, mt = np.median(app["base"]), np.median(app["this"])
        lines += [
            "",
            f"The main command itself (`python verify/verify.py env={args.env}` in each tree, "
            f"alternating, {args.app} runs each; its own shipped policy and settings, "
            "`threads=auto` here, the base's torch default: every core), the sampling "
            "stage's seconds it records (`timings_s.sampling`):",
            "",
            "| base commit " + args.base + " (best) | this checkout (best) | speed-up | "
            "speed-up of the medians | all runs, base | all runs, this |",
            "|---|---|---|---|---|---|",
            f"| {tb:.3f} | {tt:.3f} | {tb / tt:.1f}x | {mb / mt:.1f}x | "
            f"{', '.join(f'{t:.3f}' for t in app['base'])} | "
            f"{', '.join(f'{t:.3f}' for t in app['this'])} |",
        ]
    goal = "Goal: at least 5x for the main command's thread count. "
    main_row = [t for t in rows if t[0] == (os.cpu_count() or 1)]
    if main_row:  # (best and medians; and the main command's own figure, where run)
        times = main_row[0][1]
        ratios = [
            min(times["base"]) / min(times["this"]),
            np.median(times["base"]) / np.median(times["this"]),
        ]
        if args.app:
            ratios.append(min(app["base"]) / min(app["this"]))
        met = "met" if min(ratios) >= 5 else "not met"
        goal += (
            f"At {main_row[0][0]} threads in this run: {met} (lowest of the ratios above"
            + (", the main command's best included" if args.app else "")
            + f": {min(ratios):.1f}x). "
        )
    lines += [
        "",
        (
            goal
            if args.env == "cartpole"
            else "(Issue 13's 5x goal is the "
            "main command's, CartPole's: results/sampling_speed.md.) "
        )
        + f"The final states of both agree to {same:.1e}.",
        "",
        "Where the time went: the base rendered each batch with `certgym.scene.render` and "
        "stepped Gymnasium one state at a time. This checkout renders with the compiled "
        "`Renderer`, steps CartPole through Gymnasium's own vectorised `CartPoleVectorEnv` "
        "and Pendulum through its own `PendulumEnv.step` on all states at once "
        "(`System.step_batch`; Acrobot one state at a time), and renders and runs SB3's "
        "predict (its own steps on each chunk's array, without the copy its `obs_to_tensor` "
        "makes: `certgym.reach.deployed.Deployed.act`) in chunks of "
        "`certgym.reach.check.SIM_CHUNK` states, each chunk rendered into one array that the "
        "policy reads while it is still in the caches and centres where it lies "
        "(`certgym.policy.sb3.scratch`). With 2 torch threads the chunks form "
        "one group per core, each run through all steps on its own: the first on the calling "
        "thread, the second in a forked process (two threads of one process hand Python's "
        "lock to each other at every NumPy and torch call), which the check kills, without "
        "waiting for its exit, once its trajectories are back. The renderer draws each "
        "entity "
        "only on the pixels around its non-zero texels (`Entity.support`; CartPole's pole on "
        "6 x 3 pixels instead of 10 x 7), and reads the first moving entity's background from "
        "the base image. Both runs keep freed memory as the main command does "
        "(`certgym.utils.kept_heap`, where the code has it).",
        "",
        f"Reproduce: `python verify/bench_sampling.py --base {args.base} --repeat {args.repeat}"
        + ("" if args.env == "cartpole" else f" --env {args.env}")
        + (f" --app {args.app}" if args.app else "")
        + "`.",
    ]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "sampling_speed.md" if args.env == "cartpole" else f"sampling_speed_{args.env}.md"
    (out / name).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
