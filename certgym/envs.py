"""Built-in pixel-observation environments and their Gymnasium registration.

Holds `make_env` (a classic-control environment wrapped in `EntityLayerObservation` with its
built-in scene) and `register_envs`, which `import certgym` calls to register
`certgym/CartPole-v1`, `certgym/Pendulum-v1` and `certgym/Acrobot-v1`:

    >>> import gymnasium, certgym
    >>> env = gymnasium.make("certgym/Pendulum-v1", image_size=25)
    >>> env.observation_space.shape
    (1876,)

The environments keep the original dynamics, rewards, terminations and time limits; only the
observation changes (the rendered image, then the velocity components of the state).
"""

from __future__ import annotations

import math

import gymnasium as gym
from gymnasium.envs.classic_control import AcrobotEnv, CartPoleEnv, PendulumEnv

from certgym.scene.builtin import STATE_NAMES, VELOCITIES, canonical_name, make_scene
from certgym.scene.scene import Scene
from certgym.wrappers import EntityLayerObservation

BASE = {"cartpole": CartPoleEnv, "pendulum": PendulumEnv, "acrobot": AcrobotEnv}
GYM_ID = {"cartpole": "CartPole-v1", "pendulum": "Pendulum-v1", "acrobot": "Acrobot-v1"}
MAX_STEPS = {"cartpole": 500, "pendulum": 200, "acrobot": 500}
REWARD_THRESHOLD = {"cartpole": 475.0, "pendulum": None, "acrobot": -100.0}
# Gymnasium's own observation bounds of the velocity components.
VELOCITY_BOUNDS = {
    "cartpole": ((-math.inf, -math.inf), (math.inf, math.inf)),
    "pendulum": ((-8.0,), (8.0,)),
    "acrobot": ((-4 * math.pi, -9 * math.pi), (4 * math.pi, 9 * math.pi)),
}


def make_env(
    env: str,
    image_size: int = 25,
    velocities: bool = True,
    flatten: bool = True,
    nuisance: dict | None = None,
    randomize: bool = False,
    render_mode: str | None = None,
    render_scale: int = 1,
    scene: Scene | None = None,
) -> EntityLayerObservation:
    """The built-in pixel-observation environment `env`, without a time limit.

    `gymnasium.make` on the registered ids adds Gymnasium's usual wrappers and limits and passes
    its keyword arguments (`render_mode` included) here.

    Args:
        env: "cartpole", "pendulum", "acrobot" or their Gymnasium ids.
        image_size: image side in pixels (an integer from 8 to 4096).
        velocities: append the state's velocity components after the image.
        flatten: a flat observation (for `MlpPolicy`) or, with `velocities=False`, a
            (3, N, N) image.
        nuisance: perception nuisance box `{name: (lo, hi)}` (see `certgym.scene.NUISANCE`).
        randomize: draw the nuisance anew at every observation.
        render_mode: None or "rgb_array".
        render_scale: integer upscale of `render()`'s picture.
        scene: a prebuilt scene of this env (made by `make_scene(env, image_size, nuisance)`)
            to share between envs, e.g. for `certgym.vec_env.BatchedVecEnv`; then
            `image_size` and `nuisance` are taken from it.

    Example:
        >>> env = make_env("cartpole", image_size=10, render_mode="rgb_array", render_scale=4)
        >>> _ = env.reset(seed=0)
        >>> env.render().shape
        (40, 40, 3)
    """
    name = canonical_name(env)
    if scene is None:
        scene = make_scene(name, image_size, nuisance)
    elif not isinstance(scene, Scene):
        raise TypeError(f"make_env: scene must be a Scene, got {scene!r}")
    elif tuple(scene.state_names) != STATE_NAMES[name]:
        # Another env's scene would read this env's state vector in its own order (Acrobot's
        # angles as CartPole's x and theta) and draw a wrong picture without any error.
        raise ValueError(
            f"make_env: scene {scene.name!r} has the state {tuple(scene.state_names)}, not "
            f"{name}'s {STATE_NAMES[name]}; build it with make_scene({name!r}, ...)"
        )
    vel = VELOCITIES[name] if velocities else ()
    bounds = VELOCITY_BOUNDS[name] if velocities else None
    return EntityLayerObservation(
        BASE[name](),
        scene,
        velocities=vel,
        velocity_bounds=bounds,
        flatten=flatten,
        randomize=randomize,
        render_mode=render_mode,
        render_scale=render_scale,
    )


def _entry(name):
    def entry(**kwargs):
        return make_env(name, **kwargs)

    entry.__name__ = f"make_{name}"
    return entry


def register_envs() -> None:
    for name, gid in GYM_ID.items():
        cid = f"certgym/{gid}"
        if cid in gym.registry:
            continue
        gym.register(
            id=cid,
            entry_point=_entry(name),
            max_episode_steps=MAX_STEPS[name],
            reward_threshold=REWARD_THRESHOLD[name],
        )
