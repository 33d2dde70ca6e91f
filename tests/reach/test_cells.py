"""Cells: exact cuts, bisection, arcs, clipping and merging."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from certgym.bounds import DTYPE
from certgym.reach.cells import (
    PI_UP,
    Cells,
    arc_hull,
    bisect,
    clip,
    merge,
    partition_box,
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
