"""certgym: formal reachability certificates for pixel-input RL controllers.

Importing certgym registers `certgym/CartPole-v1`, `certgym/Pendulum-v1` and
`certgym/Acrobot-v1` with Gymnasium, and imports nothing heavy: the entry points are strings
(`certgym.envs:make_env`), and the public names load on first use (PEP 562), so that
`import certgym` stays free of torch and the apps can report a bad configuration at once.
The public names are few:

- `EntityLayerObservation`, `make_env`: the pixel-observation wrapper and built-in envs;
- `Scene`, `Entity`, `Pose`, `Canvas`, `render`, `make_scene`: entity-layer scenes;
- `Box`, `LinearBounds`, `ops`: the bound engine.

    >>> import sys, certgym
    >>> "certgym/Pendulum-v1" in __import__("gymnasium").registry
    True
    >>> certgym.Pose.__name__           # loads certgym.scene on first use
    'Pose'
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> (module, attribute); loaded on first attribute access
_LAZY = {
    "Box": ("certgym.bounds", "Box"),
    "LinearBounds": ("certgym.bounds", "LinearBounds"),
    "ops": ("certgym.bounds", "ops"),
    "make_env": ("certgym.envs", "make_env"),
    "register_envs": ("certgym.envs", "register_envs"),
    "Canvas": ("certgym.scene", "Canvas"),
    "Entity": ("certgym.scene", "Entity"),
    "Pose": ("certgym.scene", "Pose"),
    "Scene": ("certgym.scene", "Scene"),
    "make_scene": ("certgym.scene", "make_scene"),
    "render": ("certgym.scene", "render"),
    "EntityLayerObservation": ("certgym.wrappers", "EntityLayerObservation"),
}
# submodules reachable as attributes (`certgym.envs.GYM_ID`) after a bare `import certgym`
_SUBMODULES = (
    "apps",
    "bounds",
    "callbacks",
    "dynamics",
    "envs",
    "options",
    "parallel",
    "perception",
    "plotting",
    "policy",
    "reach",
    "scene",
    "utils",
    "wrappers",
)

# The registered environments, torch-free (the same figures as certgym.envs; a test checks):
# Gymnasium id -> (built-in name, max_episode_steps, reward_threshold).
REGISTERED = {
    "CartPole-v1": ("cartpole", 500, 475.0),
    "Pendulum-v1": ("pendulum", 200, None),
    "Acrobot-v1": ("acrobot", 500, -100.0),
}


def _register() -> None:
    import gymnasium as gym

    for gid, (name, steps, threshold) in REGISTERED.items():
        cid = f"certgym/{gid}"
        if cid in gym.registry:
            continue
        gym.register(
            id=cid,
            entry_point="certgym.envs:make_env",
            kwargs={"env": name},
            max_episode_steps=steps,
            reward_threshold=threshold,
        )


_register()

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


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value  # later look-ups skip __getattr__
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"certgym.{name}")
    raise AttributeError(f"module 'certgym' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(_SUBMODULES))
