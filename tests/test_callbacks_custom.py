"""CertCallback for your own environment: a 1-D point mass registered nowhere, with its own
scene (a sprite that moves with the position) and System, verified during PPO training, in the
training process and in the background; and the errors that name a bad value."""

from __future__ import annotations

import multiprocessing as mp
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.callbacks import BaseCallback
from test_callbacks import tiny_ppo, with_capture

from certgym import Canvas, Entity, EntityLayerObservation, Pose, Scene, ops
from certgym.callbacks import CertCallback
from certgym.dynamics import System, get_system
from certgym.envs import make_env
from certgym.reach import ReachConfig

warnings.filterwarnings("ignore", category=UserWarning)
SIZE = 10
BOX = {"pos": (-0.2, 0.2), "vel": (-0.1, 0.1)}


class PointMass(gym.Env):
    """A damped point mass on a line, pushed left or right; the episode ends past |pos| = 2."""

    def __init__(self):
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = spaces.Discrete(2)
        self.state = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(-1.0, 1.0), 0.0])
        return self.state.copy(), {}

    def step(self, action):
        pos, vel = self.state
        vel = min(max(0.9 * vel + 0.1 * (-1.0, 1.0)[int(action)], -1.0), 1.0)
        pos = pos + 0.1 * vel
        self.state = np.array([pos, vel])
        return self.state.copy(), -abs(pos), bool(abs(pos) > 2.0), False, {}


def point_mass_step(x, u):
    """PointMass.step, written once with certgym.ops."""
    pos, vel = x[:, 0], x[:, 1]
    vel = ops.clamp(0.9 * vel + 0.1 * u, -1.0, 1.0)
    return ops.stack([pos + 0.1 * vel, vel], -1)


SYSTEM = System(
    name="point mass",
    state_names=("pos", "vel"),
    step=point_mass_step,
    action="discrete",
    inputs=(-1.0, 1.0),
    limits={"vel": (-1.0, 1.0)},
)
SCENE = Scene(
    size=SIZE,
    state_names=("pos", "vel"),
    entities=[
        Entity(
            "mass",
            Canvas(4, 4).rect(0.0, 0.0, 3.0, 3.0, (0.1, 0.2, 0.8)).sprite(),
            pivot=(1.5, 1.5),
            pose=lambda pos: Pose(tx=5.0 + 2.0 * pos, ty=5.0),
            inputs=("pos",),
        )
    ],
    name="point mass",
)


class WaitBeforeDue(BaseCallback):
    """Before CertCallback: lets a background run finish before the next is due (no skips)."""

    def __init__(self, cert):
        super().__init__()
        self.cert = cert

    def _on_step(self):
        if self.num_timesteps % self.cert.every == 0:
            assert self.cert.wait(timeout=120)
        return True


def wrapped():
    return EntityLayerObservation(
        PointMass(), SCENE, velocities=("vel",), velocity_bounds=([-1.0], [1.0])
    )


@pytest.mark.parametrize("background", [False, True])
def test_an_env_registered_nowhere_is_verified_during_training(background):
    if background and "fork" not in mp.get_all_start_methods():
        pytest.skip("the worker inherits the scene's lambda by forking")
    env = wrapped()
    model = tiny_ppo(TimeLimit(env, 50), center=env)
    cap = with_capture(model)
    cert = CertCallback(
        scene=SCENE,
        system=SYSTEM,
        env=wrapped(),
        initial_box=BOX,
        horizon=3,
        every=128,
        properties={"pos": (-2.0, 2.0), "vel": (-1.0, 1.0)},
        config=ReachConfig(max_cells=8, split_depth=2, n_samples=200, progress=False),
        background=background,
    )
    model.learn(total_timesteps=256, callback=[WaitBeforeDue(cert), cert])
    assert [r["timesteps"] for r in cert.results] == [128, 256]
    assert all(not r["failed"] and r["escapes"] == 0 for r in cert.results)
    assert all(p["status"] == "verified" for r in cert.results for p in r["properties"])
    assert cert.last_result.horizon_done == 3
    kv = cap.cert()[-1][1]
    assert kv["cert/escapes"] == 0 and kv["cert/property/pos"] == 1
    assert kv["cert/width/pos"] > 0.4  # the initial box is 0.4 wide, and it cannot shrink here
    assert mp.active_children() == []


def test_the_scene_defaults_to_the_wrappers():
    cert = CertCallback(env=wrapped(), system=SYSTEM, initial_box=BOX)
    assert cert.scene is SCENE and cert.image_size == SIZE and cert.env_name is None


def test_your_own_env_bad_input():
    env = wrapped()
    with pytest.raises(TypeError, match="env is needed: a built-in environment name"):
        CertCallback(initial_box=BOX)
    with pytest.raises(TypeError, match="env must be a built-in environment name or the "):
        CertCallback(env=PointMass(), system=SYSTEM, initial_box=BOX)
    with pytest.raises(TypeError, match=r"needs system=certgym.dynamics.System\(...\)"):
        CertCallback(env=env, initial_box=BOX)
    with pytest.raises(TypeError, match="system must be a certgym.dynamics.System, got function"):
        CertCallback(env=env, system=point_mass_step, initial_box=BOX)
    with pytest.raises(TypeError, match="scene must be a certgym Scene, got str"):
        CertCallback(scene="point mass", env=env, system=SYSTEM, initial_box=BOX)
    with pytest.raises(ValueError, match=r"the system's state \('theta', 'theta_dot'\) differs"):
        CertCallback(env=env, system=get_system("pendulum"), initial_box=BOX)
    with pytest.raises(ValueError, match=r"env renders \('theta', 'theta_dot'\) at 10 px"):
        CertCallback(scene=SCENE, env=make_env("pendulum", 10), system=SYSTEM, initial_box=BOX)
    with pytest.raises(ValueError, match="image_size=25 but the scene is 10 px"):
        CertCallback(env=env, image_size=25, system=SYSTEM, initial_box=BOX)
    with pytest.raises(ValueError, match=r"initial_box needs \('pos', 'vel'\); .*unknown \['x'\]"):
        CertCallback(env=env, system=SYSTEM, initial_box={"pos": (0, 1), "vel": (0, 0), "x": 0})
    with pytest.raises(ValueError, match=r"properties on unknown state variables \['theta'\]"):
        CertCallback(env=env, system=SYSTEM, initial_box=BOX, properties={"theta": (0, 1)})
