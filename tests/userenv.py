"""A user's environment, registered nowhere, for the apps' `env.factory` tests: a point mass on
a rail pushed left or right (discrete actions), drawn as one square that moves with `pos`.

`make_parts(image_size, nuisance=None, randomize=False)` is the factory the config names
(`env.factory._target_=userenv.make_parts`); it returns `certgym.apps.EnvParts`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from certgym.apps import EnvParts
from certgym.bounds import ops
from certgym.dynamics import System
from certgym.scene import Canvas, Entity, Pose, Scene
from certgym.wrappers import EntityLayerObservation

DT, FORCE = 0.1, 1.0


def rail_step(x, u):
    """pos' = pos + DT vel', vel' = clamp(0.9 vel + DT u, -1, 1) (written once with ops)."""
    pos, vel = x[:, 0], x[:, 1]
    vel = ops.clamp(0.9 * vel + DT * u, -1.0, 1.0)
    return ops.stack([pos + DT * vel, vel], -1)


class Rail(gym.Env):
    """The point mass: state [pos, vel]; action 0 pushes left, 1 right; 100-step episodes."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-0.5, 0.5, 2) * [1.0, 0.0]
        self.t = 0
        return np.array(self.state), {}

    def step(self, action):
        u = FORCE if int(action) == 1 else -FORCE
        pos, vel = self.state
        vel = float(np.clip(0.9 * vel + DT * u, -1.0, 1.0))
        self.state = np.array([pos + DT * vel, vel])
        self.t += 1
        out = abs(self.state[0]) > 1.0
        return np.array(self.state), -abs(self.state[0]), out, self.t >= 100, {}


def make_parts(image_size: int, nuisance=None, randomize: bool = False) -> EnvParts:
    n = image_size
    block = Canvas(3, 3).rect(0.0, 0.0, 3.0, 3.0, (0.1, 0.3, 0.8)).sprite()
    scene = Scene(
        size=n,
        state_names=("pos", "vel"),
        entities=[
            Entity(
                "block",
                block,
                pivot=(1.5, 1.5),
                pose=lambda pos: Pose(tx=n / 2 + pos * n / 3, ty=n / 2),
                inputs=("pos",),
            )
        ],
        nuisance=nuisance,
        name="rail",
    )
    system = System(
        name="rail",
        state_names=("pos", "vel"),
        step=rail_step,
        action="discrete",
        inputs=(-FORCE, FORCE),
        limits={"vel": (-1.0, 1.0)},
    )
    env = EntityLayerObservation(
        Rail(), scene, velocities=("vel",), velocity_bounds=((-1.0,), (1.0,)), randomize=randomize
    )
    return EnvParts(scene, system, env)


def not_parts(image_size: int) -> str:
    """A factory that returns the wrong thing (for the error-message test)."""
    return "scene"
