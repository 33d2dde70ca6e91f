"""certgym: formal reachability certificates for pixel-input RL controllers.

Importing certgym registers `certgym/CartPole-v1`, `certgym/Pendulum-v1` and
`certgym/Acrobot-v1` with Gymnasium. The public names are few:

- `EntityLayerObservation`, `make_env`: the pixel-observation wrapper and built-in envs;
- `Scene`, `Entity`, `Pose`, `Canvas`, `render`, `make_scene`: entity-layer scenes;
- `Box`, `LinearBounds`, `ops`: the bound engine.
"""

from certgym.bounds import Box, LinearBounds, ops
from certgym.envs import make_env, register_envs
from certgym.scene import Canvas, Entity, Pose, Scene, make_scene, render
from certgym.wrappers import EntityLayerObservation

register_envs()

__version__ = "0.1.0"
__all__ = [
    "Box",
    "Canvas",
    "Entity",
    "EntityLayerObservation",
    "LinearBounds",
    "Pose",
    "Scene",
    "make_env",
    "make_scene",
    "ops",
    "render",
]
