"""Shared test helpers (importable as `helpers`): the soundness assertions, random boxes and
random affine LinearBounds inputs.

The bound engine is sound to the last ulp (issue 10), so its tests run at tolerance 0:
`assert_within` defaults to 0. Where the reference value is itself a float64 computation (a
network's forward pass), `assert_sound` decides every entry float64 puts outside its bounds
again from exact values: the network in mpmath at 200 bits (`exact_forward`) and the bound
functions in exact rationals (`exact_affine`).

For tolerance 0 the sampled inputs must lie inside the exact input bounds, so the random
boxes, input bounds and sample points are dyadic numbers with few bits (`_dyadic`): every
product and sum in evaluating the input's bound functions is then exact in float64.
"""

from __future__ import annotations

import math
from fractions import Fraction

import mpmath
import torch
from torch import nn

from certgym.bounds import DTYPE, Box, LinearBounds

TOL_EXACT = 0.0


def _dyadic(t: torch.Tensor, bits: int) -> torch.Tensor:
    """t rounded to a multiple of 2^-bits (exact in float64 for |t| < 2^(52 - bits))."""
    return torch.round(t * 2.0**bits) / 2.0**bits


def assert_within(value, lower, upper, tol=TOL_EXACT, what="value"):
    """lower - tol <= value <= upper + tol everywhere, with the worst offender in the message."""
    below = (lower - tol - value).max().item()
    above = (value - upper - tol).max().item()
    assert below <= 0 and above <= 0, f"{what} escapes its bounds by {max(below, above) + tol:.3e}"


def assert_sound(value, lower, upper, exact, what="value", most=64):
    """lower <= value <= upper at tolerance 0 in float64 (tensors of one shape). Where float64
    says no, `exact(index)` (index: a tuple into the shape) gives the exact value and bounds,
    as mpmath numbers or Fractions, and those decide; more than `most` such entries fail
    outright (rounding does not look like that)."""
    lower, upper = lower.expand_as(value), upper.expand_as(value)
    out = ((lower > value) | (value > upper)).nonzero().tolist()
    assert len(out) <= most, f"{what}: {len(out)} entries escape their bounds in float64"
    for idx in out:
        v, lo, hi = exact(tuple(idx))
        assert as_fraction(lo) <= as_fraction(v) <= as_fraction(hi), (
            f"{what} at {idx}: {float(v)!r} not in [{lo}, {hi}]"
        )


def as_fraction(x) -> Fraction:
    """An mpmath number, a Fraction or a float as an exact rational."""
    if isinstance(x, Fraction):
        return x
    if isinstance(x, mpmath.mpf):
        sign, man, exp, _ = x._mpf_
        v = Fraction(int(man)) * Fraction(2) ** int(exp)
        return -v if sign else v
    return Fraction(float(x))


def exact_affine(A, b, z) -> Fraction:
    """A . z + b in exact rationals (1-d A and z, scalar b)."""
    return sum(
        (as_fraction(float(a)) * as_fraction(float(v)) for a, v in zip(A, z, strict=True)),
        as_fraction(float(b)),
    )


_ACTS = {
    nn.ReLU: lambda v: max(v, 0),
    nn.Tanh: mpmath.tanh,
    nn.Sigmoid: lambda v: 1 / (1 + mpmath.exp(-v)),
}


def exact_forward(module: nn.Module, x: torch.Tensor) -> list:
    """The real-valued network `module` at one input `x`, in mpmath at 200 bits: its weights
    (float32 or float64) read exactly, every operation at 200 bits. Layers: Flatten, Linear,
    Conv2d, ReLU, LeakyReLU, Tanh, Sigmoid, and certgym's Affine."""
    from certgym.policy import Affine

    with mpmath.workprec(200):
        shape = tuple(x.shape)
        v = [mpmath.mpf(float(t)) for t in x.reshape(-1).tolist()]
        for m in module.modules() if isinstance(module, nn.Sequential) else [module]:
            if isinstance(m, (nn.Sequential, nn.Flatten, nn.Identity)):
                continue
            if isinstance(m, nn.Conv2d):
                v, shape = _exact_conv(m, v, shape)
            elif isinstance(m, nn.Linear):
                W = m.weight.detach().double().tolist()
                bias = m.bias.detach().double().tolist() if m.bias is not None else None
                v = [
                    mpmath.fsum(mpmath.mpf(w) * a for w, a in zip(row, v, strict=True))
                    + (mpmath.mpf(bias[i]) if bias is not None else 0)
                    for i, row in enumerate(W)
                ]
            elif isinstance(m, Affine):
                n = len(v)
                s, t, p = (
                    getattr(m, k).detach().double().reshape(-1).expand(n).tolist()
                    for k in ("scale", "shift", "pre_shift")
                )
                if m.divisor is not None:  # x / divisor first, exactly
                    v = [a / mpmath.mpf(m.divisor) for a in v]
                v = [
                    (a + mpmath.mpf(pi)) * mpmath.mpf(si) + mpmath.mpf(ti)
                    for a, si, ti, pi in zip(v, s, t, p, strict=True)
                ]
            elif isinstance(m, nn.LeakyReLU):
                k = mpmath.mpf(m.negative_slope)
                v = [a if a >= 0 else k * a for a in v]
            elif type(m) in _ACTS:
                v = [_ACTS[type(m)](a) for a in v]
            else:
                raise NotImplementedError(f"exact_forward: no exact {type(m).__name__}")
        return v


def assert_network_sound(module, inputs, y, out: LinearBounds, z, C=None, what="output"):
    """CROWN's bounds `out` on a network's outputs (C @ outputs with a specification C) hold
    at every sample: y (B, n, k) is the float64 network at `inputs` (B, n, ...), which lie at
    the points z (B, n, d) of out's box. Both the bound functions (with the interval part) and
    the concrete interval, at tolerance 0; entries float64 puts outside are decided by the
    exact network and the exact bound functions (`assert_sound`)."""
    cache = {}

    def value(b, i, k):
        if (b, i) not in cache:
            o = exact_forward(module, inputs[b, i])
            if C is not None:
                rows = torch.as_tensor(C, dtype=DTYPE).tolist()
                with mpmath.workprec(200):
                    o = [
                        mpmath.fsum(mpmath.mpf(c) * u for c, u in zip(r, o, strict=True))
                        for r in rows
                    ]
            cache[b, i] = o
        return cache[b, i][k]

    def at_point(idx):
        b, i, k = idx
        lo = max(
            exact_affine(out.lA[b, k], out.lb[b, k], z[b, i]), as_fraction(float(out.lo[b, k]))
        )
        hi = min(
            exact_affine(out.uA[b, k], out.ub[b, k], z[b, i]), as_fraction(float(out.hi[b, k]))
        )
        return value(b, i, k), lo, hi

    def concrete(idx):
        b, i, k = idx
        return (
            value(b, i, k),
            as_fraction(float(out.lower()[b, k])),
            as_fraction(float(out.upper()[b, k])),
        )

    lo, hi = out.evaluate(z)
    assert_sound(y, lo.reshape(y.shape), hi.reshape(y.shape), at_point, f"{what} (functions)")
    assert_sound(y, out.lower()[:, None], out.upper()[:, None], concrete, f"{what} (interval)")


def _exact_conv(m: nn.Conv2d, v: list, shape: tuple) -> tuple[list, tuple]:
    """nn.Conv2d (zero padding, any stride, no dilation or groups) on the flat list v of a
    (C, H, W) input, in mpmath: the flat output and its shape."""
    if m.groups != 1 or m.dilation != (1, 1) or m.padding_mode != "zeros":
        raise NotImplementedError(f"exact_forward: no exact {m}")
    C, H, W = shape[-3:]
    (kh, kw), (sh, sw), (ph, pw) = m.kernel_size, m.stride, m.padding
    Ho, Wo = (H + 2 * ph - kh) // sh + 1, (W + 2 * pw - kw) // sw + 1
    w = m.weight.detach().double().tolist()
    bias = m.bias.detach().double().tolist() if m.bias is not None else [0.0] * len(w)
    out = []
    for o in range(len(w)):
        for i in range(Ho):
            for j in range(Wo):
                terms = [
                    mpmath.mpf(w[o][c][a][b]) * v[(c * H + i * sh + a - ph) * W + j * sw + b - pw]
                    for c in range(C)
                    for a in range(kh)
                    for b in range(kw)
                    if 0 <= i * sh + a - ph < H and 0 <= j * sw + b - pw < W
                ]
                out.append(mpmath.fsum(terms) + mpmath.mpf(bias[o]))
    return out, (len(w), Ho, Wo)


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
