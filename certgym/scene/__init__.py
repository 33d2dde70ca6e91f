"""Scenes: entities, poses, sprites, the batched renderer and the built-in scenes.

Holds `Entity`, `Scene`, `Pose`, `Canvas`, `render` (the definition of the observation, what
the bounds bound), `Renderer` (the same function compiled for one scene, bit for bit, for the
wrapper's per-step calls), `bilinear`, `NUISANCE` and the built-in scenes (`make_scene`).

One coordinate convention everywhere: points are (x, y) with x to the right and y down, as
on the screen, and sizes are (width, height). It holds for image points, `Pose`'s (tx, ty),
an entity's `pivot`, `Canvas(width, height)` and its shapes, and `Entity.support()`. In a
sprite, the texel in column x and row y has its centre at sprite point (x, y); in the image,
the pixel in column x and row y has its centre at image point (x + 0.5, y + 0.5). Arrays are
indexed the way torch and NumPy store images, [channel, y, x]: sprites are (4, height,
width) and images (3, N, N). Positive angles turn counterclockwise on the screen.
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
