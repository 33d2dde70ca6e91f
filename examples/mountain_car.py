"""Your own environment, end to end: Gymnasium's MountainCar-v0, which certgym does not build in.

    python examples/mountain_car.py            # about a minute on 2 cores
    python examples/mountain_car.py --quick    # seconds: tiny images, few steps (the test's run)

1. THE SCENE: the hill, a static layer drawn once, and the car, a sprite moved along the track
   by a pose map from the state (position) to a translation, written with `certgym.ops`.
2. THE DYNAMICS: MountainCar-v0's `step`, line by line, with `certgym.ops` (its wall,
   `if position == min_position and velocity < 0: velocity = 0`, is an `ops.where`), as a
   `certgym.dynamics.System`; it matches Gymnasium's own step (the test checks it).
3. TRAINING: PPO on the pixel observation (the image, then the velocity), with `CertCallback`
   verifying the policy every few thousand steps, on this env's (scene, system, env).
4. VERIFICATION: `reach` from a box of initial states; the sampled check runs Gymnasium's own
   MountainCar-v0 from set states. Nothing needs a Gymnasium id of certgym's.

A short PPO run does not solve MountainCar (its reward is sparse); the certificate is about
whatever the trained policy does.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

from certgym import Entity, EntityLayerObservation, Pose, Scene, ops
from certgym.dynamics import System
from certgym.scene import Canvas

# ------------------------------------------------------------------ MountainCar-v0's constants
MIN_POSITION, MAX_POSITION = -1.2, 0.6
MAX_SPEED = 0.07
FORCE, GRAVITY = 0.001, 0.0025


def height(position):
    """The track: y = sin(3 x) 0.45 + 0.55 (Gymnasium's `_height`)."""
    return ops.sin(3.0 * position) * 0.45 + 0.55


# ------------------------------------------------------------------ 1. the scene
def make_scene(size: int) -> Scene:
    """The hill (static) and the car at `size` x `size` pixels. The frame spans the track's
    x range, [-1.2, 0.6], and heights [0, 1.2]; x right, y down, in pixels."""
    px = size / (MAX_POSITION - MIN_POSITION)  # pixels per metre
    # the hill: a band under the track, drawn once as discs along it
    hill = Canvas(width=size, height=size)
    for k in range(4 * size):
        x = MIN_POSITION + (MAX_POSITION - MIN_POSITION) * k / (4 * size - 1)
        y = size - float(height(np.float64(x))) * px / 1.2 * (MAX_POSITION - MIN_POSITION)
        hill.disc((x - MIN_POSITION) * px, y, max(size / 40, 0.6), (0.45, 0.45, 0.45))
    car = Canvas(width=7, height=5).rect(1.0, 1.0, 5.0, 3.0, (0.8, 0.1, 0.1)).sprite()

    def car_pose(position):
        # the car's centre rides on the track
        tx = (position - MIN_POSITION) * px
        ty = size - height(position) * (px / 1.2 * (MAX_POSITION - MIN_POSITION)) - 2.0
        return Pose(tx=tx, ty=ty)

    return Scene(
        size=size,
        state_names=("position", "velocity"),
        entities=[
            Entity("hill", hill.sprite(), pivot=(0.0, 0.0), pose=lambda: Pose(tx=0.0, ty=0.0)),
            Entity("car", car, pivot=(3.0, 2.0), pose=car_pose, inputs=("position",)),
        ],
        name="mountain_car",
    )


# ------------------------------------------------------------------ 2. the dynamics
def mountain_car_step(x, u):
    """MountainCar-v0's `step` on states (B, 2) and inputs u = action - 1 in {-1, 0, 1}."""
    position, velocity = x[:, 0], x[:, 1]
    velocity = velocity + (u * FORCE + ops.cos(3.0 * position) * (-GRAVITY))
    velocity = ops.clip(velocity, -MAX_SPEED, MAX_SPEED)
    position = position + velocity
    position = ops.clip(position, MIN_POSITION, MAX_POSITION)
    # if position == min_position and velocity < 0: velocity = 0 (after the clip, == is <=)
    hit = ops.less_equal(position, MIN_POSITION) & ops.less(velocity, 0.0)
    velocity = ops.where(hit, 0.0, velocity)
    return ops.stack([position, velocity], -1)


SYSTEM = System(
    name="mountain_car",
    gym_id="MountainCar-v0",
    state_names=("position", "velocity"),
    step=mountain_car_step,
    action="discrete",
    inputs=(-1.0, 0.0, 1.0),  # action 0, 1, 2 pushes left, nothing, right
    limits={"position": (MIN_POSITION, MAX_POSITION), "velocity": (-MAX_SPEED, MAX_SPEED)},
)


def make_env(size: int) -> EntityLayerObservation:
    """MountainCar-v0 seen through the scene: the image, then the velocity."""
    return EntityLayerObservation(
        gym.make("MountainCar-v0"),
        make_scene(size),
        velocities=("velocity",),
        velocity_bounds=((-MAX_SPEED,), (MAX_SPEED,)),
    )


# ------------------------------------------------------------------ 3. and 4.
def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny images and few steps")
    args = parser.parse_args(argv)
    size, steps, every, horizon, samples = (
        (12, 512, 256, 2, 100) if args.quick else (25, 30_000, 10_000, 10, 1000)
    )
    from stable_baselines3 import PPO

    from certgym.callbacks import CertCallback
    from certgym.policy import policy_kwargs
    from certgym.reach import ReachConfig, reach

    env = make_env(size)
    box = {"position": (-0.55, -0.45), "velocity": (0.0, 0.0)}  # where episodes start
    props = {"position": (MIN_POSITION, MAX_POSITION), "velocity": (-MAX_SPEED, MAX_SPEED)}
    light = ReachConfig(
        max_cells=8, split_depth=2, fine_cells=0, n_samples=samples // 4, progress=False
    )

    # TRAINING, verified every `every` steps on this env's own scene, system and wrapper
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=256,
        batch_size=64,
        seed=0,
        device="cpu",
        policy_kwargs=policy_kwargs("tiny" if args.quick else "sb3", center=env),
    )
    cert = CertCallback(
        env=env,
        system=SYSTEM,
        initial_box=box,
        horizon=horizon,
        every=every,
        config=light,
        properties=props,
    )
    model.learn(total_timesteps=steps, callback=cert)
    print(
        f"trained {steps} steps; verified during training at "
        f"{[r['timesteps'] for r in cert.results]} with "
        f"{[r['escapes'] for r in cert.results]} escapes"
    )

    # VERIFICATION of the trained policy
    cfg = ReachConfig(max_cells=32, split_depth=4, n_samples=samples, progress=not args.quick)
    result = reach(
        model, env.scene, horizon, box, config=cfg, properties=props, system=SYSTEM, env=env
    )
    for t, b in enumerate(result.boxes):
        print(
            f"step {t:2d}: position [{b[0, 0]:+.4f}, {b[0, 1]:+.4f}]  "
            f"velocity [{b[1, 0]:+.5f}, {b[1, 1]:+.5f}]"
        )
    print(
        f"escapes: {result.escapes} of {result.n_samples}; properties: "
        + ", ".join(f"{p['variable']} {p['status']}" for p in result.properties)
    )
    return {"result": result, "cert": cert.results}


if __name__ == "__main__":
    main()
