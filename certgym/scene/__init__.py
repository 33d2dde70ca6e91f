"""Scenes: entities, poses, sprites, the batched renderer and the built-in scenes."""

from certgym.scene.builtin import STATE_NAMES, VELOCITIES, canonical_name, make_scene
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
    "Scene",
    "bilinear",
    "canonical_name",
    "make_scene",
    "render",
]
