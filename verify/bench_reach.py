"""Closed-loop reachability runtime per step, split by stage, at 25, 50 and 100 px.

    python verify/bench_reach.py               # writes results/reach_runtime.{md,json}

Each (environment, size) is one run of the verify app's configuration (conf/verify_app.yaml,
composed with Hydra exactly as `python verify/verify.py env=... image_size=...` would be) on
the shipped policy, over the env's default initial box for --horizon steps. The run's own
timers give seconds per step for the observation bounds, the policy bounds (CROWN) and the
dynamics; the soundness check on sampled closed-loop trajectories is run too but not timed.
The paper's Table (observation bounds only, i9 CPU + RTX 4090) is printed beside. The same
sweep as a Hydra multirun, one reach.json per job:

    python verify/verify.py -m env=pendulum,cartpole,acrobot image_size=25,50,100 \
        hydra/launcher=serial
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from stable_baselines3 import PPO

from certgym.apps import verify
from certgym.envs import make_env
from certgym.policy.sb3 import policy_kwargs, ship_model
from certgym.utils import machine_info

SIZES = (25, 50, 100)
ENVS = {"pendulum": "Pendulum", "cartpole": "CartPole", "acrobot": "Acrobot"}
PAPER_OBS_SECONDS = {
    "Pendulum": {25: 0.36, 50: 1.13, 100: 4.32},
    "CartPole": {25: 4.83, 50: 5.96, 100: 17.28},
    "Acrobot": {25: 4.92, 50: 6.03, 100: 26.20},
}
CONF = str(Path(__file__).resolve().parents[1] / "conf")


def untrained_policy(name: str, size: int, path: Path) -> None:
    """An untrained PPO with the paper's six-layer actor (and the env's activation from
    conf/env/<name>.yaml) for env `name` at `size` px, saved to `path`: the stand-in where no
    policy is shipped."""
    env = make_env(name, image_size=size)
    activation = OmegaConf.load(Path(CONF) / "env" / f"{name}.yaml").get("activation")
    kwargs = policy_kwargs("paper6", activation, center=env)
    ship_model(PPO("MlpPolicy", env, seed=0, device="cpu", policy_kwargs=kwargs), path)


def run_for(tmp: Path, name: str, size: int, policy: Path, horizon: int, samples: int):
    """One verify-app run (inside an initialised Hydra config dir): its run dir and result."""
    cfg = compose(
        config_name="verify_app",
        overrides=[
            f"env={name}",
            f"image_size={size}",
            f"horizon={horizon}",
            f"policy.path={policy.resolve()}",
            f"verify.n_samples={samples}",
        ],
    )
    run = tmp / f"{name}_{size}_T{horizon}"
    return run, verify(cfg, run)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--out", default="results")
    args = parser.parse_args(argv)
    rows = []
    with (
        tempfile.TemporaryDirectory() as tmp,
        initialize_config_dir(config_dir=CONF, version_base=None),
    ):
        for name, label in ENVS.items():
            for size in SIZES:
                policy = Path(f"results/policies/{name}_{size}px.zip")
                trained = policy.exists()
                if not trained:
                    policy = Path(tmp) / f"untrained_{name}_{size}px.zip"
                    untrained_policy(name, size, policy)
                run, res = run_for(Path(tmp), name, size, policy, args.horizon, args.samples)
                if size == 25:  # the reachable-set figure of the main command's size
                    shutil.copy(run / "reach.png", Path(args.out) / f"reach_{name}_25px.png")
                t = res.timings_s
                T = res.horizon
                rows.append(
                    {
                        "env": label,
                        "size": size,
                        "policy": "shipped" if trained else "untrained",
                        "horizon": T,
                        "escapes": res.escapes,
                        "n_samples": res.n_samples,
                        "observation_s": t["observation"] / T,
                        "policy_s": t["policy"] / T,
                        "dynamics_s": t["dynamics"] / T,
                        "step_s": t["total"] / T,
                        "first_step_s": t["first_step"],
                        "paper_observation_s": PAPER_OBS_SECONDS[label][size],
                        "final_box": res.boxes[-1].tolist(),
                    }
                )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "reach_runtime.json").write_text(json.dumps(rows, indent=2) + "\n")
    lines = [
        "# Closed-loop reachability: seconds per step",
        "",
        "One verified closed-loop step (observation bounds, CROWN through the six-layer actor,",
        f"dynamics), averaged over a {args.horizon}-step run from the env's default initial box",
        "(conf/env/*.yaml) with the default verifier settings (conf/verify/default.yaml);",
        "`first step` is the three stages of the same run's step from the initial box. The",
        "actor is the shipped one, or an untrained one of the same architecture where marked.",
        "`paper obs.` is the paper's observation-bound time alone (its Table; i9 CPU + RTX 4090).",
        f"Soundness: `escapes` counts the {args.samples} sampled closed-loop trajectories (the",
        "wrapper's renderer, the SB3 policy, Gymnasium's step) that leave a box; it must be 0.",
        "",
        f"Machine: {machine_info()}",
        "",
        "| env | px | policy | observation s | policy s | dynamics s | step s | first step s "
        "| paper obs. s | escapes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['size']} | {r['policy']} | {r['observation_s']:.4f} | "
            f"{r['policy_s']:.4f} | {r['dynamics_s']:.4f} | {r['step_s']:.4f} | "
            f"{r['first_step_s']:.4f} | {r['paper_observation_s']:.2f} | "
            f"{r['escapes']} / {r['n_samples']} |"
        )
    at100 = [r for r in rows if r["size"] == 100]
    if at100:
        lines += ["", "Goal (one full closed-loop step at 100 px within 0.25 s) on this machine:"]
        for key, what in (
            ("first_step_s", "the step from the initial box"),
            ("step_s", f"the mean step of the {args.horizon}-step run"),
        ):
            bad = [r["env"] for r in at100 if r[key] > 0.25]
            lines.append(
                f"- {what}: {'met' if not bad else 'NOT met (' + ', '.join(bad) + ')'}, worst "
                f"{max(r[key] for r in at100):.3f} s."
            )
        lines += [
            "",
            "A step costs more once its box is wide: Acrobot's boxes cover whole rotations after",
            "about 5 steps, and then every pixel of the image is bounded and CROWN's first layer",
            "takes all of them.",
        ]
    lines += [
        "",
        "Reproduce: `python verify/bench_reach.py` (uses the shipped results/policies/;",
        "`untrained` rows use a seed-0 untrained actor of the same architecture).",
    ]
    (out / "reach_runtime.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'reach_runtime.md'}")


if __name__ == "__main__":
    main()
