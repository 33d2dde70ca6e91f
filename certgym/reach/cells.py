"""Reach sets as unions of cells: the cells, and how they are cut, wrapped, clipped and merged.

Holds `Cells` (a batch of cells of one step), `partition_box` (an exact number of equal cells
of a box, cut by `certgym.bounds.split_edges`: exact, shared end points), `bisect`,
`halfspace_box` and `with_root` (a cell cut down to where a linear condition holds),
`wrap_angles` (periodic angles as arcs), `clip` (intersection with limits or an enveloping
box), `merge` (down to a cell budget), and the arc helpers `arc_hull` and `arc_frame` that
reports and checks use.

A cell is a set of states bounded by linear functions of the cell's own *root* variables z,
which range over a box:

    lA z + lb  <=  x  <=  uA z + ub     for some z in [root_lo, root_hi],   and lo <= x <= hi.

A *box cell* has the identity map (root = [lo, hi]); in the `tight` and `paper` modes every
cell is re-rooted to a box cell after each step. In the `symbolic` mode the root variables stay
the initial states of the cell's trajectories (the paper's one-shot multi-step bounds): the
linear functions are composed step after step, and only their concretisation `[lo, hi]` feeds
the pixel-bound grid and the reports. Merged cells become box cells.

Angles that the environment wraps are kept as arcs: `lo` in [-pi, pi) and `hi - lo` below 2 pi
(the angle lies in [lo, hi] modulo 2 pi; `hi` may pass pi), or the whole circle [-pi, pi].
Images and dynamics are 2 pi-periodic in them, so shifting a cell by a multiple of 2 pi loses
nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor

from certgym.bounds import DTYPE, Box, concrete, rounding, split_edges

TWO_PI = 2.0 * math.pi
PI_UP = math.nextafter(math.pi, math.inf)  # above the real pi (math.pi lies below it)
_EPS = 2.0**-52


@dataclass
class Cells:
    """A batch of B cells over n_x state variables (see the module docstring).

    root_lo, root_hi: (B, n) root boxes; lA, uA: (B, n_x, n); lb, ub, lo, hi: (B, n_x);
    w_lo, w_hi: (B, n_w), the nuisance box of the current step (a step may split it);
    leaf: (B,) the initial partition cell each cell descends from.
    """

    root_lo: Tensor
    root_hi: Tensor
    lA: Tensor
    lb: Tensor
    uA: Tensor
    ub: Tensor
    lo: Tensor
    hi: Tensor
    w_lo: Tensor
    w_hi: Tensor
    leaf: Tensor

    @classmethod
    def boxes(cls, lo: Tensor, hi: Tensor, w_lo: Tensor, w_hi: Tensor, leaf: Tensor) -> Cells:
        """Box cells: the identity map over [lo, hi]."""
        B, n = lo.shape
        eye = torch.eye(n, dtype=DTYPE).expand(B, n, n).clone()
        zero = torch.zeros(B, n, dtype=DTYPE)
        return cls(
            lo.clone(),
            hi.clone(),
            eye,
            zero,
            eye.clone(),
            zero.clone(),
            lo.clone(),
            hi.clone(),
            w_lo.clone(),
            w_hi.clone(),
            leaf.clone(),
        )

    @property
    def batch(self) -> int:
        return self.lo.shape[0]

    def __getitem__(self, key) -> Cells:
        return Cells(**{f.name: getattr(self, f.name)[key] for f in fields(self)})

    @staticmethod
    def cat(items: list[Cells]) -> Cells:
        items = [c for c in items if c.batch]
        return Cells(
            **{f.name: torch.cat([getattr(c, f.name) for c in items]) for f in fields(Cells)}
        )

    def reroot(self) -> Cells:
        """The same cells as box cells over their concrete boxes."""
        return Cells.boxes(self.lo, self.hi, self.w_lo, self.w_hi, self.leaf)

    def with_box(self, lo: Tensor, hi: Tensor) -> Cells:
        c = Cells(**{f.name: getattr(self, f.name) for f in fields(self)})
        c.lo, c.hi = lo, hi
        return c

    def variables_box(self) -> Box:
        """The box of the step's variables: the root variables, then the nuisance."""
        return Box(torch.cat([self.root_lo, self.w_lo], 1), torch.cat([self.root_hi, self.w_hi], 1))

    def state_box(self, names=None) -> Box:
        """The concrete state box, then the nuisance: what the pixel bounds are gridded over."""
        return Box(torch.cat([self.lo, self.w_lo], 1), torch.cat([self.hi, self.w_hi], 1), names)


# ------------------------------------------------------------------------------ cutting


def _factor_counts(widths: np.ndarray, k: int) -> list[int]:
    """Cells per variable with product exactly k: k's prime factors, largest first, each to the
    live variable whose cells are then widest."""
    counts = [1] * len(widths)
    live = [j for j in range(len(widths)) if widths[j] > 0]
    factors, m, p = [], k, 2
    while m > 1:
        while m % p == 0:
            factors.append(p)
            m //= p
        p += 1
    for f in sorted(factors, reverse=True):
        j = max(live, key=lambda i: (widths[i] / counts[i], -i))
        counts[j] *= f
    return counts


def partition_box(lo: np.ndarray, hi: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Cut a box into exactly k equal cells over its non-degenerate variables. Returns (k, n)
    lower and upper corners; a ValueError says why when k cells are impossible."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"partition_box: the number of cells must be an integer >= 1, got {k!r}")
    widths = hi - lo
    if k > 1 and not (widths > 0).any():
        raise ValueError(
            f"partition_box: cannot cut a box of zero width in every variable into {k} cells"
        )
    counts = _factor_counts(widths, int(k)) if k > 1 else [1] * len(lo)
    axes = [
        split_edges(torch.tensor(lo[j], dtype=DTYPE), torch.tensor(hi[j], dtype=DTYPE), c).numpy()
        for j, c in enumerate(counts)
    ]
    grids = np.meshgrid(*[np.arange(c) for c in counts], indexing="ij")
    idx = np.stack([g.reshape(-1) for g in grids], 1)
    clo = np.stack([axes[j][idx[:, j]] for j in range(len(lo))], 1)
    chi = np.stack([axes[j][idx[:, j] + 1] for j in range(len(lo))], 1)
    return clo, chi


def bisect(cells: Cells, dim: Tensor) -> Cells:
    """Halve each cell along its variable `dim` (B,): an index into the root variables, then
    the nuisance. Returns 2B cells: every first half, then every second half."""
    n = cells.root_lo.shape[1]
    B = cells.batch
    rows = torch.arange(B)
    halves = []
    for first in (True, False):
        c = Cells(**{f.name: getattr(cells, f.name).clone() for f in fields(cells)})
        on_root = dim < n
        r, j = rows[on_root], dim[on_root]
        if len(r):
            a, b = c.root_lo[r, j], c.root_hi[r, j]
            mid = torch.clamp(0.5 * a + 0.5 * b, a, b)  # no overflow; inside [a, b]
            if first:
                c.root_hi[r, j] = mid
            else:
                c.root_lo[r, j] = mid
        r, j = rows[~on_root], dim[~on_root] - n
        if len(r):
            a, b = c.w_lo[r, j], c.w_hi[r, j]
            mid = torch.clamp(0.5 * a + 0.5 * b, a, b)
            if first:
                c.w_hi[r, j] = mid
            else:
                c.w_lo[r, j] = mid
        halves.append(c)
    out = Cells.cat(halves)
    return with_root(out, out.root_lo, out.root_hi)


def halfspace_box(lo: Tensor, hi: Tensor, a: Tensor, c: Tensor, dims: int) -> tuple[Tensor, Tensor]:
    """The box [lo, hi] (B, d) cut down, in its first `dims` variables, to a box holding every
    point z of it with a . z <= c (a: (B, d), c: (B,)); the other variables stay free. Per
    variable k in turn: a_k z_k <= c - min over the box of the other terms, so z_k is bounded
    by that over a_k (rounded outward: the sum's rounding within 2 (d + 2) EPS of its
    magnitude, the quotient's within 2 EPS). Where a variable's bound is not finite, or would
    leave it empty, it is left as it was. Returns new (lo, hi) tensors."""
    lo, hi = lo.clone(), hi.clone()
    d = lo.shape[1]
    mag = c.abs() + (a.abs() * torch.maximum(lo.abs(), hi.abs())).sum(1)
    slack = 2.0 * (d + 2) * _EPS * mag + 1e-300
    for k in range(dims):
        least = torch.minimum(a * lo, a * hi)
        room = c - (least.sum(1) - least[:, k]) + slack  # a_k z_k <= room
        ak = a[:, k]
        q = room / torch.where(ak != 0, ak, 1.0)
        pad = 2.0 * _EPS * q.abs() + 1e-300
        nh = torch.where(ak > 0, torch.minimum(hi[:, k], q + pad), hi[:, k])
        nl = torch.where(ak < 0, torch.maximum(lo[:, k], q - pad), lo[:, k])
        ok = (nl <= nh) & torch.isfinite(q) & torch.isfinite(room)
        hi[:, k] = torch.where(ok, nh, hi[:, k])
        lo[:, k] = torch.where(ok, nl, lo[:, k])
    return lo, hi


def with_root(cells: Cells, root_lo: Tensor, root_hi: Tensor) -> Cells:
    """The cells over new roots inside their own (a half of a cut, or the part where an action
    is possible): the state box is the linear functions concretised over the new root, inside
    the old box. Where they miss it in some variable (the old box was clipped to limits or to
    the envelope, and the new root's states all lie beyond), the cell holds no reachable state:
    it keeps the old box, with constant functions spanning it (conservative, and a valid cell
    whose functions and box agree, as the steps after need)."""
    out = Cells(**{f.name: getattr(cells, f.name).clone() for f in fields(cells)})
    out.root_lo, out.root_hi = root_lo, root_hi
    box = Box(root_lo, root_hi)
    lo, _ = concrete(out.lA, out.lb, box)
    _, hi = concrete(out.uA, out.ub, box)
    nlo, nhi = torch.maximum(out.lo, lo), torch.minimum(out.hi, hi)
    empty = (nlo > nhi).any(1)
    out.lo = torch.where(empty[:, None], out.lo, nlo)
    out.hi = torch.where(empty[:, None], out.hi, nhi)
    if bool(empty.any()):
        out.lA[empty], out.uA[empty] = 0.0, 0.0
        out.lb[empty], out.ub[empty] = out.lo[empty], out.hi[empty]
    return out


# ------------------------------------------------------------------------------ angles


def _shift_pad(v: Tensor, n: Tensor) -> Tensor:
    """A sound pad for `v - 2 pi n` computed in float64: the rounding of the product and the
    difference, and the gap between 2 * math.pi and the real 2 pi (under 2.5e-16 per turn)."""
    return 4.0 * _EPS * (v.abs() + TWO_PI * n.abs()) + 2.5e-16 * n.abs() + 1e-300


def wrap_angles(cells: Cells, dims: tuple[int, ...]) -> Cells:
    """Angles as arcs: each wrapped variable is shifted by a multiple of 2 pi so that its lower
    end lies in [-pi, pi); an arc of 2 pi or more becomes the whole circle [-pi, pi]."""
    if not dims or not cells.batch:
        return cells
    c = Cells(**{f.name: getattr(cells, f.name).clone() for f in fields(cells)})
    for k in dims:
        lo, hi = c.lo[:, k], c.hi[:, k]
        full = (hi - lo) >= TWO_PI
        n = torch.floor((lo + math.pi) / TWO_PI)
        n = torch.where(full, torch.zeros_like(n), n)
        s = TWO_PI * n
        pad_l, pad_u = _shift_pad(lo, n), _shift_pad(hi, n)
        c.lo[:, k] = torch.where(full, -PI_UP, lo - s - pad_l)
        c.hi[:, k] = torch.where(full, PI_UP, hi - s + pad_u)
        pb_l, pb_u = _shift_pad(c.lb[:, k], n), _shift_pad(c.ub[:, k], n)
        c.lb[:, k] = torch.where(full, -PI_UP, c.lb[:, k] - s - pb_l)
        c.ub[:, k] = torch.where(full, PI_UP, c.ub[:, k] - s + pb_u)
        c.lA[:, k] = torch.where(full[:, None], 0.0, c.lA[:, k])
        c.uA[:, k] = torch.where(full[:, None], 0.0, c.uA[:, k])
        # the shift can leave lo just below -pi by its pad: still a valid arc start
    return c


def _arc_meet(a, b, c, d):
    """Hull of the intersection of arcs [a, b] and [c, d] (tensors); where they miss, [a, b]
    (the cell is then unreachable, and keeping it is merely conservative)."""
    full = (d - c) >= TWO_PI
    lo = torch.full_like(a, math.inf)
    hi = torch.full_like(a, -math.inf)
    pad = 8.0 * _EPS * (c.abs() + d.abs() + TWO_PI) + 1e-15
    for s in (-TWO_PI, 0.0, TWO_PI):
        pl, pu = torch.maximum(a, c + s - pad), torch.minimum(b, d + s + pad)
        ok = pl <= pu
        lo = torch.where(ok, torch.minimum(lo, pl), lo)
        hi = torch.where(ok, torch.maximum(hi, pu), hi)
    keep = full | ~torch.isfinite(lo)
    return torch.where(keep, a, lo), torch.where(keep, b, hi)


def clip(cells: Cells, lo: Tensor, hi: Tensor, wrapped: tuple[int, ...] = ()) -> Cells:
    """Intersect every cell's box with [lo, hi] (n_x,) or (B, n_x) (the state's limits, or an
    enveloping box known to hold every reachable state); wrapped variables meet as arcs.
    A variable whose intersection is empty is left as it was (that cell is unreachable)."""
    lo = lo.expand_as(cells.lo)
    hi = hi.expand_as(cells.hi)
    nlo = torch.maximum(cells.lo, lo)
    nhi = torch.minimum(cells.hi, hi)
    empty = nlo > nhi
    nlo = torch.where(empty, cells.lo, nlo)
    nhi = torch.where(empty, cells.hi, nhi)
    for k in wrapped:
        nlo[:, k], nhi[:, k] = _arc_meet(cells.lo[:, k], cells.hi[:, k], lo[:, k], hi[:, k])
    return cells.with_box(nlo, nhi)


def arc_hull(lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
    """The smallest arc covering arcs [lo_i, hi_i] (each with lo in [-pi, pi) or the whole
    circle), as (start in [-pi, pi), end); the whole circle is (-pi, pi)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if (hi - lo >= TWO_PI).any():
        return -PI_UP, PI_UP
    order = np.argsort(lo)
    merged: list[list[float]] = []
    for a, b in zip(lo[order], hi[order], strict=True):
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    # the last arc may run on past pi over the first ones (their starts plus 2 pi): they are
    # one arc with it (else the largest "gap" can be covered by that arc's wrapped part)
    while len(merged) > 1 and merged[-1][1] >= merged[0][0] + TWO_PI:
        a, b = merged.pop(0)
        merged[-1][1] = max(merged[-1][1], b + TWO_PI)
    if merged[-1][1] - merged[0][0] >= TWO_PI:
        return -PI_UP, PI_UP
    # gaps between consecutive arcs, and the one across the circle's seam
    gaps = [merged[i + 1][0] - merged[i][1] for i in range(len(merged) - 1)]
    seam = merged[0][0] + TWO_PI - merged[-1][1]
    if seam <= 0 and not gaps:
        return -PI_UP, PI_UP
    best = int(np.argmax(gaps)) if gaps else -1
    if not gaps or seam >= gaps[best]:
        if seam <= 0:
            return -PI_UP, PI_UP
        return float(merged[0][0]), float(merged[-1][1])
    if gaps[best] <= 0:
        return -PI_UP, PI_UP
    start, end = merged[best + 1][0], merged[best][1] + TWO_PI
    if end - start >= TWO_PI:
        return -PI_UP, PI_UP
    return float(start), float(end)


def arc_frame(values: np.ndarray, lo: np.ndarray | float) -> np.ndarray:
    """Angles shifted by multiples of 2 pi into [lo, lo + 2 pi): the frame in which an arc
    starting at lo is an ordinary interval."""
    return lo + np.mod(values - lo, TWO_PI)


# ------------------------------------------------------------------------------ merging


def _hull_pair(alo, ahi, blo, bhi, wrapped):
    """Box hull of cell pairs (arcs for wrapped variables): (P, n_x) each."""
    lo, hi = torch.minimum(alo, blo), torch.maximum(ahi, bhi)
    for k in wrapped:
        best_lo, best_hi = lo[:, k], hi[:, k]
        for s in (-TWO_PI, TWO_PI):
            l2 = torch.minimum(alo[:, k], blo[:, k] + s)
            h2 = torch.maximum(ahi[:, k], bhi[:, k] + s)
            better = (h2 - l2) < (best_hi - best_lo)
            best_lo = torch.where(better, l2, best_lo)
            best_hi = torch.where(better, h2, best_hi)
        full = (best_hi - best_lo) >= TWO_PI
        # back into the arc convention (lo in [-pi, pi)); a shift by 2 pi is padded as above
        n = torch.floor((best_lo + math.pi) / TWO_PI)
        lo[:, k] = torch.where(full, -PI_UP, best_lo - TWO_PI * n - _shift_pad(best_lo, n))
        hi[:, k] = torch.where(full, PI_UP, best_hi - TWO_PI * n + _shift_pad(best_hi, n))
    return lo, hi


# a joined cell stays linear in its roots while its functions' gap averages below this share
# of its box's width (`_join`)
THIN = 0.5
# candidate partners per cell in `merge`: its nearest by box growth
CANDIDATES = 8


def _lin_join(A1, b1, box1: Box, A2, b2, box2: Box, lower: bool):
    """One linear function below (lower) or above both `A1 z + b1` over box1 and `A2 z + b2`
    over box2: the mean slope A, and as offset the worst of each function's gap to `A z` over
    its own box (exact concretisation, rounded outward). The gap's coefficients `Ax - A` are
    rounded, by at most EPS |Ax - A| each: over a box within |z| <= mz that moves the gap by at
    most EPS sum |Ax - A| mz, padded twice over."""
    A = 0.5 * A1 + 0.5 * A2
    ends = []
    for Ax, bx, box in ((A1, b1, box1), (A2, b2, box2)):
        C = Ax - A
        mz = torch.maximum(box.lo.abs(), box.hi.abs())[:, None]
        err = 2 * _EPS * (C.abs() * mz).sum(-1) + 1e-300
        c_lo, c_hi = concrete(C, bx, box)
        ends.append(rounding.down(c_lo - err) if lower else rounding.up(c_hi + err))
    return A, (torch.minimum(*ends) if lower else torch.maximum(*ends))


def _join(a: Cells, b: Cells, wrapped) -> Cells:
    """One cell holding both cells of each pair: over the hull of their roots, linear functions
    below both lower ones (and above both upper ones) on each one's own root (`_lin_join`), and
    the hull of their boxes. Sound for any pair: a state of either cell has a root point z in
    its own root box, which lies in the hull, where the joined functions enclose it. Pairs
    whose wrapped angles sit in frames a turn apart (their box hull shifts one by 2 pi), and
    pairs whose joined functions would be about as thick as their box, become box cells over
    the hull instead."""
    h_lo, h_hi = _hull_pair(a.lo, a.hi, b.lo, b.hi, wrapped)
    w_lo, w_hi = torch.minimum(a.w_lo, b.w_lo), torch.maximum(a.w_hi, b.w_hi)
    out = Cells.boxes(h_lo, h_hi, w_lo, w_hi, a.leaf)
    same = torch.ones(a.batch, dtype=torch.bool)
    for k in wrapped:  # the hull took no turn: it is the plain one, up to its rounding pads
        same &= ((h_lo[:, k] - torch.minimum(a.lo[:, k], b.lo[:, k])).abs() < 1.0) & (
            (h_hi[:, k] - torch.maximum(a.hi[:, k], b.hi[:, k])).abs() < 1.0
        )
        # ...and is not the whole circle, whose ends (-pi, pi) can lie near the plain hull's
        # ([-3.0, 3.4]): functions over the plain roots would reach 3.2, which the circle
        # holds as -3.08, a state they then miss
        same &= (h_hi[:, k] - h_lo[:, k]) < TWO_PI
    idx = same.nonzero()[:, 0]
    if not len(idx):
        return out
    a, b = a[idx], b[idx]
    box_a, box_b = Box(a.root_lo, a.root_hi), Box(b.root_lo, b.root_hi)
    lA, lb = _lin_join(a.lA, a.lb, box_a, b.lA, b.lb, box_b, True)
    uA, ub = _lin_join(a.uA, a.ub, box_a, b.uA, b.ub, box_b, False)
    r_lo, r_hi = torch.minimum(a.root_lo, b.root_lo), torch.maximum(a.root_hi, b.root_hi)
    # keep the joined functions only where their gap is below THIN of the box's width, on
    # average over the variables: a sheet as thick as its box holds nothing the box does not,
    # and the dynamics widen it further (Acrobot's split runs lost theta1 without this rule)
    _, gap = concrete(uA - lA, ub - lb, Box(r_lo, r_hi))
    width = out.hi[idx] - out.lo[idx]
    live = width > 0
    thin = torch.where(live, (gap / torch.where(live, width, 1.0)).clamp(max=1.0), 0.0)
    keep = thin.sum(1) < THIN * live.sum(1).clamp(min=1)
    idx, r_lo, r_hi = idx[keep], r_lo[keep], r_hi[keep]
    out.root_lo[idx], out.root_hi[idx] = r_lo, r_hi
    out.lA[idx], out.lb[idx] = lA[keep], lb[keep]
    out.uA[idx], out.ub[idx] = uA[keep], ub[keep]
    return out


def merge(cells: Cells, budget: int, wrapped: tuple[int, ...] = ()) -> tuple[Cells, int]:
    """Merge cells until at most `budget` remain: in rounds, the disjoint pairs (of one initial
    leaf) whose hull grows least, greedily, each pair joined by `_join`. Growth is the hull's
    size minus the larger part's, size being the sum of widths scaled by the step's spread per
    variable; each cell's candidates are its CANDIDATES nearest. Returns the cells and the
    number of merges."""
    merges = 0
    while cells.batch > budget:
        B = cells.batch
        need = B - budget
        lo, hi = cells.lo, cells.hi
        scale = (hi.amax(0) - lo.amin(0)).clamp(min=1e-300)
        for k in wrapped:
            scale[k] = min(float(scale[k]), TWO_PI)
        size = ((hi - lo) / scale).sum(1)
        # pairwise box growth (B, B), chunked over rows to bound memory
        cost = torch.empty(B, B, dtype=DTYPE)
        for s in range(0, B, 512):
            e = min(B, s + 512)
            a_lo, a_hi = lo[s:e, None].expand(-1, B, -1), hi[s:e, None].expand(-1, B, -1)
            b_lo, b_hi = lo[None].expand(e - s, -1, -1), hi[None].expand(e - s, -1, -1)
            h_lo, h_hi = _hull_pair(
                a_lo.reshape(-1, lo.shape[1]),
                a_hi.reshape(-1, lo.shape[1]),
                b_lo.reshape(-1, lo.shape[1]),
                b_hi.reshape(-1, lo.shape[1]),
                wrapped,
            )
            hs = ((h_hi - h_lo) / scale).sum(1).view(e - s, B)
            cost[s:e] = hs - torch.maximum(size[s:e, None], size[None])
        cost.masked_fill_(cells.leaf[:, None] != cells.leaf[None], math.inf)
        cost.fill_diagonal_(math.inf)
        k = min(CANDIDATES, B - 1)
        near_cost, near = cost.topk(k, dim=1, largest=False)
        i = torch.arange(B).repeat_interleave(k)
        j = near.reshape(-1)
        ok = torch.isfinite(near_cost.reshape(-1))
        i, j = torch.minimum(i[ok], j[ok]), torch.maximum(i[ok], j[ok])
        if not len(i):
            break  # every remaining cell is alone in its leaf
        key = torch.unique(i * B + j)
        i, j = key // B, key % B
        order = torch.argsort(cost[i, j]).tolist()
        used = [False] * B
        pick = []
        ii, jj = i.tolist(), j.tolist()
        for p in order:
            if used[ii[p]] or used[jj[p]]:
                continue
            used[ii[p]] = used[jj[p]] = True
            pick.append(p)
            if len(pick) == need:
                break
        pick = torch.tensor(pick, dtype=torch.long)
        joined = _join(cells[i[pick]], cells[j[pick]], wrapped)
        cells = Cells.cat([cells[~torch.tensor(used)], joined])
        merges += len(pick)
    return cells, merges
