"""The shipped controllers' returns, by Gymnasium's own evaluation loop.

    python verify/eval_policies.py [--episodes 20]    # writes results/policies/returns.md

Each `results/policies/<env>_<size>px.zip` runs `--episodes` fresh episodes of the registered
env (`gymnasium.make("certgym/<Env>-v1", image_size=size)`: Gymnasium's time limit and
wrappers, the pixel observation) with deterministic actions (`model.predict(obs,
deterministic=True)`), seeds 10_000 + k, and the mean and spread of the returns are written
beside the goals of issue 13 (CartPole 500, Acrobot -100 or better, Pendulum -400 or better).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

import certgym  # noqa: F401  (registers the envs)
from certgym.policy.sb3 import episode_returns
from certgym.utils import machine_info, progress

GOALS = {"cartpole": 500.0, "acrobot": -100.0, "pendulum": -400.0}
IDS = {
    "cartpole": "certgym/CartPole-v1",
    "acrobot": "certgym/Acrobot-v1",
    "pendulum": "certgym/Pendulum-v1",
}


def evaluate(path: Path, env_id: str, size: int, episodes: int) -> list[float]:
    from stable_baselines3 import PPO

    model = PPO.load(path, device="cpu")
    env = gym.make(env_id, image_size=size)
    return episode_returns(model, env, [10_000 + k for k in range(episodes)])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--policies", default="results/policies")
    args = parser.parse_args(argv)
    root = Path(args.policies)
    rows = []
    jobs = [(e, s) for e in ("cartpole", "pendulum", "acrobot") for s in (25, 50, 100)]
    for env, size in progress(jobs, desc="evaluating"):
        path = root / f"{env}_{size}px.zip"
        if not path.exists():
            rows.append((env, size, None))
            continue
        rows.append((env, size, evaluate(path, IDS[env], size, args.episodes)))
    lines = [
        "# The shipped controllers' returns",
        "",
        f"{args.episodes} episodes each of the registered env (`gymnasium.make`, Gymnasium's own",
        "step, time limit and rewards), deterministic actions, seeds 10000 + k.",
        "",
        f"Machine: {machine_info()}",
        "",
        "| file | env id | px | mean return | std | min | goal | met |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env, size, rets in rows:
        goal = GOALS[env]
        if rets is None:
            lines.append(f"| (none) | {IDS[env]} | {size} | - | - | - | {goal:g} | no policy |")
            continue
        mean = float(np.mean(rets))
        ok = mean >= goal - 1e-9
        lines.append(
            f"| `{env}_{size}px.zip` | {IDS[env]} | {size} | {mean:.1f} | {np.std(rets):.1f} | "
            f"{min(rets):.1f} | {goal:g} | {'yes' if ok else 'NO'} |"
        )
    lines += ["", "Reproduce: `python verify/eval_policies.py`."]
    (root / "returns.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
