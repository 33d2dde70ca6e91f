"""Soundness and tightness of every op of the bound engine, on LinearBounds inputs.

Each property test draws a batch of random boxes (1 to 6 variables) and random affine input
bounds over them, samples at least 1000 points per box (all corners first), takes input values
anywhere between the input's lower and upper functions (their extremes included), and asserts
`lower <= f <= upper` (tolerance 0) for the op's bounds evaluated at the same point, and for
its concrete interval.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import PI4, assert_within, random_affine, random_box, sample_box, sample_inside
from hypothesis import given, settings
from hypothesis import strategies as st

from certgym.bounds import DTYPE, Box, Interval, LinearBounds, get_relaxation, ops
from certgym.bounds.relax import mccormick

N_POINTS = 1000

UNARY = {
    "sin": (ops.sin, torch.sin),
    "cos": (ops.cos, torch.cos),
    "tanh": (ops.tanh, torch.tanh),
    "sigmoid": (ops.sigmoid, torch.sigmoid),
    "relu": (ops.relu, torch.relu),
    "leaky_relu": (
        lambda v: ops.leaky_relu(v, 0.1),
        lambda v: torch.nn.functional.leaky_relu(v, 0.1),
    ),
    "clamp": (lambda v: ops.clamp(v, -0.5, 0.8), lambda v: v.clamp(-0.5, 0.8)),
    "clamp_lower": (lambda v: ops.clamp(v, min=0.3), lambda v: v.clamp(min=0.3)),
    "abs": (ops.abs, torch.abs),
    "minimum": (lambda v: ops.minimum(v, 0.2), lambda v: torch.clamp(v, max=0.2)),
    "maximum": (lambda v: ops.maximum(v, -0.2), lambda v: torch.clamp(v, min=-0.2)),
    "square": (ops.square, torch.square),
    "pow2": (lambda v: v**2, torch.square),
    "f32": (ops.f32, lambda v: v.to(torch.float32).to(DTYPE)),
    "neg": (lambda v: -v, lambda v: -v),
    "scale": (lambda v: v * -2.5 + 0.5, lambda v: v * -2.5 + 0.5),
    "rscale": (lambda v: 3.0 - 0.5 * v, lambda v: 3.0 - 0.5 * v),
    "div_const": (lambda v: v / -4.0, lambda v: v / -4.0),
}

case = st.fixed_dictionaries(
    {
        "d": st.integers(1, 6),
        "width": st.one_of(st.just(0.0), st.floats(0.0, 1e-6), st.floats(0.0, PI4)),
        "centre": st.floats(-6.0, 6.0),
        "seed": st.integers(0, 2**31 - 1),
    }
)


def _check(bounds: LinearBounds, z: torch.Tensor, value: torch.Tensor, what: str):
    lo, hi = bounds.evaluate(z)
    assert_within(value, lo, hi, what=f"{what} (linear bounds)")
    B = value.shape[0]
    assert_within(
        value,
        bounds.lower()[:, None].expand_as(value),
        bounds.upper()[:, None].expand_as(value),
        what=f"{what} (interval)",
    )
    assert bool(torch.isfinite(bounds.lA).all() and torch.isfinite(bounds.uA).all()), what
    assert B == bounds.shape[0]


@pytest.mark.parametrize("name", sorted(UNARY))
@settings(max_examples=25, deadline=None)
@given(c=case)
def test_unary_sound(name, c):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"])
    x = random_affine(box, 12, g, scale=1.0, offset=c["centre"])
    z = sample_box(box, N_POINTS, g)
    v = sample_inside(x, z, g)
    bounded, real = UNARY[name]
    _check(bounded(x), z, real(v), name)


@settings(max_examples=25, deadline=None)
@given(c=case, positive=st.booleans())
def test_reciprocal_sound(c, positive):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, min(c["width"], 2.0))
    x = random_affine(box, 12, g, scale=0.3)
    # shift every element away from 0 so the interval excludes it
    shift = (x.hi - x.lo) + 0.05 + abs(c["centre"]) * 0.1
    x = x + (shift - x.lo if positive else -shift - x.hi)
    z = sample_box(box, N_POINTS, g)
    v = sample_inside(x, z, g)
    _check(ops.reciprocal(x), z, 1.0 / v, "reciprocal")
    _check(2.0 / x, z, 2.0 / v, "constant / bounds")


BINARY = {
    "add": (lambda a, b: a + b),
    "sub": (lambda a, b: a - b),
    "mul": (lambda a, b: a * b),
}


@pytest.mark.parametrize("name", sorted(BINARY))
@settings(max_examples=30, deadline=None)
@given(c=case)
def test_binary_sound(name, c):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"])
    x = random_affine(box, 10, g, offset=c["centre"])
    y = random_affine(box, 10, g, offset=-c["centre"])
    z = sample_box(box, N_POINTS, g)
    vx, vy = sample_inside(x, z, g), sample_inside(y, z, g)
    f = BINARY[name]
    _check(f(x, y), z, f(vx, vy), name)


@settings(max_examples=30, deadline=None)
@given(c=case)
def test_division_sound(c):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, min(c["width"], 3.0))
    x = random_affine(box, 10, g, offset=c["centre"])
    y = random_affine(box, 10, g, scale=0.2)
    y = y + ((y.hi - y.lo) + 0.3 - y.lo)  # strictly positive denominators
    z = sample_box(box, N_POINTS, g)
    vx, vy = sample_inside(x, z, g), sample_inside(y, z, g)
    _check(x / y, z, vx / vy, "division")


@settings(max_examples=30, deadline=None)
@given(c=case, m=st.integers(1, 5))
def test_matmul_and_sum_sound(c, m):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"])
    x = random_affine(box, 7, g, offset=c["centre"])
    W = torch.randn(7, m, generator=g, dtype=DTYPE)
    z = sample_box(box, N_POINTS, g)
    v = sample_inside(x, z, g)
    _check(x @ W, z, v @ W, "matmul")
    _check(x.sum(1), z, v.sum(-1), "sum")
    _check(x[:, 2:5] * x[:, 0:3], z, v[..., 2:5] * v[..., 0:3], "indexed product")
    _check(
        LinearBounds.stack([x[:, 0], ops.sin(x[:, 1])], -1),
        z,
        torch.stack([v[..., 0], torch.sin(v[..., 1])], -1),
        "stack",
    )


@settings(max_examples=40, deadline=None)
@given(c=case)
def test_ops_example_function_sound(c):
    """One function written with ops runs on tensors and on LinearBounds, and its bounds hold."""

    def f(theta, thdot, u):
        return ops.sin(theta) * thdot + u / 2.0 - ops.square(ops.cos(theta)) * 0.3

    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(3, g, c["width"], centre=c["centre"])
    z = sample_box(box, N_POINTS, g)
    x = LinearBounds.variables(box)
    bounds = f(x[:, 0], x[:, 1], x[:, 2])
    value = f(z[..., 0], z[..., 1], z[..., 2])
    _check(bounds, z, value, "example function")
    assert torch.allclose(
        f(torch.tensor(0.3), torch.tensor(2.0), torch.tensor(1.0)),
        torch.sin(torch.tensor(0.3)) * 2.0 + 0.5 - torch.cos(torch.tensor(0.3)) ** 2 * 0.3,
    )


@pytest.mark.parametrize("name", ["sin", "cos"])
def test_trig_sound_on_huge_and_many_period_intervals(name):
    """Interval widths far beyond 2π and far from 0, where known verifiers break."""
    g = torch.Generator().manual_seed(1)
    op = get_relaxation(name)
    l = torch.cat(
        [torch.linspace(-50, 50, 200, dtype=DTYPE), torch.tensor([1e4, -3e3], dtype=DTYPE)]
    )
    for w in (2.3, 2.5, 3.5, math.pi, 2 * math.pi, 7.0, 4 * math.pi, 30.0):
        u = l + w
        kl, bl, ku, bu = op.lines(l, u)
        lo, hi = op.image(l, u)
        t = torch.rand(2000, 1, generator=g, dtype=DTYPE)
        v = torch.cat([l[None], u[None], l + t * (u - l)])
        f = op.f(v)
        assert_within(f, kl * v + bl, ku * v + bu, what=f"{name} lines, width {w}")
        assert_within(f, lo.expand_as(f), hi.expand_as(f), what=f"{name} image, width {w}")


def test_relaxations_sound_for_any_slope():
    """Offsets are exact for arbitrary (even silly) slopes: the basis of alpha-CROWN."""
    g = torch.Generator().manual_seed(2)
    for name in ("sin", "cos", "tanh", "sigmoid", "relu", "square", "abs"):
        op = get_relaxation(name)
        l = torch.randn(500, generator=g, dtype=DTYPE) * 3
        u = l + torch.rand(500, generator=g, dtype=DTYPE) * 8
        kl = torch.randn(500, generator=g, dtype=DTYPE) * 2
        ku = torch.randn(500, generator=g, dtype=DTYPE) * 2
        _, bl, _, bu = op.lines(l, u, slopes=(kl, ku))
        t = torch.rand(1000, 1, generator=g, dtype=DTYPE)
        v = torch.cat([l[None], u[None], l + t * (u - l)])
        f = op.f(v)
        assert_within(f, kl * v + bl, ku * v + bu, what=f"{name} with fixed slopes")


@pytest.mark.parametrize("name", ["sin", "cos", "tanh", "sigmoid", "relu", "abs", "square"])
def test_stacked_and_looped_candidates_agree_and_are_sound(name, monkeypatch):
    """Small inputs evaluate all candidate points and slopes as one tensor, large ones loop
    over them. The looped path is sound too (the property tests above run at small sizes,
    so mostly stacked), and both agree to rounding (vectorised kernels may differ in the
    last ulp)."""
    from certgym.bounds import relax

    g = torch.Generator().manual_seed(3)
    op = get_relaxation(name)
    widths = torch.tensor([0.0, 0.1, 2.0, 40.0], dtype=DTYPE).repeat(75)
    l = torch.randn(300, generator=g, dtype=DTYPE) * 3
    u = l + torch.rand(300, generator=g, dtype=DTYPE) ** 3 * widths
    k = torch.randn(300, generator=g, dtype=DTYPE)
    stacked = op.lines(l, u), op.lines(l, u, slopes=(k, -k)), op.image(l, u)
    monkeypatch.setattr(relax, "_STACK_MAX", 0)
    looped = op.lines(l, u), op.lines(l, u, slopes=(k, -k)), op.image(l, u)
    for a, b in zip(stacked, looped, strict=True):
        for x, y in zip(a, b, strict=True):
            assert torch.allclose(x, y, rtol=1e-12, atol=1e-12)
    t = torch.rand(1000, 1, generator=g, dtype=DTYPE)
    v = torch.cat([l[None], u[None], l + t * (u - l)])
    f = op.f(v)
    for kl, bl, ku, bu in looped[:2]:
        assert_within(f, kl * v + bl, ku * v + bu, what=f"{name} lines, looped")
    assert_within(f, looped[2][0].expand_as(f), looped[2][1].expand_as(f), what=f"{name} image")


# ------------------------------------------------------------------------------ tightness


SMOOTH = ("sin", "cos", "tanh", "sigmoid", "square", "reciprocal")
KINKED = ("relu", "abs")


@pytest.mark.parametrize("name", SMOOTH + KINKED)
def test_narrow_intervals_are_tight(name):
    """On intervals of width <= 0.01 the gap between the lines (at its widest over the
    interval) is at most 1.1 times the true range for smooth ops and 2 times for kinked ones,
    so a relaxation that returns [-1, 1] or an infinity fails."""
    g = torch.Generator().manual_seed(3)
    op = get_relaxation(name)
    l = torch.randn(4000, generator=g, dtype=DTYPE) * 3
    if name == "reciprocal":
        l = l.abs() + 0.2
    if name in KINKED:
        l = l * 0.003  # intervals around the kink
    u = l + torch.rand(4000, generator=g, dtype=DTYPE) * 0.01
    kl, bl, ku, bu = op.lines(l, u)
    gap = torch.maximum((ku - kl) * l + bu - bl, (ku - kl) * u + bu - bl)
    lo, hi = op.image(l, u)
    true_range = hi - lo
    factor = 1.1 if name in SMOOTH else 2.0
    assert bool(torch.isfinite(gap).all())
    assert bool((gap <= factor * true_range + 1e-12).all()), (gap / true_range).max()
    # and the image is the true range up to rounding
    t = torch.linspace(0, 1, 101, dtype=DTYPE)[:, None]
    v = torch.cat([l + t * (u - l), torch.minimum(torch.maximum(torch.zeros_like(l), l), u)[None]])
    f = op.f(v)  # (the kinks of relu and abs are at 0)
    assert bool((true_range <= (f.amax(0) - f.amin(0)) + 1e-12 + 1e-3 * (u - l) ** 2).all())


def test_mccormick_exact_at_corners():
    """The envelope (max of the lower planes, min of the upper) equals x*y at every corner, and
    the single plane LinearBounds keeps per side is exact at three of the four."""
    g = torch.Generator().manual_seed(4)
    box = random_box(2, g, 3.0, batch=64)
    lx, ly = box.lo[:, :1], box.lo[:, 1:]
    ux, uy = box.hi[:, :1], box.hi[:, 1:]
    corners = box.corners()  # (B, 4, 2)
    x, y = corners[..., 0], corners[..., 1]
    lower, upper = mccormick(lx, ux, ly, uy)
    ev = [a * x + b * y + c for a, b, c in lower + upper]
    exact = x * y
    assert torch.allclose(torch.maximum(ev[0], ev[1]), exact, atol=1e-12)
    assert torch.allclose(torch.minimum(ev[2], ev[3]), exact, atol=1e-12)
    z = LinearBounds.variables(box)
    lo, hi = (z[:, 0] * z[:, 1]).evaluate(corners)
    assert bool((((lo - exact).abs() < 1e-12).sum(1) >= 3).all())
    assert bool((((hi - exact).abs() < 1e-12).sum(1) >= 3).all())


def test_composition_never_looser_than_interval_arithmetic_on_wide_boxes():
    """CROWN-style composition, concretised, is inside plain interval arithmetic (IBP) on the
    same composed function, on wide boxes where relaxations are at their loosest."""

    def f(a, b, c):
        return (
            ops.sin(a) * b
            + ops.square(a - c)
            - ops.tanh(b) * ops.cos(c)
            + (a * b) / (ops.square(c) + 1.0)
        )

    g = torch.Generator().manual_seed(5)
    for width in (0.5, 3.0, 10.0, 30.0):
        box = random_box(3, g, width, batch=32)
        x = LinearBounds.variables(box)
        lb = f(x[:, 0], x[:, 1], x[:, 2])
        iv = Interval(box.lo, box.hi)
        ib = f(iv[:, 0], iv[:, 1], iv[:, 2])
        assert bool((lb.lower() >= ib.lo - 1e-12).all()) and bool(
            (lb.upper() <= ib.hi + 1e-12).all()
        )
        # ...and strictly tighter somewhere, or the linear part is doing nothing
        assert bool(((lb.upper() - lb.lower()) < (ib.hi - ib.lo) - 1e-9).any())


# ------------------------------------------------------------------------------ bad input


def test_bad_boxes_are_named():
    with pytest.raises(ValueError, match=r"inverted interval for dimension 1 .*lo=2.0 > hi=1.0"):
        Box([0.0, 2.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"upper bound of dimension 0 .* is nan"):
        Box([0.0], [float("nan")])
    with pytest.raises(ValueError, match=r"lower bound of dimension 0 \('theta'\) .* is -inf"):
        Box([float("-inf")], [1.0], names=("theta",))
    with pytest.raises(ValueError, match="must both have shape"):
        Box([0.0, 1.0], [1.0])


def test_mismatched_shapes_are_named():
    box = Box([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="mismatched shapes"):
        LinearBounds(
            torch.zeros(1, 3, 2, dtype=DTYPE),
            torch.zeros(1, 3, dtype=DTYPE),
            torch.zeros(1, 3, 3, dtype=DTYPE),
            torch.zeros(1, 3, dtype=DTYPE),
            box,
        )
    x = LinearBounds.variables(box)
    with pytest.raises(ValueError, match="mismatched shapes"):
        x + x.unsqueeze(-1)
    with pytest.raises(ValueError, match="mismatched shapes"):
        x + torch.zeros(5, dtype=DTYPE)
    with pytest.raises(ValueError, match="different boxes"):
        x + LinearBounds.variables(Box([0.0, 0.0], [2.0, 1.0]))
    with pytest.raises(ValueError, match="cannot multiply"):
        x @ torch.zeros(3, 1)


def test_division_by_interval_containing_zero_is_an_error():
    x = LinearBounds.variables(Box([-1.0], [1.0]))
    with pytest.raises(ValueError, match=r"division by an interval containing 0: \[-1.0, 1.0\]"):
        1.0 / x
    with pytest.raises(ValueError, match="containing 0"):
        x / (x + 0.5)
    with pytest.raises(ValueError, match="containing 0"):
        Interval(torch.tensor([-0.1], dtype=DTYPE), torch.tensor([0.2], dtype=DTYPE)).__rtruediv__(
            1.0
        )
    with pytest.raises(ValueError, match="constant 0"):
        x / 0.0


def test_unknown_op_names_the_registration_function():
    with pytest.raises(ValueError, match="Unsupported op: 'erf'.*register_relaxation"):
        get_relaxation("erf")


# ------------------------------------------------------------------------------ precision edges


def test_saturated_tanh_and_sigmoid_keep_their_critical_points():
    """Slopes below 1e-16 (saturated, wide pre-activations): the critical point must still be
    found, or the line cuts through the function (found in review: 9.4e-16 for tanh)."""
    cases = {
        "tanh": [(-109.154, -17.105), (17.2, 80.0)],
        "sigmoid": [(-40.0, -30.0), (-59.8, -58.6)],
    }
    for name, intervals in cases.items():
        op = get_relaxation(name)
        for a, b in intervals:
            l = torch.tensor([a], dtype=DTYPE)
            u = torch.tensor([b], dtype=DTYPE)
            kl, bl, ku, bu = op.lines(l, u)
            v = torch.linspace(a, b, 200_001, dtype=DTYPE)
            f = op.f(v)
            slack = 4 * 2.0**-52 * f.abs()  # float64 evaluation of f itself
            assert (kl * v + bl - f - slack).max() <= 0, (name, a, b)
            assert (f - ku * v - bu - slack).max() <= 0, (name, a, b)


def test_sin_image_exact_at_huge_arguments():
    """Around (2n + 1/2) pi for n ~ 1e9..1e11 the interval contains a true maximiser, so the
    image's upper end must be 1 (found in review: 0.99999999997)."""
    for n in (1e9, 1e10, 1e11):
        p = (2 * n + 0.5) * math.pi
        l = torch.tensor([p - 1.0], dtype=DTYPE)
        u = torch.tensor([p + 1.0], dtype=DTYPE)
        lo, hi = get_relaxation("sin").image(l, u)
        assert float(hi) == 1.0
        kl, bl, ku, bu = get_relaxation("sin").lines(l, u)
        assert float((ku * u + bu).max()) >= 1.0 or float((ku * l + bu).max()) >= 1.0


def test_concretisation_is_rounded_outward():
    """Sums of many float64 terms, checked against their exact rational value: the concrete
    bounds must contain it (without outward rounding they miss by an ulp or more)."""
    from fractions import Fraction

    g = torch.Generator().manual_seed(6)
    misses = 0
    for _ in range(200):
        z = torch.randn(1, 40, generator=g, dtype=DTYPE)
        box = Box(z, z)  # a point: the bounds' only slack is rounding
        a = torch.randn(1, 1, 40, generator=g, dtype=DTYPE)
        b = torch.randn(1, 1, generator=g, dtype=DTYPE)
        y = LinearBounds(a, b, a, b, box)
        exact = sum(
            Fraction(float(a[0, 0, i])) * Fraction(float(z[0, i])) for i in range(40)
        ) + Fraction(float(b[0, 0]))
        assert Fraction(float(y.lower()[0, 0])) <= exact <= Fraction(float(y.upper()[0, 0]))
        plain = Fraction(float((a[0, 0] * z[0]).sum() + b[0, 0]))
        misses += plain != exact
    assert misses > 0  # the test does exercise rounding


def test_matmul_and_indexing_keep_the_batch_axis():
    box = Box([[0.0, 0.0], [5.0, 5.0]], [[1.0, 1.0], [6.0, 6.0]])
    x = LinearBounds.variables(box)
    with pytest.raises(ValueError, match="matmul needs bounds of shape"):
        x[:, 0] @ torch.eye(2, dtype=DTYPE)
    big = LinearBounds.constant(torch.zeros(2, 3, 4, 5, dtype=DTYPE), box)
    with pytest.raises(ValueError, match="more than one tensor or list index"):
        big[:, [0, 1], :, [0, 1]]
    assert tuple(big[:, [0, 2]].shape) == (2, 2, 4, 5)


@pytest.mark.parametrize("lo, hi", [(1e155, 2e155), (6e149, 1e160), (1e300, 1e305)])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_reciprocal_lines_hold_exactly_beyond_1e150(lo, hi, sign):
    """There every line's slope is below 1e-300 in magnitude; its critical point
    sqrt(-1/k) must not overflow (a clamp made the convex side's line the chord, 12% above
    1/v on [1e155, 2e155]). Checked in exact rationals at the ends and 200 points between."""
    from fractions import Fraction

    op = get_relaxation("reciprocal")
    l, u = torch.tensor([lo], dtype=DTYPE), torch.tensor([hi], dtype=DTYPE)
    if sign < 0:
        l, u = -u, -l
    kl, bl, ku, bu = (Fraction(float(t)) for t in op.lines(l, u))
    t = torch.linspace(0.0, 1.0, 201, dtype=DTYPE)
    pts = torch.cat([l, u, (l + t * (u - l)).clamp(l, u)])
    for v in pts.tolist():
        f = 1 / Fraction(v)
        assert kl * Fraction(v) + bl <= f <= ku * Fraction(v) + bu, (lo, hi, sign, v)
    # through the API: 1 / (z 1e155) for z in [1, 2], at the ends and between
    z = LinearBounds.variables(Box([1.0], [2.0]))
    y = 1.0 / (z * (sign * 1e155))
    for zz in torch.linspace(1.0, 2.0, 41, dtype=DTYPE).tolist():
        f = 1 / (Fraction(sign * 1e155) * Fraction(zz))
        low = Fraction(float(y.lA[0, 0, 0])) * Fraction(zz) + Fraction(float(y.lb[0, 0]))
        up = Fraction(float(y.uA[0, 0, 0])) * Fraction(zz) + Fraction(float(y.ub[0, 0]))
        assert low <= f <= up, zz


def test_a_box_wider_than_float64s_largest_value_is_bounded():
    """[-1e308, 1e308] is 2e308 wide, beyond float64: its radius is taken as two halvings,
    and the identity's bounds hold it (it was refused as "not finite")."""
    box = Box([-1e308, 0.0], [1e308, 1.0])
    assert torch.equal(box.radius, torch.tensor([[1e308, 0.5]], dtype=DTYPE))
    z = LinearBounds.variables(box)
    pts = box.sample(64, generator=torch.Generator().manual_seed(0))
    _check(z, pts, pts, "identity over a box 2e308 wide")
    y = ops.sin(z[:, 0]) * z[:, 1]
    _check(y, pts, torch.sin(pts[..., 0]) * pts[..., 1], "sin(z0) z1 over it")


def test_interval_arithmetic_refuses_the_nan_an_overflow_leads_to():
    """1e200 squared is [1.8e308, inf] (sound); times 0, or through tanh after x x - x x,
    it has no value: a ValueError, where these gave NaN bounds."""
    x = Interval.point(torch.tensor([1e200], dtype=DTYPE))
    p = x * x
    assert p.lo.item() == torch.finfo(DTYPE).max and p.hi.item() == math.inf
    for f in (lambda: p * 0.0, lambda: Interval.point(torch.zeros(1, dtype=DTYPE)) * p):
        with pytest.raises(ValueError, match="a product at index \\(0,\\) is not a number"):
            f()
    with pytest.raises(ValueError, match="tanh's image at index \\(0,\\) is not a number"):
        ops.tanh(p - p)
