"""Shared test helpers (importable as `helpers`): the soundness assertion, random boxes and
random affine LinearBounds inputs."""

from __future__ import annotations

import math

import torch

from certgym.bounds import DTYPE, Box, LinearBounds

TOL = 1e-9


def assert_within(value, lower, upper, tol=TOL, what="value"):
    """lower - tol <= value <= upper + tol everywhere, with the worst offender in the message."""
    below = (lower - tol - value).max().item()
    above = (value - upper - tol).max().item()
    assert below <= 0 and above <= 0, f"{what} escapes its bounds by {max(below, above) + tol:.3e}"


def random_affine(
    box: Box,
    n: int,
    g: torch.Generator,
    scale: float = 1.0,
    slack: float = 0.5,
    offset: float = 0.0,
) -> LinearBounds:
    """LinearBounds of shape (B, n): a random affine centre a.z + b with random, valid lower and
    upper planes around it (a plane below by c.(z - zc) + e with e >= |c|.r, and so on)."""
    B, d = box.lo.shape
    a = torch.randn(B, n, d, generator=g, dtype=DTYPE) * scale
    b = torch.randn(B, n, generator=g, dtype=DTYPE) * scale + offset
    zc, r = box.centre[:, None], box.radius[:, None]

    def side():
        c = torch.randn(B, n, d, generator=g, dtype=DTYPE) * scale * slack
        e = (c.abs() * r).sum(-1) + torch.rand(B, n, generator=g, dtype=DTYPE) * slack * scale
        keep = torch.rand(B, n, generator=g) < 0.7  # some elements are exact
        c, e = c * keep[..., None], e * keep
        return c, e

    cl, el = side()
    cu, eu = side()
    lA, lb = a - cl, b + (cl * zc).sum(-1) - el
    uA, ub = a + cu, b - (cu * zc).sum(-1) + eu
    return LinearBounds(lA, lb, uA, ub, box)


def sample_inside(x: LinearBounds, z: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Values of x at points z (B, m, d): a point between the lower and upper function, the
    extremes included (the first third at the lower, the second third at the upper)."""
    lo, hi = x.evaluate(z)
    t = torch.rand(lo.shape, generator=g, dtype=DTYPE)
    m = z.shape[1]
    t[:, : m // 3] = 0.0
    t[:, m // 3 : 2 * m // 3] = 1.0
    return lo + t * (hi - lo)


def random_box(
    d: int, g: torch.Generator, width: float, centre: float = 0.0, batch: int = 2
) -> Box:
    c = centre + torch.randn(batch, d, generator=g, dtype=DTYPE)
    w = torch.rand(batch, d, generator=g, dtype=DTYPE)
    w = w / w.sum(-1, keepdim=True) * width
    return Box(c - w / 2, c + w / 2)


def sample_box(box: Box, n: int, g: torch.Generator) -> torch.Tensor:
    """n >= 2^d points per box: every corner, then uniform points."""
    return box.sample(max(n, 2**box.dim), generator=g, corners=True)


PI4 = 4 * math.pi
