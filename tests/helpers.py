"""Shared test helpers (importable as `helpers`): the soundness assertion, random boxes and
random affine LinearBounds inputs.

The bound engine is sound to the last ulp (issue 10), so its tests run at tolerance 0:
`assert_within` defaults to 0. `TOL` (1e-9) stays for the CROWN and dynamics tests
(tests/policy, tests/dynamics), whose tolerance the back-substitution's own rounding decides.

For tolerance 0 the sampled inputs must lie inside the exact input bounds, so the random
boxes, input bounds and sample points are dyadic numbers with few bits (`_dyadic`): every
product and sum in evaluating the input's bound functions is then exact in float64.
"""

from __future__ import annotations

import math

import torch

from certgym.bounds import DTYPE, Box, LinearBounds

TOL = 1e-9  # CROWN and dynamics tests only (see the module docstring)
TOL_EXACT = 0.0


def _dyadic(t: torch.Tensor, bits: int) -> torch.Tensor:
    """t rounded to a multiple of 2^-bits (exact in float64 for |t| < 2^(52 - bits))."""
    return torch.round(t * 2.0**bits) / 2.0**bits


def assert_within(value, lower, upper, tol=TOL_EXACT, what="value"):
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
    # coefficients with 10 fractional bits, offsets with 30: with dyadic boxes and samples
    # (20 bits) every evaluation of these planes is exact
    a = _dyadic(torch.randn(B, n, d, generator=g, dtype=DTYPE) * scale, 10)
    b = _dyadic(torch.randn(B, n, generator=g, dtype=DTYPE) * scale + offset, 30)
    zc, r = box.centre[:, None], box.radius[:, None]

    def side():
        c = _dyadic(torch.randn(B, n, d, generator=g, dtype=DTYPE) * scale * slack, 10)
        e = (c.abs() * r).sum(-1) + torch.rand(B, n, generator=g, dtype=DTYPE) * slack * scale
        keep = torch.rand(B, n, generator=g) < 0.7  # some elements are exact
        c, e = c * keep[..., None], _dyadic(e * keep, 30)
        return c, e

    cl, el = side()
    cu, eu = side()
    # (c . zc) is exact: zc has 21 bits, c 10; the offsets get 30 bits, below the lower plane
    # (above the upper) by at least e >= |c| . r when rounded outward
    lA, lb = a - cl, torch.floor((b + (cl * zc).sum(-1) - el) * 2.0**30) / 2.0**30
    uA, ub = a + cu, torch.ceil((b - (cu * zc).sum(-1) + eu) * 2.0**30) / 2.0**30
    return LinearBounds(lA, lb, uA, ub, box)


def exact_evaluate(x: LinearBounds, z: torch.Tensor):
    """x's lower and upper functions at z (B, m, d) without outward rounding: exact for the
    dyadic inputs above (use `x.evaluate` for the bounds an op produced)."""
    B, d = x.box.lo.shape
    lo = torch.einsum("bkd,bmd->bmk", x.lA.reshape(B, -1, d), z) + x.lb.reshape(B, 1, -1)
    hi = torch.einsum("bkd,bmd->bmk", x.uA.reshape(B, -1, d), z) + x.ub.reshape(B, 1, -1)
    shape = (B, z.shape[1]) + tuple(x.shape[1:])
    lo = torch.maximum(lo, x.lo.reshape(B, 1, -1)).reshape(shape)
    hi = torch.minimum(hi, x.hi.reshape(B, 1, -1)).reshape(shape)
    return lo, hi


def sample_inside(x: LinearBounds, z: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Values of x at points z (B, m, d): a point between the lower and upper function, the
    extremes included (the first third at the lower, the second third at the upper)."""
    lo, hi = exact_evaluate(x, z)
    t = torch.rand(lo.shape, generator=g, dtype=DTYPE)
    m = z.shape[1]
    t[:, : m // 3] = 0.0
    t[:, m // 3 : 2 * m // 3] = 1.0
    return torch.minimum(torch.maximum(lo + t * (hi - lo), lo), hi)


def random_box(
    d: int, g: torch.Generator, width: float, centre: float = 0.0, batch: int = 2
) -> Box:
    c = centre + torch.randn(batch, d, generator=g, dtype=DTYPE)
    w = torch.rand(batch, d, generator=g, dtype=DTYPE)
    w = w / w.sum(-1, keepdim=True) * width
    # dyadic corners (20 fractional bits), so that centres (21 bits) stay exact
    return Box(_dyadic(c - w / 2, 20), _dyadic(c - w / 2, 20) + _dyadic(w, 20))


def sample_box(box: Box, n: int, g: torch.Generator) -> torch.Tensor:
    """n >= 2^d points per box: every corner, then uniform points (dyadic, 20 bits, inside)."""
    z = box.sample(max(n, 2**box.dim), generator=g, corners=True)
    z = _dyadic(z, 20)
    return torch.minimum(torch.maximum(z, box.lo[:, None]), box.hi[:, None])


PI4 = 4 * math.pi
