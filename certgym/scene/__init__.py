"""Scenes: entities, poses, sprites, the batched renderer and the built-in scenes.

`render` is the definition of the observation (what the bounds bound); `Renderer` is the same
function compiled for one scene, bit for bit, for the wrapper's per-step calls.
"""

from certgym.scene.builtin import STATE_NAMES, VELOCITIES, canonical_name, make_scene
from certgym.scene.renderer import Renderer
from certgym.scene.scene import NUISANCE, Entity, Rendered, Scene, bilinear, render
from certgym.scene.sprites import Canvas
from certgym.scene.transforms import Pose

__all__ = [
    "NUISANCE",
    "STATE_NAMES",
    "VELOCITIES",
    "Canvas",
    "Entity",
    "Pose",
    "Rendered",
    "Renderer",
    "Scene",
    "bilinear",
    "canonical_name",
    "make_scene",
    "render",
]
