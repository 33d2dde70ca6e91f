"""PPO training speed on the pixel envs, against a zero-cost observation of the same shape.

    python verify/bench_training.py          # writes results/training_speed.md (~10 min)

For CartPole and Acrobot at 25, 50 and 100 px, in one run, PPO (the paper's six-layer actor
with `CenteredExtractor`, as `certgym.apps.train` builds it, and the env's own PPO
hyper-parameters from conf/env/<env>.yaml) trains for the same number of steps on:

- `render() per step`: SB3's `DummyVecEnv` over the wrapper as it was before the compiled
  renderer (one `certgym.scene.render` call per env and step), the baseline of issue 13;
- `DummyVecEnv`: the same over today's wrapper (one `Renderer` call per env and step);
- `BatchedVecEnv`: `certgym.vec_env.BatchedVecEnv`, one `Renderer` call per step for all envs;
- `SubprocVecEnv`: SB3's `SubprocVecEnv` over today's wrapper (one process per env);
- `zero-cost`: `DummyVecEnv` over the same Gymnasium envs whose observation is a constant
  array of the same shape: the ceiling no renderer can beat.

Every env stack is `Monitor(TimeLimit(wrapper))`, as the training app's. Steps/s is total
steps over the wall time of `model.learn` (rollouts and updates); `--repeat 2` takes the best
of two runs (the second round in reverse order) on a noisy machine, and `--threads 1` keeps
torch to one thread: on a 2-core machine shared with other work, torch's default two threads
wait on each other and PPO runs several times slower (and far more erratically). Beside it,
one env `step` in ms (the median of 2000 calls): the registered env
(`gymnasium.make("certgym/...")`), the same with the old per-call `render`, and Gymnasium's
own env under the same `gymnasium.make` wrappers.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium.wrappers import TimeLimit
from omegaconf import OmegaConf
from stable_baselines3 import PPO
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import certgym  # noqa: F401  (registers the envs)
from certgym.envs import BASE, GYM_ID, MAX_STEPS, VELOCITIES, VELOCITY_BOUNDS, make_env
from certgym.policy import policy_kwargs
from certgym.policy.sb3 import centering
from certgym.scene import make_scene, render
from certgym.utils import machine_info
from certgym.vec_env import BatchedVecEnv, make_vec_env
from certgym.wrappers import EntityLayerObservation

CONF = Path(__file__).resolve().parents[1] / "conf"
SIZES = (25, 50, 100)
ENVS = ("cartpole", "acrobot")
# Steps per run: whole rollouts of each env's PPO settings (CartPole 8 envs x 32 steps, 20
# epochs; Acrobot 8 x 256, 10 epochs), fewer at larger sizes, where each update costs more,
# so the whole script stays near 10 minutes on 2 cores.
STEPS = {
    ("cartpole", 25): 3072,
    ("cartpole", 50): 1536,
    ("cartpole", 100): 768,
    ("acrobot", 25): 4096,
    ("acrobot", 50): 2048,
    ("acrobot", 100): 2048,
}
VARIANTS = ("render() per step", "DummyVecEnv", "BatchedVecEnv", "SubprocVecEnv", "zero-cost")


class RenderEveryCall(EntityLayerObservation):
    """The wrapper before the compiled renderer: `certgym.scene.render` at every call."""

    def observe(self, states, nuisance=None, out=None):
        st = torch.as_tensor(np.asarray(states, dtype=np.float64))
        if st.ndim == 1:
            st = st[None]
        img = render(self.scene, st, nuisance, dtype=torch.float32).image
        parts = [img.reshape(img.shape[0], -1)]
        if self._vel_index:
            parts.append(st[:, self._vel_index].to(torch.float32))
        return torch.cat(parts, 1).numpy()


class ZeroCost(gym.ObservationWrapper):
    """A constant observation of the pixel env's shape: what training costs with no image."""

    def __init__(self, env: gym.Env, like: EntityLayerObservation):
        super().__init__(env)
        self.observation_space = like.observation_space
        self._obs = like.reference_observation()

    def observation(self, observation):
        return self._obs


def env_fns(name: str, size: int, n: int, variant: str):
    scene = make_scene(name, size)

    def make():
        if variant == "render() per step":
            env = RenderEveryCall(
                BASE[name](), scene, VELOCITIES[name], velocity_bounds=VELOCITY_BOUNDS[name]
            )
        elif variant == "zero-cost":
            env = ZeroCost(BASE[name](), make_env(name, scene=scene))
        else:
            env = make_env(name, scene=scene)
        return Monitor(TimeLimit(env, MAX_STEPS[name]))

    return [make for _ in range(n)]


def steps_per_second(name: str, size: int, variant: str, steps: int, seed: int):
    """(steps per wall-clock second, steps per CPU second of this process) of one PPO run."""
    cfg = OmegaConf.load(CONF / "env" / f"{name}.yaml")
    ppo = OmegaConf.to_container(cfg.ppo, resolve=True)
    n_envs = int(ppo.pop("n_envs"))
    ppo["batch_size"] = min(int(ppo["batch_size"]), n_envs * int(ppo["n_steps"]))
    if variant == "BatchedVecEnv":
        venv = make_vec_env(name, n_envs, image_size=size, vec_env_cls=BatchedVecEnv)
    elif variant == "SubprocVecEnv":
        venv = SubprocVecEnv(env_fns(name, size, n_envs, variant))
    else:
        venv = DummyVecEnv(env_fns(name, size, n_envs, variant))
    kwargs = policy_kwargs(
        "paper6", cfg.get("activation"), center=centering(make_env(name, image_size=size))
    )
    model = PPO("MlpPolicy", venv, seed=seed, device="cpu", policy_kwargs=kwargs, **ppo)
    # SB3's own logger for verbose=0 (no output), without the empty SB3-<date> folder it would
    # make in the system temp directory for every run
    model.set_logger(Logger(None, []))
    t, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps)
    dt, dcpu = time.perf_counter() - t, time.process_time() - cpu
    venv.close()
    done = model.num_timesteps  # whole rollouts: at least `steps`
    return done / dt, done / dcpu


def step_ms(make, n: int = 2000) -> float:
    """Median ms of one `step` over n calls (random actions, resets not timed); the median,
    not the mean, so that other work on a shared machine moves it little."""
    env = make()
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(500)]
    times = []
    while len(times) < n:
        t = time.perf_counter()
        _, _, term, trunc, _ = env.step(actions[len(times) % 500])
        times.append(time.perf_counter() - t)
        if term or trunc:
            env.reset()
    return float(np.median(times)) * 1e3


def old_registered(name: str, size: int):
    """`gymnasium.make`'s wrappers over the old per-call-render wrapper."""
    scene = make_scene(name, size)
    env = RenderEveryCall(BASE[name](), scene, VELOCITIES[name], VELOCITY_BOUNDS[name])
    spec = gym.spec(f"certgym/{GYM_ID[name]}")
    return gym.wrappers.PassiveEnvChecker(
        gym.wrappers.OrderEnforcing(TimeLimit(env, spec.max_episode_steps))
    )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="results/training_speed.md")
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    parser.add_argument("--sizes", nargs="+", type=int, default=list(SIZES))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--steps", type=float, default=1.0, help="scale of the step counts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=1, help="best of this many runs")
    parser.add_argument(
        "--threads", type=int, default=0, help="torch threads (0: torch's default, one per core)"
    )
    args = parser.parse_args(argv)
    if args.threads > 0:  # also for SubprocVecEnv's workers, which read it when they start
        torch.set_num_threads(args.threads)
        os.environ["OMP_NUM_THREADS"] = str(args.threads)
    # One untimed run first: the process's first PPO run pays one-time set-up costs.
    steps_per_second(args.envs[0], min(args.sizes), "zero-cost", 64, args.seed)
    t_all, load0 = time.perf_counter(), os.getloadavg()[0]
    rows = []
    for name in args.envs:
        gid = GYM_ID[name]
        gym_ms = step_ms(lambda gid=gid: gym.make(gid))
        for size in args.sizes:
            steps = int(STEPS.get((name, size), 2048) * args.steps)
            sps, cps = dict.fromkeys(args.variants, 0.0), dict.fromkeys(args.variants, 0.0)
            for rep in range(args.repeat):  # best of; every other round in reverse order
                order = args.variants if rep % 2 == 0 else args.variants[::-1]
                for variant in order:
                    got, per_cpu = steps_per_second(name, size, variant, steps, args.seed)
                    sps[variant] = max(sps[variant], got)
                    cps[variant] = max(cps[variant], per_cpu)
                    print(f"{gid} {size}px {variant}: {got:.1f} steps/s", flush=True)
            now = step_ms(lambda s=size, g=gid: gym.make(f"certgym/{g}", image_size=s))
            old = step_ms(lambda s=size, n=name: old_registered(n, s), n=500)
            print(
                f"{gid} {size}px step: {now:.3f} ms (render() per call {old:.3f}), "
                f"Gymnasium {gym_ms:.3f} ms",
                flush=True,
            )
            rows.append((gid, size, steps, sps, cps, now, old, gym_ms))
    minutes = (time.perf_counter() - t_all) / 60

    head = " | ".join(args.variants)
    lines = [
        "# Training speed",
        "",
        f"PPO steps per second (best of {args.repeat}; rollouts and updates, the wall time of",
        "`model.learn`) on the pixel envs, with the paper's six-layer actor and each env's PPO",
        "settings from `conf/env/<env>.yaml` (8 envs), and the cost of one env `step`. Columns:",
        "",
        "- `render() per step`: SB3's `DummyVecEnv` over the wrapper as it was before the compiled",
        "  renderer (one `certgym.scene.render` call per env and step): the baseline;",
        "- `DummyVecEnv`: the same over today's wrapper (one `certgym.scene.Renderer` call per",
        "  env and step);",
        "- `BatchedVecEnv`: `certgym.vec_env.BatchedVecEnv` (one `Renderer` call per step for all",
        "  envs), what the training app uses;",
        "- `SubprocVecEnv`: SB3's `SubprocVecEnv` over today's wrapper, one process per env;",
        "- `zero-cost`: the same Gymnasium envs with a constant observation of the same shape,",
        "  the ceiling;",
        "- step ms: the median of 2000 calls of one `step` of",
        '  `gymnasium.make("certgym/...", image_size=N)`, of the same stack with the old per-call',
        "  `render`, and of Gymnasium's own env (`gymnasium.make`).",
        "",
        f"Machine: {machine_info()}.",
        "",
        f"Whole run: {minutes:.1f} min; load average {load0:.1f} at the start, "
        f"{os.getloadavg()[0]:.1f} at the end (above 2, other work or this run's own",
        "SubprocVecEnv processes shared the 2 cores: the",
        "wall-clock figures are then low and noisy, the CPU-time ratios in brackets less so).",
        "Every figure of a row comes from the same run.",
        "",
        f"| env | px | steps | {head} | batched / ceiling | step ms | step ms, render() | "
        "Gymnasium step ms |",
        "|---|---|---|" + "---|" * len(args.variants) + "---|---|---|---|",
    ]
    ratios, cpu_ratios, step_ok = [], [], []
    for gid, size, steps, sps, cps, now, old, gym_ms in rows:
        cells = " | ".join(f"{sps[v]:.0f}" for v in args.variants)
        ratio = ""
        if "BatchedVecEnv" in sps and "zero-cost" in sps:
            r = sps["BatchedVecEnv"] / sps["zero-cost"]
            ratios.append(r)
            cpu_ratios.append(cps["BatchedVecEnv"] / cps["zero-cost"])
            ratio = f"{r:.2f} ({cpu_ratios[-1]:.2f})"
        if size == 100:
            step_ok.append(now <= 1.0)
        lines.append(
            f"| {gid} | {size} | {steps} | {cells} | {ratio} | {now:.3f} | {old:.3f} | "
            f"{gym_ms:.3f} |"
        )
    lines.append("")
    if ratios:
        met, cpu_met = min(ratios) >= 0.8, min(cpu_ratios) >= 0.8
        lines.append(
            "Goal, BatchedVecEnv at >= 0.8x the zero-cost ceiling at every size: "
            f"{'met' if met else 'NOT met'} in steps per second (lowest {min(ratios):.2f}x), "
            f"{'met' if cpu_met else 'NOT met'} in steps per CPU second (lowest "
            f"{min(cpu_ratios):.2f}x)."
        )
    if step_ok:
        lines.append(
            "Goal, one wrapped step <= 1 ms at 100 px: "
            f"{'met' if all(step_ok) else 'NOT met'} on this machine."
        )
    again = "" if args.repeat == 1 else f" --repeat {args.repeat}"
    lines += ["", f"Reproduce: `python verify/bench_training.py{again}`."]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
