"""Cells: exact cuts, bisection, arcs, clipping and merging."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch
from helpers import exact_affine
from hypothesis import given, settings
from hypothesis import strategies as st

from certgym.bounds import DTYPE, Box, LinearBounds
from certgym.reach.cells import (
    PI_UP,
    Cells,
    _join,
    _lin_join,
    arc_hull,
    bisect,
    clip,
    halfspace_box,
    merge,
    partition_box,
    with_root,
    wrap_angles,
)

TWO_PI = 2 * math.pi


def _cells(lo, hi, leaf=None):
    lo, hi = torch.tensor(lo, dtype=DTYPE), torch.tensor(hi, dtype=DTYPE)
    B = lo.shape[0]
    leaf = torch.zeros(B, dtype=torch.long) if leaf is None else torch.tensor(leaf)
    z = torch.zeros(B, 0, dtype=DTYPE)
    return Cells.boxes(lo, hi, z, z, leaf)


@pytest.mark.parametrize(
    "lo,hi,n",
    [
        (0.0, 1.0, 3),
        (1e11 + 2.00862, 1e11 + 2.00899, 24),
        (-1e-12, 1e-12, 7),
        (3000001.3604874373, 3000001.361656179, 6),
    ],
)
def test_partition_cuts_are_exact_and_shared(lo, hi, n):
    """The cells of a partition start exactly at the box's lower end, end exactly at its upper
    end, and neighbours share their end points (no gap, even at 1e11)."""
    clo, chi = partition_box(np.array([lo]), np.array([hi]), n)
    order = np.argsort(clo[:, 0])
    clo, chi = clo[order, 0], chi[order, 0]
    assert clo[0] == lo and chi[-1] == hi and (clo[1:] == chi[:-1]).all()
    assert (chi >= clo).all()


@pytest.mark.parametrize("k", [1, 2, 3, 7, 8, 12, 64])
def test_partition_box_gives_exactly_k_cells_covering_the_box(k):
    lo, hi = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 4.0])
    clo, chi = partition_box(lo, hi, k)
    assert clo.shape == (k, 3) and (chi[:, 1] == 1.0).all()
    vol = np.prod(np.where(chi > clo, chi - clo, 1.0), 1).sum()
    assert abs(vol - 2.0) < 1e-12
    assert clo.min(0).tolist() == lo.tolist() and chi.max(0).tolist() == hi.tolist()


def test_partition_box_refuses_the_impossible():
    with pytest.raises(ValueError, match="zero width in every variable into 4 cells"):
        partition_box(np.zeros(2), np.zeros(2), 4)
    with pytest.raises(ValueError, match="integer >= 1, got 0"):
        partition_box(np.zeros(2), np.ones(2), 0)


def test_bisect_halves_cover_the_parent():
    c = _cells([[0.0, -1.0], [2.0, 3.0]], [[1.0, 1.0], [4.0, 3.5]])
    h = bisect(c, torch.tensor([0, 1]))
    assert h.batch == 4
    assert h.root_hi[0, 0] == h.root_lo[2, 0] == 0.5
    assert h.root_hi[1, 1] == h.root_lo[3, 1] == 3.25
    assert (h.lo >= c.lo.repeat(2, 1)).all() and (h.hi <= c.hi.repeat(2, 1)).all()


def test_wrap_angles_arcs_contain_the_shifted_interval():
    c = _cells([[3.0, 0.0], [-10.0, 0.0], [0.0, 0.0]], [[3.5, 1.0], [-9.0, 1.0], [7.0, 1.0]])
    w = wrap_angles(c, (0,))
    # [3, 3.5] stays; [-10, -9] moves up by two turns; a 7 rad arc is the whole circle
    assert w.lo[0, 0] <= 3.0 and w.hi[0, 0] >= 3.5
    lo, hi = float(w.lo[1, 0]), float(w.hi[1, 0])
    assert -math.pi <= lo + 1e-12 and lo <= -10.0 + 2 * TWO_PI and hi >= -9.0 + 2 * TWO_PI
    assert w.lo[2, 0] == -PI_UP and w.hi[2, 0] == PI_UP
    assert (w.lo[:, 1] == c.lo[:, 1]).all()  # other variables untouched


def test_arc_hull_finds_the_shortest_cover():
    assert arc_hull(np.array([0.1, 0.5]), np.array([0.2, 0.7])) == (0.1, 0.7)
    lo, hi = arc_hull(np.array([3.0, -3.1]), np.array([3.1, -3.0]))  # across pi
    assert lo == 3.0 and abs(hi - (-3.0 + TWO_PI)) < 1e-12
    assert arc_hull(np.array([-3.0, -1.0, 1.0]), np.array([-1.0, 1.0, 3.0])) == (-3.0, 3.0)
    assert arc_hull(np.array([-3.2, 0.0]), np.array([0.0, 3.2])) == (-PI_UP, PI_UP)


def test_arc_hull_covers_arcs_that_run_past_pi_over_earlier_ones():
    """[1, 3.5] runs past pi to 3.5 - 2 pi = -2.78, over [-3, -2.9]'s end: the gap between
    them is not a gap (the hull was [1, 3.38], leaving 3.38 to 3.5 out)."""
    assert arc_hull(np.array([-3.0, 1.0]), np.array([-2.9, 3.5])) == (1.0, 3.5)
    assert arc_hull(np.array([-3.0, -2.5, 0.0]), np.array([-2.9, -2.4, 4.0])) == (0.0, 4.0)
    # against brute force: every arc inside the hull, and the hull as short as the best cover
    rng = np.random.default_rng(0)
    for _ in range(3000):
        n = int(rng.integers(1, 6))
        lo = rng.uniform(-math.pi, math.pi, n)
        hi = lo + rng.uniform(0.0, 1.0, n) ** 3 * TWO_PI * 0.99
        a, b = arc_hull(lo, hi)
        assert -PI_UP <= a < math.pi
        if (a, b) == (-PI_UP, PI_UP):
            continue
        for l, h in zip(lo, hi, strict=True):
            start = a + np.mod(l - a, TWO_PI)  # the arc in the hull's frame
            if start > b + 1e-12:  # (or just below a, by rounding)
                start -= TWO_PI
            assert a - 1e-12 <= start and start + (h - l) <= b + 1e-12, (lo, hi, a, b)
        best = min(max(s + np.mod(lo - s, TWO_PI) + hi - lo) - s for s in lo)
        assert b - a <= best + 1e-12, (lo, hi, a, b, best)


def test_a_join_that_covers_the_circle_holds_both_cells_angles():
    """Arcs [-3.0, 1.0] and [0.5, 3.4] cover the circle together. The joined cell kept the
    plain roots [-3.0, 3.4] and their identity functions, with the whole circle as its box:
    the angle 3.2 (-3.08 in [-pi, pi]) then lay in no representation of it."""
    cells = _cells([[-3.0, 0.0], [0.5, 0.0]], [[1.0, 1.0], [3.4, 1.0]])
    out, m = merge(cells, 1, wrapped=(0,))
    assert m == 1 and out.batch == 1
    # the state set the next step starts from: the functions over the root, within the box
    st = LinearBounds(out.lA, out.lb, out.uA, out.ub, Box(out.root_lo, out.root_hi), out.lo, out.hi)
    lo, hi = float(st.lo[0, 0]), float(st.hi[0, 0])
    for x in np.concatenate([np.linspace(-3.0, 1.0, 101), np.linspace(0.5, 3.4, 101)]):
        w = (x + math.pi) % TWO_PI - math.pi  # Gymnasium's angle
        assert any(lo <= w + k * TWO_PI <= hi for k in (-1, 0, 1)), (x, lo, hi)


def test_clip_meets_arcs_and_keeps_unreachable_cells():
    c = _cells([[3.0, 0.0]], [[3.5, 1.0]])
    out = clip(
        c,
        torch.tensor([-2.0, 0.5], dtype=DTYPE),
        torch.tensor([3.2, 2.0], dtype=DTYPE),
        wrapped=(0,),
    )
    assert float(out.lo[0, 1]) == 0.5 and float(out.hi[0, 1]) == 1.0
    assert float(out.lo[0, 0]) == 3.0 and abs(float(out.hi[0, 0]) - 3.2) < 1e-9
    empty = clip(c, torch.tensor([-3.0, 5.0], dtype=DTYPE), torch.tensor([3.2, 6.0], dtype=DTYPE))
    assert float(empty.lo[0, 1]) == 0.0  # disjoint: left as it was


def test_merge_reaches_the_budget_with_hulls_within_leaves():
    lo = [[0.0, 0.0], [0.1, 0.0], [5.0, 5.0], [5.1, 5.0], [9.0, 0.0]]
    hi = [[0.1, 1.0], [0.2, 1.0], [5.1, 6.0], [5.2, 6.0], [9.1, 1.0]]
    c = _cells(lo, hi, leaf=[0, 0, 0, 0, 1])
    out, n = merge(c, 3)
    assert out.batch == 3 and n == 2
    # the neighbours were joined; the lone cell of leaf 1 kept
    boxes = sorted(torch.stack([out.lo, out.hi], -1).tolist())
    assert boxes[0] == [[0.0, 0.2], [0.0, 1.0]] and boxes[1] == [[5.0, 5.2], [5.0, 6.0]]
    assert boxes[2] == [[9.0, 9.1], [0.0, 1.0]]
    # cells of different leaves never merge
    out, n = merge(_cells([[0.0], [1.0]], [[0.5], [1.5]], leaf=[0, 1]), 1)
    assert out.batch == 2 and n == 0


def _box_points(lo, hi, rng, n):
    """Every corner of the box [lo, hi], then n uniform points inside it."""
    d = len(lo)
    corners = [[(lo, hi)[(m >> k) & 1][k] for k in range(d)] for m in range(2**d)]
    inner = (lo + (hi - lo) * rng.random((n, d))).tolist()
    return corners + inner


@pytest.mark.parametrize("scale", [1e-12, 1.0, 1e3, 1e12])
@pytest.mark.parametrize("lower", [True, False])
def test_lin_join_lies_beyond_both_functions_on_their_own_boxes(scale, lower):
    """The joined linear function is below both lower functions (above both upper ones), each
    on its own box, at tolerance 0 in exact rationals: over random functions and boxes (wide,
    tiny, degenerate in a variable, overlapping or apart, at magnitudes 1e-12 to 1e12)."""
    rng = np.random.default_rng(int(scale * 7) % 1000 + lower)
    P, n = 24, 3
    A1 = torch.tensor(rng.normal(size=(P, 1, n)) * scale, dtype=DTYPE)
    A2 = A1 + torch.tensor(
        rng.normal(size=(P, 1, n)) * scale * 10.0 ** rng.integers(-6, 1), dtype=DTYPE
    )
    b1 = torch.tensor(rng.normal(size=(P, 1)) * scale, dtype=DTYPE)
    b2 = torch.tensor(rng.normal(size=(P, 1)) * scale, dtype=DTYPE)
    lo1 = rng.normal(size=(P, n)) * scale
    lo2 = lo1 + rng.normal(size=(P, n)) * scale * rng.choice([0.0, 1e-9, 1.0, 100.0], size=(P, 1))
    hi1 = lo1 + np.abs(rng.normal(size=(P, n))) * scale * rng.choice(
        [0.0, 1e-12, 1.0, 1e3], size=(P, n)
    )
    hi2 = lo2 + np.abs(rng.normal(size=(P, n))) * scale
    box1 = Box(torch.tensor(lo1, dtype=DTYPE), torch.tensor(hi1, dtype=DTYPE))
    box2 = Box(torch.tensor(lo2, dtype=DTYPE), torch.tensor(hi2, dtype=DTYPE))
    A, b = _lin_join(A1, b1, box1, A2, b2, box2, lower)
    for p in range(P):
        for Ax, bx, lo, hi in ((A1, b1, lo1, hi1), (A2, b2, lo2, hi2)):
            for z in _box_points(lo[p], hi[p], rng, 20):
                joined = exact_affine(A[p, 0].tolist(), b[p, 0], z)
                own = exact_affine(Ax[p, 0].tolist(), bx[p, 0], z)
                assert (joined <= own) if lower else (joined >= own)


def _symbolic(root_lo, root_hi, lA, lb, uA, ub):
    t = lambda v: torch.tensor(v, dtype=DTYPE)  # noqa: E731
    root_lo, root_hi, lA, lb, uA, ub = map(t, (root_lo, root_hi, lA, lb, uA, ub))
    from certgym.bounds import concrete

    lo, _ = concrete(lA, lb, Box(root_lo, root_hi))
    _, hi = concrete(uA, ub, Box(root_lo, root_hi))
    B = lo.shape[0]
    z = torch.zeros(B, 0, dtype=DTYPE)
    return Cells(root_lo, root_hi, lA, lb, uA, ub, lo, hi, z, z, torch.zeros(B, dtype=torch.long))


def test_join_of_symbolic_cells_over_different_roots_holds_both():
    """Two symbolic cells (states between linear functions of their own roots) joined: every
    state of either, with its root point, lies between the joined functions (exact rationals)
    and in the joined box; the joined root is the hull of theirs."""
    rng = np.random.default_rng(3)
    n_x = 2
    a = _symbolic(
        [[0.0, -1.0]],
        [[0.5, 1.0]],
        [[[1.0, 0.3], [-0.2, 2.0]]],
        [[0.1, -0.4]],
        [[[1.0, 0.3], [-0.2, 2.0]]],
        [[0.2, -0.3]],
    )
    b = _symbolic(
        [[0.5, -1.0]],
        [[1.0, 1.0]],
        [[[0.9, 0.35], [-0.1, 2.1]]],
        [[0.15, -0.5]],
        [[[0.9, 0.35], [-0.1, 2.1]]],
        [[0.3, -0.45]],
    )
    j = _join(a, b, ())
    assert j.root_lo.tolist() == [[0.0, -1.0]] and j.root_hi.tolist() == [[1.0, 1.0]]
    for c in (a, b):
        for z in _box_points(c.root_lo[0].numpy(), c.root_hi[0].numpy(), rng, 50):
            for i in range(n_x):
                lo_f = exact_affine(c.lA[0, i].tolist(), c.lb[0, i], z)
                hi_f = exact_affine(c.uA[0, i].tolist(), c.ub[0, i], z)
                for x in (lo_f, hi_f, (lo_f + hi_f) / 2):
                    assert exact_affine(j.lA[0, i].tolist(), j.lb[0, i], z) <= x
                    assert x <= exact_affine(j.uA[0, i].tolist(), j.ub[0, i], z)
                    if Fraction(float(c.lo[0, i])) <= x <= Fraction(float(c.hi[0, i])):
                        assert Fraction(float(j.lo[0, i])) <= x <= Fraction(float(j.hi[0, i]))


def test_join_keeps_wrapped_angles_symbolic_within_one_frame_only():
    """Two cells whose angle arcs sit in one frame stay linear in their roots; arcs a turn
    apart (across the seam at +-pi) become a box cell over their arc hull."""
    near = _symbolic([[0.0]], [[1.0]], [[[0.1]]], [[0.2]], [[[0.1]]], [[0.3]])
    other = _symbolic([[1.0]], [[2.0]], [[[0.1]]], [[0.25]], [[[0.1]]], [[0.35]])
    j = _join(near, other, (0,))
    assert j.root_hi.tolist() == [[2.0]] and float(j.lA[0, 0, 0]) == pytest.approx(0.1)
    seam_a = _symbolic([[0.0]], [[1.0]], [[[0.01]]], [[3.10]], [[[0.01]]], [[3.11]])
    seam_b = _symbolic([[0.0]], [[1.0]], [[[0.01]]], [[-3.13]], [[[0.01]]], [[-3.12]])
    j = _join(seam_a, seam_b, (0,))
    assert float(j.lA[0, 0, 0]) == 1.0  # a box cell (the identity map) over the arc hull
    assert float(j.lo[0, 0]) < 3.10 and float(j.hi[0, 0]) > math.pi


def test_bisect_half_beyond_a_clipped_box_stays_a_valid_cell():
    """A CartPole cell whose theta box was clipped (to limits or the envelope) below what its
    linear functions reach on one half of its root: that half holds no reachable state. It
    keeps the parent's box with constant functions spanning it (a valid cell: its state bounds
    and one dynamics step have lo <= hi), and the other half is tightened."""
    from certgym.bounds import LinearBounds
    from certgym.dynamics import get_system

    c = _cells([[-0.1, 0.0, -0.05, 0.0]], [[0.1, 0.0, 0.05, 0.0]])
    c.hi[0, 2] = -0.01  # clipped: theta > -0.01 is unreachable
    h = bisect(c, torch.tensor([2]))
    assert (h.lo <= h.hi).all()
    assert h.lo[0, 2] == -0.05 and h.hi[0, 2] == -0.01  # [-0.05, 0] meets [-0.05, -0.01]
    assert (h.lo[1] == c.lo[0]).all() and (h.hi[1] == c.hi[0]).all()  # [0, 0.05] misses it
    assert (h.lA[1] == 0).all() and (h.uA[1] == 0).all()
    assert (h.lb[1] == h.lo[1]).all() and (h.ub[1] == h.hi[1]).all()
    x = LinearBounds(h.lA, h.lb, h.uA, h.ub, Box(h.root_lo, h.root_hi), h.lo, h.hi)
    assert (x.lower() <= x.upper()).all()
    nxt = get_system("cartpole").step(x, torch.tensor([10.0, 10.0], dtype=DTYPE))
    assert (nxt.lower() <= nxt.upper()).all()


# ------------------------------------------------------------------------------ half-spaces


@settings(max_examples=60, deadline=None)
@given(
    d=st.integers(1, 5),
    free=st.integers(0, 2),
    width=st.sampled_from([0.0, 1e-9, 0.3, 2.5, 40.0]),
    centre=st.sampled_from([0.0, 3.0, 1e3, -1e5, 1e8]),
    seed=st.integers(0, 2**31 - 1),
)
def test_halfspace_box_holds_every_point_of_the_half_space(d, free, width, centre, seed):
    """Every point of the box with a . z <= c (decided in exact rationals) lies in the cut
    box: the corners, uniform points and points on the plane itself (one coordinate solved
    for, where rounding decides); the cut box lies inside the box, and the variables past
    `dims` are left as they were."""
    rng = np.random.default_rng(seed)
    n = d + free
    c0 = centre + rng.normal(size=(1, n))
    w = width * rng.random((1, n)) * (rng.random((1, n)) < 0.8)
    lo, hi = torch.tensor(c0 - w / 2, dtype=DTYPE), torch.tensor(c0 + w / 2, dtype=DTYPE)
    hi = torch.maximum(lo, hi)
    a = torch.tensor(rng.normal(size=(1, n)) * (rng.random((1, n)) < 0.8), dtype=DTYPE)
    z0 = lo + torch.rand(1, n, dtype=DTYPE) * (hi - lo)
    c = (a * z0).sum(1) + torch.tensor(rng.normal(size=1) * 1e-3 * (1 + width), dtype=DTYPE)
    nlo, nhi = halfspace_box(lo, hi, a, c, d)
    assert (nlo >= lo).all() and (nhi <= hi).all() and (nlo <= nhi).all()
    assert torch.equal(nlo[:, d:], lo[:, d:]) and torch.equal(nhi[:, d:], hi[:, d:])
    pts = _box_points(lo[0].numpy(), hi[0].numpy(), rng, 200)
    # on the plane: coordinate k solved for (then a few ulps either side), the others random or
    # at the corner that minimises their terms (where the cut box's bound is attained)
    least = torch.where(a[0] > 0, lo[0], hi[0])
    for k in range(n):
        if float(a[0, k]) == 0.0:
            continue
        for trial in range(21):
            p = least.clone() if trial == 0 else (lo + torch.rand(1, n, dtype=DTYPE) * (hi - lo))[0]
            rest = float((a[0] * p).sum() - a[0, k] * p[k])
            v = (float(c[0]) - rest) / float(a[0, k])
            for _ in range(3):
                for u in (v, math.nextafter(v, math.inf), math.nextafter(v, -math.inf)):
                    if lo[0, k] <= u <= hi[0, k]:
                        p[k] = u
                        pts.append(p.tolist())
                v = math.nextafter(v, math.inf if float(a[0, k]) < 0 else -math.inf)
    pts.append(z0[0].tolist())
    cq = Fraction(float(c[0]))
    inside = 0
    for p in pts:
        if exact_affine(a[0].tolist(), 0.0, p) <= cq:
            inside += 1
            for k in range(n):
                assert float(nlo[0, k]) <= p[k] <= float(nhi[0, k]), (k, p, nlo, nhi)
    if exact_affine(a[0].tolist(), 0.0, z0[0].tolist()) <= cq:
        assert inside


def test_halfspace_box_cuts_and_with_root_follows():
    """x + 0 y <= 0.5 on [0, 1]^2 cuts x to [0, 0.5] (to rounding); a box cell over that root
    has that box; a cell whose functions would miss its box there keeps its box, with constant
    functions."""
    lo, hi = torch.zeros(1, 2, dtype=DTYPE), torch.ones(1, 2, dtype=DTYPE)
    a = torch.tensor([[1.0, 0.0]], dtype=DTYPE)
    nlo, nhi = halfspace_box(lo, hi, a, torch.tensor([0.5], dtype=DTYPE), 2)
    assert float(nhi[0, 0]) >= 0.5 and float(nhi[0, 0]) - 0.5 < 1e-12
    assert float(nlo[0, 0]) == 0.0 and float(nhi[0, 1]) == 1.0
    cell = Cells.boxes(
        lo,
        hi,
        torch.zeros(1, 0, dtype=DTYPE),
        torch.zeros(1, 0, dtype=DTYPE),
        torch.zeros(1, dtype=torch.long),
    )
    cut = with_root(cell, nlo, nhi)
    assert (cut.lo <= nlo).all() and (cut.hi >= nhi).all()  # concretised, rounded outward
    assert float((cut.hi - nhi).abs().max()) < 1e-12 and float(cut.hi[0, 0]) < 0.6
    clipped = cell.with_box(torch.tensor([[0.8, 0.0]], dtype=DTYPE), hi)  # states at x >= 0.8
    empty = with_root(clipped, nlo, nhi)  # none over x <= 0.5: the old box, constant functions
    assert torch.equal(empty.lo, clipped.lo) and torch.equal(empty.hi, clipped.hi)
    assert (empty.lA == 0).all() and torch.equal(empty.lb, clipped.lo)
