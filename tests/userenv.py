"""A user's environment, registered nowhere, for the apps' `env.factory` tests: a point mass on
a rail pushed left or right (discrete actions), drawn as one square that moves with `pos`.

`make_parts(image_size, nuisance=None, randomize=False)` is the factory the config names
(`env.factory._target_=userenv.make_parts`); it returns `certgym.apps.EnvParts`.
"""

from __future__ import annotations

import dataclasses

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


def wrong_parts(image_size: int, nuisance=None, randomize: bool = False) -> EnvParts:
    """`make_parts` with a System whose push is 3 times the env's: a model of another loop,
    which the sampled check must catch."""
    parts = make_parts(image_size, nuisance, randomize)
    system = dataclasses.replace(parts.system, inputs=(-3 * FORCE, 3 * FORCE))
    return EnvParts(parts.scene, system, parts.env)


def not_parts(image_size: int) -> str:
    """A factory that returns the wrong thing (for the error-message test)."""
    return "scene"


# ---------------------------------------------------------------------------------------------
# Two more user envs (the custom-env audit, tests/test_user_env_audit.py), built from the README
# alone: a continuous action with a state-dependent scale, and a discrete action with a rotating
# entity, a wrapped angle and a perception nuisance.

ZOOM_DT, ZOOM_NEAR, ZOOM_FAR, ZOOM_VMAX = 0.1, 1.0, 4.0, 0.5


def zoom_step(x, u):
    """A point that moves towards or away from the camera: depth d in [1, 4], speed v;
    u in [-1, 1] accelerates. v' = clip(v + DT u, -VMAX, VMAX), d' = clip(d + DT v', 1, 4)."""
    d, v = x[:, 0], x[:, 1]
    v = ops.clip(v + ZOOM_DT * ops.clip(u, -1.0, 1.0), -ZOOM_VMAX, ZOOM_VMAX)
    d = ops.clip(d + ZOOM_DT * v, ZOOM_NEAR, ZOOM_FAR)
    return ops.stack([d, v], -1)


class Zoom(gym.Env):
    """State [depth, v]; a Box(-1, 1) action; reward for staying at depth 2."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(1.5, 3.5), 0.0])
        self.t = 0
        return np.array(self.state), {}

    def step(self, action):
        u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        d, v = self.state
        v = float(np.clip(v + ZOOM_DT * u, -ZOOM_VMAX, ZOOM_VMAX))
        d = float(np.clip(d + ZOOM_DT * v, ZOOM_NEAR, ZOOM_FAR))
        self.state = np.array([d, v])
        self.t += 1
        return np.array(self.state), -abs(d - 2.0), False, self.t >= 50, {}


def zoom_scene(n: int, nuisance=None) -> Scene:
    """A disc at the image centre whose scale is 2 / depth (it grows as it comes closer)."""
    dot = Canvas(5, 5).disc(2.0, 2.0, 2.2, (0.9, 0.2, 0.1)).sprite()
    return Scene(
        size=n,
        state_names=("depth", "v"),
        entities=[
            Entity(
                "dot",
                dot,
                pivot=(2.0, 2.0),
                pose=lambda depth: Pose(tx=n / 2, ty=n / 2, scale=(n / 5.0) / depth),
                inputs=("depth",),
            )
        ],
        nuisance=nuisance,
        name="zoom",
    )


ZOOM_SYSTEM = System(
    name="zoom",
    state_names=("depth", "v"),
    step=zoom_step,
    action="box",
    limits={"depth": (ZOOM_NEAR, ZOOM_FAR), "v": (-ZOOM_VMAX, ZOOM_VMAX)},
)


def make_zoom(image_size: int, nuisance=None, randomize: bool = False) -> EnvParts:
    scene = zoom_scene(image_size, nuisance)
    env = EntityLayerObservation(
        Zoom(),
        scene,
        velocities=("v",),
        velocity_bounds=((-ZOOM_VMAX,), (ZOOM_VMAX,)),
        randomize=randomize,
    )
    return EnvParts(scene, ZOOM_SYSTEM, env)


SPIN_DT, SPIN_WMAX = 0.2, 2.0


def spin_step(x, u):
    """A wheel: omega' = clip(omega + DT u, -2, 2), theta' = theta + DT omega' (the env wraps
    theta into [-pi, pi); the verified model does not, System.wrapped says so)."""
    theta, omega = x[:, 0], x[:, 1]
    omega = ops.clip(omega + SPIN_DT * u, -SPIN_WMAX, SPIN_WMAX)
    return ops.stack([theta + SPIN_DT * omega, omega], -1)


def wrap_angle(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


class Spin(gym.Env):
    """State [theta, omega]; action 0, 1, 2: torque -1, 0, +1; theta wrapped into [-pi, pi)."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(-np.pi, np.pi), 0.0])
        self.t = 0
        return np.array(self.state), {}

    def step(self, action):
        u = float(int(action) - 1)
        theta, omega = self.state
        omega = float(np.clip(omega + SPIN_DT * u, -SPIN_WMAX, SPIN_WMAX))
        theta = wrap_angle(theta + SPIN_DT * omega)
        self.state = np.array([theta, omega])
        self.t += 1
        return np.array(self.state), -abs(theta), False, self.t >= 50, {}


def spin_scene(n: int, nuisance=None) -> Scene:
    """A bar turning about the image centre by theta (a hub drawn below it, static)."""
    bar = Canvas(3, 8).rect(0.5, 0.0, 1.5, 7.0, (0.1, 0.2, 0.9)).sprite()
    hub = Canvas(n, n).disc(n / 2 - 0.5, n / 2 - 0.5, 1.2, (0.3, 0.3, 0.3)).sprite()
    return Scene(
        size=n,
        state_names=("theta", "omega"),
        entities=[
            Entity("hub", hub, pivot=(0.0, 0.0), pose=lambda: Pose(tx=0.5, ty=0.5)),
            Entity(
                "bar",
                bar,
                pivot=(1.0, 7.0),
                pose=lambda theta: Pose(angle=theta, tx=n / 2, ty=n / 2, scale=n / 16),
                inputs=("theta",),
            ),
        ],
        nuisance=nuisance,
        name="spin",
    )


SPIN_SYSTEM = System(
    name="spin",
    state_names=("theta", "omega"),
    step=spin_step,
    action="discrete",
    inputs=(-1.0, 0.0, 1.0),
    wrapped=("theta",),
    limits={"omega": (-SPIN_WMAX, SPIN_WMAX)},
)

SPIN_NUISANCE = {"camera_dx": (-0.5, 0.5), "camera_rot": (-0.05, 0.05), "brightness": (-0.05, 0.05)}


def make_spin(image_size: int, nuisance=None, randomize: bool = False) -> EnvParts:
    scene = spin_scene(image_size, nuisance)
    env = EntityLayerObservation(
        Spin(),
        scene,
        velocities=("omega",),
        velocity_bounds=((-SPIN_WMAX,), (SPIN_WMAX,)),
        randomize=randomize,
    )
    return EnvParts(scene, SPIN_SYSTEM, env)
