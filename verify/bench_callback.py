"""What verification during training costs: the wall time of one fixed PPO run, with no
callback, with the blocking `CertCallback` and with `CertCallback(background=True)`.

    python verify/bench_callback.py            # writes results/callback_overhead.md

The run is the train app's CartPole at 25 px (`certgym.apps.train`): the paper's six-layer
actor (`policy_kwargs("paper6", ...)` behind the centring extractor), conf/env/cartpole.yaml's
PPO hyper-parameters (8 environments), a TensorBoard logger, torch with one thread. The
callback verifies every 10% of the run (the last run is due at the final step), from the env's
initial box with its properties, with a small reach configuration (`ReachConfig(max_cells=16,
split_depth=4, fine_cells=0, n_samples=200)`) and the figure. All three variants run in this
one process, one after the other (`--repeats` rounds), from the same seed. `training s` ends
at the last PPO update; `learn() s` also holds the wait for the background run still in flight
then (its result is logged before learn() returns).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import warnings
from pathlib import Path

import torch
from gymnasium.wrappers import TimeLimit
from omegaconf import OmegaConf
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from certgym.callbacks import CertCallback
from certgym.envs import MAX_STEPS, make_env
from certgym.policy import policy_kwargs
from certgym.policy.sb3 import centering
from certgym.reach import ReachConfig
from certgym.utils import machine_info

warnings.filterwarnings("ignore", category=UserWarning)
CONF = Path(__file__).resolve().parents[1] / "conf"
NAME, SIZE = "cartpole", 25
# (label, CertCallback keywords; None: no callback)
VARIANTS = {
    "none": None,
    "blocking": {},
    "background": {"background": True},
    "background, worker_nice=0": {"background": True, "worker_nice": 0},
}


class Clock(BaseCallback):
    """Notes when training's loop is over (before the callbacks after it end)."""

    def __init__(self):
        super().__init__()
        self.end = None

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self.end = time.perf_counter()


def one_run(variant: str, steps: int, horizon: int, seed: int, logdir: str) -> dict:
    """One PPO run with the callback `variant`: its wall and CPU times and what the callback
    did."""
    # CONFIG (as the train app composes it for env=cartpole image_size=25)
    envcfg = OmegaConf.to_container(OmegaConf.load(CONF / "env" / f"{NAME}.yaml"))
    ppo = dict(envcfg["ppo"])
    n_envs = int(ppo.pop("n_envs"))
    names = list(envcfg["initial_box"])

    # SET-UP
    def factory(rank):
        def make():
            env = make_env(NAME, image_size=SIZE)
            env.reset(seed=seed + rank)
            return Monitor(TimeLimit(env, MAX_STEPS[NAME]))

        return make

    venv = DummyVecEnv([factory(i) for i in range(n_envs)])
    center = centering(make_env(NAME, image_size=SIZE))
    kwargs = policy_kwargs("paper6", envcfg.get("activation"), center=center)
    model = PPO("MlpPolicy", venv, seed=seed, device="cpu", policy_kwargs=kwargs, **ppo)
    model.set_logger(configure(logdir, ["tensorboard"]))
    clock = Clock()
    callbacks = [clock]
    cert = None
    if VARIANTS[variant] is not None:
        cert = CertCallback(
            NAME,
            SIZE,
            {n: tuple(envcfg["initial_box"][n]) for n in names},
            horizon=horizon,
            every=steps // 10,
            config=ReachConfig(
                max_cells=16, split_depth=4, fine_cells=0, n_samples=200, progress=False
            ),
            properties={n: tuple(v) for n, v in envcfg["properties"].items()},
            **VARIANTS[variant],
        )
        callbacks.append(cert)

    # LOOP
    load = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps, callback=callbacks)
    t1, c1 = time.perf_counter(), time.process_time()
    row = {
        "variant": variant,
        "steps": model.num_timesteps,
        "training_s": clock.end - t0,
        "learn_s": t1 - t0,
        "cpu_s": c1 - c0,
        "load": load,
        "runs": 0,
        "skipped": 0,
        "failed": 0,
        "escapes": 0,
        "run_s": None,
        "lag_steps": None,
    }
    if cert is not None:
        ok = [r for r in cert.results if not r["failed"]]
        row.update(
            runs=len(cert.results),
            skipped=cert.skipped,
            failed=len(cert.results) - len(ok),
            escapes=sum(r["escapes"] for r in ok),
            run_s=sum(r["seconds"] for r in ok) / max(len(ok), 1),
            lag_steps=max((r["logged_at"] - r["timesteps"] for r in cert.results), default=0),
        )
    venv.close()
    return row


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=20_480)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats):
            for variant in VARIANTS:
                row = one_run(variant, args.steps, args.horizon, args.seed, f"{tmp}/{variant}{rep}")
                row["round"] = rep + 1
                rows.append(row)
                print(json.dumps(row), flush=True)
    load1 = os.getloadavg()

    # REPORT: each variant against the same round's run without a callback (the load of a
    # shared machine drifts between rounds)
    base = {r["round"]: r for r in rows if r["variant"] == "none"}

    def rel(r, key):
        return r[key] / base[r["round"]][key] - 1

    lines = [
        "# Verification during training: wall-time overhead of CertCallback",
        "",
        f"One PPO run of {args.steps} steps on certgym/CartPole-v1 at {SIZE} px (the paper's "
        "six-layer actor, conf/env/cartpole.yaml's PPO settings with 8 environments, a "
        "TensorBoard logger, torch with 1 thread), verified every 10% of the run "
        f"(every {args.steps // 10} steps; T = {args.horizon}, the env's initial box and "
        "properties, `ReachConfig(max_cells=16, split_depth=4, fine_cells=0, n_samples=200)`, the "
        "figure "
        "on). `training s`: wall time until the last PPO update; `learn() s`: until `learn()` "
        "returns, which with `background=True` includes waiting for the run in flight at the "
        "end; `CPU s`: the training process's own CPU time (not the worker's), and `share` "
        "that over `training s` (the fraction of a core training got: 1.0 on a quiet machine); "
        "`load`: the 1-minute load average when the run started; each `vs none` "
        "against the same round's run without a callback. `runs`: verification runs logged "
        "(of 10 due); `run s`: their mean wall time (in the worker for background runs); "
        "`lag`: the most training steps between a snapshot and its result being logged.",
        "",
        f"    python verify/bench_callback.py --steps {args.steps} --horizon {args.horizon} "
        f"--repeats {args.repeats}",
        "",
        f"Machine: {machine_info()}; load average {load0[0]:.1f} at the start, "
        f"{load1[0]:.1f} at the end.",
        "",
        "| round | callback | load | training s | vs none | learn() s | vs none | CPU s | vs none "
        "| share | runs | skipped | escapes | run s | lag (steps) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rs = "" if r["run_s"] is None else f"{r['run_s']:.1f}"
        lag = "" if r["lag_steps"] is None else str(r["lag_steps"])
        lines.append(
            f"| {r['round']} | {r['variant']} | {r['load']:.1f} | {r['training_s']:.1f} | "
            f"{100 * rel(r, 'training_s'):+.1f}% | {r['learn_s']:.1f} | "
            f"{100 * rel(r, 'learn_s'):+.1f}% | {r['cpu_s']:.1f} | {100 * rel(r, 'cpu_s'):+.1f}% | "
            f"{r['cpu_s'] / r['training_s']:.2f} | {r['runs']} | {r['skipped']} | "
            f"{r['escapes']} | {rs} | {lag} |"
        )
    lines += ["", "Goal (background at most 10% slower than no callback), mean over rounds:"]
    for variant in VARIANTS:
        if variant.startswith("background"):
            mine = [r for r in rows if r["variant"] == variant]
            tr = sum(rel(r, "training_s") for r in mine) / len(mine)
            le = sum(rel(r, "learn_s") for r in mine) / len(mine)
            verdict = "met" if le <= 0.10 else "NOT met"
            lines.append(
                f"- {variant}: {verdict} ({100 * le:+.1f}% in learn() time, {100 * tr:+.1f}% "
                "in training time)."
            )
    lines += [
        "",
        "Where `share` is well below 1 the cores were busy with other work, and the worker "
        "competes with training for what this session gets (Linux's autogroup scheduling "
        "divides the CPU between sessions, then between a session's processes by their nice "
        "values): at the default `worker_nice=10` training keeps its share and the worker's "
        "runs take longer, so more due runs are skipped; at `worker_nice=0` every run "
        "completes and training waits for the CPU. With a free core for the worker, both "
        "should cost training nothing but the snapshots and the logging.",
    ]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "callback_overhead.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
