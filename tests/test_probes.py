"""Adversarial probes of soundness to the last ulp (issue 10): each finding of the independent
probe of `main`, as a test, and a regression suite over large magnitudes, tiny, wide and
degenerate boxes, frame edges, whole rotations and every observation mode.

Everything runs at tolerance 0. Where float64 cannot decide (products and sums near 1e6,
relaxations at 1e6..1e11), the exact value comes from `fractions.Fraction` (exact rationals)
or `mpmath` at 200 bits, and a bound function is evaluated exactly too.
"""

from __future__ import annotations

import math
from fractions import Fraction

import mpmath
import pytest
import torch
from helpers import as_fraction, exact_affine

from certgym.bounds import (
    DTYPE,
    Box,
    Interval,
    LinearBounds,
    PointSlope,
    get_relaxation,
    ops,
)
from certgym.bounds import relax as relax_module
from certgym.perception import OBSERVATION_MODES, observation_bounds
from certgym.perception.pixels import Grid
from certgym.scene import make_scene, render

# (split_edges is imported inside the tests that use it, so that this file also runs against
# the commit before issue 10, where each finding's test must fail)

mpmath.mp.prec = 200


def _check_lines_exact(y: LinearBounds, z: torch.Tensor, exact) -> None:
    """At every point z (B, n, d) the exact value (a function of one point, in Fractions or
    mpf) lies between y's bound functions evaluated exactly, and inside y's interval."""
    B, n, _ = z.shape
    for b in range(B):
        for i in range(n):
            pt = z[b, i].tolist()
            v = exact(pt)
            for k in range(y.lb.shape[1]):
                lo = exact_affine(y.lA[b, k], y.lb[b, k], pt)
                hi = exact_affine(y.uA[b, k], y.ub[b, k], pt)
                assert lo <= v[k] <= hi, (b, i, k, float(lo - v[k]), float(v[k] - hi))
                assert Fraction(float(y.lo[b, k])) <= v[k] <= Fraction(float(y.hi[b, k]))


# ------------------------------------------------------------------------------ finding 1


@pytest.mark.parametrize(
    "lo, hi, cells",
    [
        (3000001.3604874373, 3000001.361656179, 6),
        (1e7 + 0.25, 1e7 + 0.2512, 6),
        (1e7 + 0.25, 1e7 + 0.2512, 24),
        (1e11 + 2.00862, 1e11 + 2.00899, 24),
    ],
)
def test_finding1_grid_covers_the_corners_at_large_magnitudes(lo, hi, cells):
    """Pendulum 100 px at huge unwrapped angles: the rendered pixels at the box corners (and
    inside) lie within their concrete bounds (escape 8.5e-9 to 3.5e-4 on main)."""
    scene = make_scene("pendulum", 100)
    box = Box([lo, 0.0], [hi, 0.0])
    b = observation_bounds(scene, box, cells=cells)
    blo, bhi = b.interval()
    t = torch.linspace(0, 1, 9, dtype=DTYPE)
    states = torch.stack([lo + t * (hi - lo), torch.zeros(9, dtype=DTYPE)], 1)
    states[0, 0], states[-1, 0] = lo, hi
    img = render(scene, states, dtype=torch.float64).image
    assert (blo[0] - img).max() <= 0 and (img - bhi[0]).max() <= 0


@pytest.mark.parametrize("n", [1, 2, 3, 6, 7, 24, 1000])
def test_grid_cells_share_exact_end_points(n):
    box = Box(
        [[3000001.3604874373, -1e11], [0.1, 1e-300]],
        [[3000001.361656179, 1e11 + 2.0], [0.3, 1e-299]],
    )
    g = Grid.over(box, (0, 1), (n, 2))
    first, last = g.lo[:, 0], g.hi[:, -1]
    assert torch.equal(first, box.lo) and torch.equal(last, box.hi)
    # cells along variable 0 (the slowest axis of the product grid): shared end points
    lo0 = g.lo[:, ::2, 0]
    hi0 = g.hi[:, ::2, 0]
    assert torch.equal(lo0[:, 1:], hi0[:, :-1])
    assert bool((hi0 >= lo0).all())
    # every centre +- radius covers its cell
    assert bool((g.centres - g.radius[:, None] <= g.lo).all())
    assert bool((g.centres + g.radius[:, None] >= g.hi).all())


# ------------------------------------------------------------------------------ finding 2


def test_finding2_product_near_1e6_holds_at_every_corner():
    """x*y on a box near 1e6: the concrete interval and the McCormick planes contain the exact
    product at every corner (missed by about 6e-5 on main)."""
    g = torch.Generator().manual_seed(0)
    lo = 1e6 + torch.rand(8, 2, generator=g, dtype=DTYPE)
    box = Box(lo, lo + torch.rand(8, 2, generator=g, dtype=DTYPE) * 1e-3)
    z = LinearBounds.variables(box)
    y = (z[:, 0] * z[:, 1]).unsqueeze(1)
    _check_lines_exact(y, box.corners(), lambda p: [Fraction(float(p[0])) * Fraction(float(p[1]))])


def test_finding2_sin_of_a_sum_near_1e6():
    """sin(x + y + w) near 1e6: the sum's interval contains the exact sum, and sin's bounds the
    exact sine of it (mpmath, 200 bits), at every corner (missed by 1.7e-10 on main)."""
    g = torch.Generator().manual_seed(1)
    lo = 1e6 + torch.rand(6, 3, generator=g, dtype=DTYPE) * 10
    box = Box(lo, lo + torch.rand(6, 3, generator=g, dtype=DTYPE) * 1e-6)
    z = LinearBounds.variables(box)
    s = z[:, 0] + z[:, 1] + z[:, 2]
    _check_lines_exact(s.unsqueeze(1), box.corners(), lambda p: [sum(Fraction(v) for v in p)])

    def exact_sin(p):
        v = mpmath.fsum([mpmath.mpf(x) for x in p])
        return [as_fraction(mpmath.sin(v))]

    _check_lines_exact(ops.sin(s).unsqueeze(1), box.corners(), exact_sin)


# ------------------------------------------------------------------------------ finding 3


def _pixel_check(scene, box, mode, deployed, n=64, cells=32):
    b = observation_bounds(scene, box, mode=mode, cells=cells, deployed=deployed)
    blo, bhi = b.interval()
    z = box.sample(n, generator=torch.Generator().manual_seed(0))  # corners first
    dtype = torch.float32 if deployed else torch.float64
    for k in range(box.batch):
        img = render(scene, z[k, :, : len(scene.state_names)], dtype=dtype).image.to(DTYPE)
        below = (blo[k] - img).max().item()
        above = (img - bhi[k]).max().item()
        assert below <= 0 and above <= 0, (mode, deployed, k, below, above)
        lo, hi = b.evaluate(z[k : k + 1])
        assert (lo[0] - img).max() <= 0 and (img - hi[0]).max() <= 0, (mode, deployed, k)


d2r = math.radians


@pytest.mark.parametrize("mode", OBSERVATION_MODES)
@pytest.mark.parametrize("size", [50, 100])
def test_finding3_acrobot_paper_box_at_tolerance_0(mode, size):
    """The paper's Acrobot box at 50 and 100 px: no bound of 0.9999999999999999 on a pixel
    that renders as 1.0, nor 0.0 on one that renders as 1.1e-16."""
    scene = make_scene("acrobot", size)
    box = Box([d2r(45), d2r(10), 0.0, 0.0], [d2r(50), d2r(13), 0.0, 0.0])
    _pixel_check(scene, box, mode, False)


@pytest.mark.parametrize("mode", OBSERVATION_MODES)
def test_finding3_cartpole_near_the_frame_edge_at_tolerance_0(mode):
    scene = make_scene("cartpole", 50)
    box = Box([2.3, 0.0, d2r(-10), 0.0], [2.45, 0.0, d2r(8), 0.0])
    _pixel_check(scene, box, mode, False)


# ------------------------------------------------------------------------------ finding 4


def test_finding4_interval_part_is_rounded_outward():
    """The concretised sum keeps its pad: the interval carried with the linear part is itself
    rounded outward, so intersecting with it cannot remove the pad (on main the lower end of
    1 + 1.5 * 2^-53 was the nearest float, above the exact sum)."""
    tiny = 1.5 * 2.0**-53
    box = Box([1.0, tiny], [2.0, 2 * tiny])
    z = LinearBounds.variables(box)
    s = z[:, 0] + z[:, 1]
    assert Fraction(float(s.lower()[0])) <= Fraction(1) + Fraction(tiny)
    assert Fraction(float(s.upper()[0])) >= Fraction(2) + Fraction(2 * tiny)
    iv = Interval(box.lo, box.hi)
    t = iv[:, 0] + iv[:, 1]
    assert Fraction(float(t.lo[0])) <= Fraction(1) + Fraction(tiny)


# ------------------------------------------------------------------------------ finding 5


def test_finding5_interval_combined_with_linear_bounds_in_that_order():
    box = Box([0.5, -1.0], [1.0, 1.0])
    z = LinearBounds.variables(box)
    iv = Interval(torch.tensor([2.0], dtype=DTYPE), torch.tensor([3.0], dtype=DTYPE))
    pts = box.sample(200, generator=torch.Generator().manual_seed(2))
    x = pts[0, :, 0]
    for f, exact in [
        (lambda a, b: a * b, lambda v: 2.5 * v),
        (lambda a, b: a + b, lambda v: 2.5 + v),
        (lambda a, b: a - b, lambda v: 2.5 - v),
        (lambda a, b: a / b, lambda v: 2.5 / v),
    ]:
        y = f(iv, z[:, 0])
        assert isinstance(y, LinearBounds)
        lo, hi = y.evaluate(pts)
        assert bool((lo[0] <= exact(x)).all()) and bool((exact(x) <= hi[0]).all())


@pytest.mark.parametrize(
    "name, lo, hi, match",
    [
        ("square", -1e300, 1e300, r"square: .*reaches 1e\+300"),
        ("reciprocal", 1e-310, 1.0, r"reciprocal: .*reaches 1e-310"),
        ("reciprocal", 5e-324, 5e-324, r"reciprocal: .*reaches 5e-324"),
        ("f32", 1.0, 1e39, r"f32: .*reaches 1e\+39.*float32 infinity"),
        ("f32", -3.5e38, 0.0, r"f32: .*reaches 3.5e\+38"),
    ],
)
def test_finding5_overflowing_relaxations_are_refused_with_the_value(name, lo, hi, match):
    op = get_relaxation(name)
    l = torch.tensor([lo], dtype=DTYPE)
    u = torch.tensor([hi], dtype=DTYPE)
    with pytest.raises(ValueError, match=match):
        op.lines(l, u)
    with pytest.raises(ValueError, match=match):
        op.image(l, u)
    z = LinearBounds.variables(Box([lo], [hi]))
    with pytest.raises(ValueError, match=match):
        z.apply(op)


def test_finding5_f32_just_below_float32_max_is_bounded():
    op = get_relaxation("f32")
    big = float(torch.finfo(torch.float32).max)
    l, u = torch.tensor([big * 0.999], dtype=DTYPE), torch.tensor([big], dtype=DTYPE)
    kl, bl, ku, bu = op.lines(l, u)
    v = torch.linspace(big * 0.999, big, 1001, dtype=DTYPE)
    f = op.f(v)
    assert bool(torch.isfinite(f).all())
    assert bool((kl * v + bl <= f).all()) and bool((f <= ku * v + bu).all())


def test_finding5_looped_path_replaces_a_nan_first_candidate(monkeypatch):
    """On narrow intervals the first candidate slope is the derivative at the middle; here it
    is NaN. The stacked path never took it; the looped path (large inputs) kept it forever on
    main. Now both give finite, sound lines."""
    weird = PointSlope(
        "sin_nan_df", torch.sin, lambda v: torch.full_like(v, math.nan), relax_module._sin_critical
    )
    l = torch.linspace(-3, 3, 50, dtype=DTYPE)
    u = l + 1e-10
    for limit in (relax_module._STACK_MAX, 0):
        monkeypatch.setattr(relax_module, "_STACK_MAX", limit)
        kl, bl, ku, bu = weird.lines(l, u)
        assert bool(torch.isfinite(torch.stack([kl, bl, ku, bu])).all()), limit
        v = torch.stack([l, u, 0.5 * (l + u)])
        f = torch.sin(v)
        assert bool((kl * v + bl <= f).all()) and bool((f <= ku * v + bu).all())


def test_non_finite_bounds_are_refused():
    z = LinearBounds.variables(Box([1e200], [2e200]))
    with pytest.raises(ValueError, match="not finite"):
        z * z


# ------------------------------------------------------------------------------ relaxations


def _mp(name):
    return {
        "sin": mpmath.sin,
        "cos": mpmath.cos,
        "tanh": mpmath.tanh,
        "sigmoid": lambda v: 1 / (1 + mpmath.exp(-v)),
        "square": lambda v: v * v,
        "reciprocal": lambda v: 1 / v,
        "relu": lambda v: max(v, 0),
        "abs": abs,
    }[name]


def _relaxation_exact(name, l, u, n=40):
    """Lines and image of `name` on [l, u] checked at n + 2 points against mpmath, with the
    line evaluated exactly."""
    op = get_relaxation(name)
    lt, ut = torch.tensor(l, dtype=DTYPE), torch.tensor(u, dtype=DTYPE)
    kl, bl, ku, bu = op.lines(lt, ut)
    lo, hi = op.image(lt, ut)
    f = _mp(name)
    pts = [l[i] + (u[i] - l[i]) * t for i in range(len(l)) for t in (k / n for k in range(n + 1))]
    for i in range(len(l)):
        for t in [0.0, 1.0] + [k / n for k in range(1, n)]:
            v = l[i] + (u[i] - l[i]) * t if t not in (0.0, 1.0) else (l[i] if t == 0 else u[i])
            v = min(max(v, l[i]), u[i])
            ex = f(mpmath.mpf(v))
            line_l = mpmath.mpf(float(kl[i])) * mpmath.mpf(v) + mpmath.mpf(float(bl[i]))
            line_u = mpmath.mpf(float(ku[i])) * mpmath.mpf(v) + mpmath.mpf(float(bu[i]))
            assert line_l <= ex <= line_u, (name, l[i], u[i], v)
            assert mpmath.mpf(float(lo[i])) <= ex <= mpmath.mpf(float(hi[i])), (name, v)
    return pts


@pytest.mark.parametrize("name", ["sin", "cos", "tanh", "sigmoid", "square"])
@pytest.mark.parametrize("centre", [1e6, 3e6 + 0.7, 1e9, 1e11 + 2.0])
def test_relaxations_at_huge_arguments_against_mpmath(name, centre):
    widths = [0.0, 1e-9, 1e-6, 0.3, 2.5, 4 * math.pi]
    l = [centre + 0.1 * k for k in range(len(widths))]
    u = [a + w for a, w in zip(l, widths, strict=True)]
    _relaxation_exact(name, l, u, n=12)


@pytest.mark.parametrize("name", ["sin", "cos", "tanh", "sigmoid", "square", "reciprocal"])
def test_relaxations_on_tiny_and_wide_intervals_against_mpmath(name):
    base = [0.3, -1.7, 2.0, 1e-12, 7.0]
    widths = [1e-12, 1e-12, 4 * math.pi, 1e4, 0.0]
    l = [b if name != "reciprocal" else abs(b) + 0.1 for b in base]
    u = [a + w for a, w in zip(l, widths, strict=True)]
    _relaxation_exact(name, l, u, n=30)


# ------------------------------------------------------------------------------ pixels


@pytest.mark.parametrize("deployed", [False, True])
@pytest.mark.parametrize("mode", OBSERVATION_MODES)
def test_every_mode_at_ordinary_boxes(mode, deployed):
    cases = [
        ("pendulum", 25, [d2r(40), 0.0], [d2r(45), 0.0]),
        ("cartpole", 25, [-0.1, 0.0, d2r(-3), 0.0], [0.1, 0.0, d2r(3), 0.0]),
        ("acrobot", 25, [d2r(45), d2r(10), 0.0, 0.0], [d2r(50), d2r(13), 0.0, 0.0]),
    ]
    for env, size, lo, hi in cases:
        _pixel_check(make_scene(env, size), Box(lo, hi), mode, deployed, n=32)


@pytest.mark.slow
@pytest.mark.parametrize("deployed", [False, True])
@pytest.mark.parametrize("mode", OBSERVATION_MODES)
def test_probe_suite(mode, deployed):
    """Large magnitudes, tiny, wide and degenerate boxes, frame edges and whole rotations."""
    two_pi = 2 * math.pi
    cases = [
        ("pendulum", 50, [1e6, 0.0], [1e6 + 1e-3, 0.0]),
        ("pendulum", 50, [1e11 + 2.00862, 0.0], [1e11 + 2.00899, 0.0]),
        ("pendulum", 50, [0.3, 0.0], [0.3 + 1e-12, 0.0]),  # tiny
        ("pendulum", 50, [0.3, 0.0], [0.3, 0.0]),  # degenerate
        ("pendulum", 25, [-two_pi, 0.0], [two_pi, 0.0]),  # 4 pi wide: two rotations
        ("pendulum", 25, [-5e3, 0.0], [5e3, 0.0]),  # 1e4 wide
        ("acrobot", 25, [0.0, 0.0, 0.0, 0.0], [two_pi, 0.3, 0.0, 0.0]),  # a whole rotation
        ("acrobot", 25, [1e6, -1e6, 0.0, 0.0], [1e6 + 1e-3, -1e6 + 1e-3, 0.0, 0.0]),
        ("cartpole", 50, [2.4, 0.0, -0.2, 0.0], [2.4, 0.0, 0.2, 0.0]),  # at the frame edge
        ("cartpole", 50, [-2.4, 0.0, d2r(-12), 0.0], [-2.35, 0.0, d2r(12), 0.0]),
        ("cartpole", 50, [2.6, 0.0, 1.0, 0.0], [2.7, 0.0, 1.3, 0.0]),  # beyond it
        ("cartpole", 25, [3.0, 0.0, 0.0, 0.0], [10.0, 0.0, two_pi, 0.0]),
        ("cartpole", 25, [1e6, 0.0, 0.0, 0.0], [1e6 + 1.0, 0.0, 0.1, 0.0]),
    ]
    for env, size, lo, hi in cases:
        _pixel_check(make_scene(env, size), Box(lo, hi), mode, deployed, n=48)


# ------------------------------------------------------------------------------ split_edges


def test_split_edges_handles_overflowing_widths_and_refuses_bad_input():
    from certgym.bounds import split_edges

    e = split_edges(torch.tensor([-1.7e308], dtype=DTYPE), torch.tensor([1.7e308], dtype=DTYPE), 4)
    assert bool(torch.isfinite(e).all()) and e[0, 0] == -1.7e308 and e[0, -1] == 1.7e308
    assert bool((e[0, 1:] >= e[0, :-1]).all())
    with pytest.raises(ValueError, match="lo <= hi"):
        split_edges(torch.tensor([1.0]), torch.tensor([0.0]), 2)
    with pytest.raises(ValueError, match="positive integer"):
        split_edges(torch.tensor([0.0]), torch.tensor([1.0]), 0)
