"""Built-in scenes for CartPole-v1, Pendulum-v1 and Acrobot-v1, at any size from 8 to 4096 px.

Holds `cartpole_scene`, `pendulum_scene`, `acrobot_scene`, their registry `SCENES`,
`make_scene` (look-up by name or Gymnasium id; `canonical_name` and `ALIASES` map
'CartPole-v1' or 'certgym/CartPole-v1' to 'cartpole'), and per scene `STATE_NAMES` (the
environment's state vector, in Gymnasium's order) and `VELOCITIES` (the state components one
image does not show; `certgym.envs.make_env` appends them to the observation by default).

Colours and proportions follow Gymnasium's own `render()`; the frames are square and chosen so
the whole system stays in view over the states the environments visit:

- CartPole: the frame spans x in [-2.65, 2.65] m, so the cart (0.4 m wide) stays fully in view
  for |x| <= 2.4, the range where the episode is alive. The pole (1 m above the axle) rides on
  the cart. A pole that falls far over near the edge, or a cart beyond |x| = 2.65, is cut off
  at the frame; rendering and bounds stay defined there (transparent outside the frame).
- Pendulum: the frame spans 1.2 m around the pivot; the 1 m rod is in view at every angle.
- Acrobot: the frame spans 2.2 m around the base, as in Gymnasium; both links (2 m reach)
  are in view at every pair of angles.

State -> pose maps are the paper's: Pendulum and the first Acrobot link rotate by their
angle about the pivot; the second link rotates by theta2 and rides on the tip of the first
(the paper's mu_2); the cart translates by x and the pole rotates by -theta on the cart.
"""

from __future__ import annotations

import math

from certgym.scene.scene import Entity, Scene, check_size
from certgym.scene.sprites import Canvas
from certgym.scene.transforms import Pose

WHITE = (1.0, 1.0, 1.0)
BLACK = (0.0, 0.0, 0.0)


def _rgb(r, g, b):
    return (r / 255.0, g / 255.0, b / 255.0)


class _Sprite:
    """A canvas laid out around a pivot: shapes are given in pixels relative to the pivot
    (x right, y down) and fit in [u0, u1] x [v0, v1], with at least one transparent texel of
    margin on every side."""

    def __init__(self, u0: float, v0: float, u1: float, v1: float):
        # The pivot sits on a texel centre, so a shape centred on it rasterises symmetrically.
        self.ox, self.oy = float(math.ceil(1.0 - u0)), float(math.ceil(1.0 - v0))
        self.canvas = Canvas(math.ceil(u1 + self.ox) + 2, math.ceil(v1 + self.oy) + 2)

    @property
    def pivot(self):
        return (self.ox, self.oy)

    def rect(self, u0, v0, u1, v1, colour):
        self.canvas.rect(u0 + self.ox, v0 + self.oy, u1 + self.ox, v1 + self.oy, colour)
        return self

    def disc(self, u, v, r, colour):
        self.canvas.disc(u + self.ox, v + self.oy, r, colour)
        return self

    def capsule(self, u0, v0, u1, v1, r, colour):
        self.canvas.capsule(u0 + self.ox, v0 + self.oy, u1 + self.ox, v1 + self.oy, r, colour)
        return self


STATE_NAMES = {
    "cartpole": ("x", "x_dot", "theta", "theta_dot"),
    "pendulum": ("theta", "theta_dot"),
    "acrobot": ("theta1", "theta2", "dtheta1", "dtheta2"),
}
VELOCITIES = {
    "cartpole": ("x_dot", "theta_dot"),
    "pendulum": ("theta_dot",),
    "acrobot": ("dtheta1", "dtheta2"),
}


def cartpole_scene(size: int, nuisance=None) -> Scene:
    """Rail, cart and pole (with its axle), as in Gymnasium's CartPole-v1 render."""
    N = check_size(size, "cartpole_scene")
    k = N / (2 * 2.65)  # pixels per metre
    cx, track_y = N / 2.0, math.floor(0.6 * N) + 0.5  # the rail on a pixel row
    cw, ch = 0.4 * k, 0.24 * k  # Gymnasium: 50 x 30 px at 125 px/m
    pw = max(0.08 * k, 1.0)  # pole width, at least one pixel
    pl = 1.0 * k  # pole length above the axle (2 * half-length)
    axle = 0.06 * k  # axle above the cart centre (cart height / 4)
    rail_w = 1.0

    rail = _Sprite(-0.75 * N, -rail_w / 2, 0.75 * N, rail_w / 2)
    rail.rect(-0.75 * N, -rail_w / 2, 0.75 * N, rail_w / 2, BLACK)
    cart = _Sprite(-cw / 2, -ch / 2, cw / 2, ch / 2).rect(-cw / 2, -ch / 2, cw / 2, ch / 2, BLACK)
    pole = _Sprite(-pw / 2, -(pl - pw / 2), pw / 2, pw / 2)
    pole.rect(-pw / 2, -(pl - pw / 2), pw / 2, pw / 2, _rgb(202, 152, 101))
    pole.disc(0.0, 0.0, pw / 2, _rgb(129, 132, 203))
    cart_pivot = cart.pivot

    entities = [
        Entity("rail", rail.canvas.sprite(), rail.pivot, lambda: Pose(tx=cx, ty=track_y)),
        Entity(
            "cart",
            cart.canvas.sprite(),
            cart.pivot,
            lambda x: Pose(tx=x * k + cx, ty=track_y),
            inputs=("x",),
        ),
        Entity(
            "pole",
            pole.canvas.sprite(),
            pole.pivot,
            lambda theta: Pose(angle=-theta, tx=cart_pivot[0], ty=cart_pivot[1] - axle),
            inputs=("theta",),
            parent="cart",
        ),
    ]
    return Scene(N, STATE_NAMES["cartpole"], entities, WHITE, nuisance, name="CartPole-v1")


def pendulum_scene(size: int, nuisance=None) -> Scene:
    """The rod (with rounded ends and the black axle), as in Gymnasium's Pendulum-v1 render."""
    N = check_size(size, "pendulum_scene")
    k = N / 2.4
    r, length = 0.1 * k, 1.0 * k
    rod = _Sprite(-r, -length - r, r, r)
    rod.capsule(0.0, 0.0, 0.0, -length, r, _rgb(204, 77, 77))
    rod.disc(0.0, 0.0, 0.05 * k, BLACK)
    c = N / 2.0
    entities = [
        Entity(
            "rod",
            rod.canvas.sprite(),
            rod.pivot,
            lambda theta: Pose(angle=theta, tx=c, ty=c),
            inputs=("theta",),
        ),
    ]
    return Scene(N, STATE_NAMES["pendulum"], entities, WHITE, nuisance, name="Pendulum-v1")


def acrobot_scene(size: int, nuisance=None) -> Scene:
    """Two links with their joints, as in Gymnasium's Acrobot-v1 render."""
    N = check_size(size, "acrobot_scene")
    k = N / 4.4
    hw, length, jr = 0.1 * k, 1.0 * k, 0.1 * k

    def link():
        s = _Sprite(-max(hw, jr), -jr, max(hw, jr), length)
        s.rect(-hw, 0.0, hw, length, _rgb(0, 204, 204))
        s.disc(0.0, 0.0, jr, _rgb(204, 204, 0))
        return s

    l1, l2 = link(), link()
    c = N / 2.0
    tip = (l1.pivot[0], l1.pivot[1] + length)
    entities = [
        Entity(
            "link1",
            l1.canvas.sprite(),
            l1.pivot,
            lambda theta1: Pose(angle=theta1, tx=c, ty=c),
            inputs=("theta1",),
        ),
        Entity(
            "link2",
            l2.canvas.sprite(),
            l2.pivot,
            lambda theta2: Pose(angle=theta2, tx=tip[0], ty=tip[1]),
            inputs=("theta2",),
            parent="link1",
        ),
    ]
    return Scene(N, STATE_NAMES["acrobot"], entities, WHITE, nuisance, name="Acrobot-v1")


SCENES = {"cartpole": cartpole_scene, "pendulum": pendulum_scene, "acrobot": acrobot_scene}
ALIASES = {"CartPole-v1": "cartpole", "Pendulum-v1": "pendulum", "Acrobot-v1": "acrobot"}


def canonical_name(env: str) -> str:
    """'cartpole' for 'cartpole', 'CartPole-v1' or 'certgym/CartPole-v1'."""
    key = env.split("/")[-1] if isinstance(env, str) else env
    key = ALIASES.get(key, key)
    if key not in SCENES:
        raise ValueError(
            f"unknown environment {env!r}; built-in ones are {sorted(SCENES)} "
            f"(or their Gymnasium ids {sorted(ALIASES)})"
        )
    return key


def make_scene(env: str, size: int, nuisance=None) -> Scene:
    """The built-in scene of `env` at `size` pixels."""
    return SCENES[canonical_name(env)](size, nuisance)
