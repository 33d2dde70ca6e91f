"""Poses: similarity transforms from a sprite's texel frame to the image, written once.

Holds `Pose` (rotation about a pivot, uniform scale, translation), `compose` (chains such as
Acrobot's second link riding on the first, and the camera applied over everything) and
`inverse_map` (image point -> sprite point, the `T_mu^-1` of the paper's Definition of a
geometric transformation). Every function uses only `certgym.bounds.ops` and arithmetic, so it
runs unchanged on tensors (rendering), Intervals (per-cell pixel bounds) and LinearBounds.

Geometry (the convention of `certgym.scene`). Points are (x, y), x to the right and y down, in
pixels; the pixel in column x and row y has its centre at image point (x + 0.5, y + 0.5), and
a sprite's texel in column x and row y at sprite point (x, y). A pose places sprite point q
at image point

    p = t + s R(angle) (q - pivot),   R(a) (x, y) = (x cos a + y sin a, -x sin a + y cos a),

so a positive angle turns counterclockwise as seen on the screen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from certgym.bounds import ops


@dataclass(frozen=True)
class Pose:
    """A similarity transform: `p = (tx, ty) + scale * R(angle) (q - pivot)`.

    Args:
        angle: rotation in radians, counterclockwise on the screen.
        tx, ty: where the entity's pivot lands, (x, y) in the parent's sprite frame (or the
            image, for root entities), y down.
        scale: uniform scale factor.

    Fields may be numbers, tensors of shape (B,), Intervals or LinearBounds; the pivot lives
    with the entity, not the pose.

    Example:
        >>> import math
        >>> x, y = apply(Pose(angle=math.pi / 2, tx=10.0, ty=10.0), (0.0, 0.0), (0.0, 1.0))
        >>> round(float(x), 9), round(float(y), 9)  # the point below the pivot moves right
        (11.0, 10.0)
    """

    angle: Any = 0.0
    tx: Any = 0.0
    ty: Any = 0.0
    scale: Any = 1.0

    FIELDS = ("angle", "tx", "ty", "scale")


def _rotate(angle, x, y):
    c, s = ops.cos(angle), ops.sin(angle)
    return x * c + y * s, y * c - x * s


def _is_zero(v) -> bool:
    return isinstance(v, (int, float)) and v == 0


def _is_one(v) -> bool:
    return isinstance(v, (int, float)) and v == 1


def compose(outer: Pose, outer_pivot: tuple[float, float], inner: Pose) -> Pose:
    """The pose of `outer ∘ inner`: inner maps a sprite into the outer frame, whose own pivot
    is `outer_pivot`. The composite keeps the inner sprite's pivot.

    t = t_o + s_o R(a_o) (t_i - pivot_o),  s = s_o s_i,  angle = a_o + a_i.
    """
    dx, dy = inner.tx - outer_pivot[0], inner.ty - outer_pivot[1]
    if not _is_zero(outer.angle):
        dx, dy = _rotate(outer.angle, dx, dy)
    if not _is_one(outer.scale):
        dx, dy = dx * outer.scale, dy * outer.scale
    angle = inner.angle if _is_zero(outer.angle) else outer.angle + inner.angle
    if _is_zero(inner.angle):
        angle = outer.angle
    scale = inner.scale if _is_one(outer.scale) else outer.scale * inner.scale
    return Pose(angle=angle, tx=dx + outer.tx, ty=dy + outer.ty, scale=scale)


def apply(pose: Pose, pivot: tuple[float, float], q: tuple[Any, Any]):
    """Image point (x, y) of sprite point q = (x, y)."""
    x, y = q[0] - pivot[0], q[1] - pivot[1]
    if not _is_zero(pose.angle):
        x, y = _rotate(pose.angle, x, y)
    if not _is_one(pose.scale):
        x, y = x * pose.scale, y * pose.scale
    return x + pose.tx, y + pose.ty


def inverse_map(pose: Pose, pivot: tuple[float, float], p: tuple[Any, Any]):
    """Sprite point q = (x, y) of image point p = (x, y):
    `q = pivot + R(-angle) (p - t) / scale`."""
    dx, dy = p[0] - pose.tx, p[1] - pose.ty
    if not _is_zero(pose.angle):
        dx, dy = _rotate(-pose.angle, dx, dy)
    if not _is_one(pose.scale):
        inv = 1.0 / pose.scale
        dx, dy = dx * inv, dy * inv
    return dx + pivot[0], dy + pivot[1]


def camera_pose(centre: tuple[float, float], dx=0.0, dy=0.0, rot=0.0) -> tuple[Pose, tuple]:
    """The camera nuisance as an outer pose: rotate by `rot` about the image centre, then
    shift by (dx, dy) pixels. Returns the pose and the pivot it rotates about."""
    return Pose(angle=rot, tx=centre[0] + dx, ty=centre[1] + dy), centre
