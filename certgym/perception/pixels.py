"""Pixel-wise linear bounds of one entity's layer over a box (the paper's DeepG step, §3.2).

Holds
- `Grid`: a uniform grid of small cells over some variables of every box in a batch;
  `choose_grid` gives how many cells each variable gets for an entity, from its pixel
  displacement, and `share_cells` shares a cell budget out from such displacements;
- `footprint` (the pixels the entity can reach, as a `Footprint`, with the sprite rectangle
  each pixel sees on every cell), `cell_ranges` (the exact RGBA range on every such pixel and
  cell, optionally composited over a given colour) and `footprint_intervals` (both in one,
  as `CellIntervals`; the ranges come from `certgym.perception.texels.bilinear_range`);
- `fit_lines`: sound affine lower and upper functions from per-cell intervals.

The recipe, vectorised over boxes, pixels, cells and channels:

1. Cover the entity's variables with a grid of cells Q.
2. On each cell, interval arithmetic through the pose map and the inverse transform gives a
   rectangle of sprite coordinates; the bilinear interpolant takes its extremes over a rectangle
   at the rectangle's corners, where its edges cross texel-centre lines, and at texel centres
   inside it, so evaluating it on that small lattice gives the exact range [m_Q, M_Q].
3. Pick a slope a (least squares through the cells, and variants), then take the offset
   b = min_Q (m_Q - max_{z in Q} a.z). That line is below the pixel on every cell, hence on the
   whole box, for ANY slope; the candidate with the largest mean over the box is kept.
4. Only pixels whose rectangles meet the sprite can be non-zero; every other pixel is exactly 0.

No solver is involved (DeepG solves an LP per pixel and then runs Lipschitz optimisation to
shift it); the guarantee is the same.

Soundness against the float64 renderer, to the last ulp (issue 10):
- cells come from `split_edges`: exact, shared end points, so they cover every real state of
  the box (and the renderer evaluates floats inside it);
- interval arithmetic is rounded outward, and float rounding is monotone, so the rectangle of
  a cell contains the sprite point the renderer's own float64 inverse map computes;
- `texels.bilinear_range` pads for `grid_sample`'s float64 arithmetic (its coordinate
  unnormalisation and its weighted sum), see `texels.coordinate_error` and `_VALUE_PAD`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from certgym.bounds import DTYPE, Box, Interval, split_edges
from certgym.bounds.rounding import EPS, TINY, UNIT, nearest, up, widen
from certgym.perception.texels import bilinear_range, coordinate_error
from certgym.scene.scene import Entity, Scene
from certgym.scene.transforms import Pose, apply, inverse_map


@dataclass
class Grid:
    """Cells over `dims` (indices into the box's variables) of every box in a batch.

    Cell q of box b is the box `lo[b, q] <= z <= hi[b, q]` (B, Q, m), with end points from
    `split_edges`: the first cell starts exactly at the box's lower end, the last ends exactly
    at its upper end, and neighbours share their end points. `centres` (B, Q, m) are the cell
    midpoints and `radius` (B, m) a sound bound of |z - centre| over every cell (rounded up).
    `counts` is the number of cells per variable (the same for every box).
    """

    dims: tuple[int, ...]
    counts: tuple[int, ...]
    centres: Tensor
    radius: Tensor
    lo: Tensor | None = None
    hi: Tensor | None = None

    @property
    def size(self) -> int:
        return self.centres.shape[1]

    @classmethod
    def over(cls, box: Box, dims: tuple[int, ...], counts: tuple[int, ...]) -> Grid:
        B = box.batch
        lo, hi = box.lo[:, list(dims)], box.hi[:, list(dims)]
        if not dims:
            empty = torch.zeros(B, 1, 0, dtype=DTYPE, device=box.device)
            return cls(
                (), (), empty, torch.zeros(B, 0, dtype=DTYPE, device=box.device), empty, empty
            )
        m = len(dims)

        def mesh(axes):  # per-variable (B, n_j) values -> (B, Q, m) over the product grid
            return torch.stack(
                [
                    a.reshape((B,) + (1,) * j + (-1,) + (1,) * (m - j - 1)).expand(
                        (B,) + tuple(counts)
                    )
                    for j, a in enumerate(axes)
                ],
                -1,
            ).reshape(B, math.prod(counts), m)

        edges = [split_edges(lo[:, j], hi[:, j], n) for j, n in enumerate(counts)]  # (B, n + 1)
        clo = mesh([e[:, :-1] for e in edges])
        chi = mesh([e[:, 1:] for e in edges])
        centres = 0.5 * clo + 0.5 * chi
        # each difference is one rounded operation, so up() bounds it; the max over cells
        # then bounds |z - centre| on every cell
        radius = up(torch.maximum(chi - centres, centres - clo).amax(1))
        return cls(tuple(dims), tuple(counts), centres, radius, clo, chi)

    def intervals(self) -> list[Interval]:
        """One Interval (B, Q) per gridded variable: the cells' exact end points."""
        return [Interval(self.lo[..., j], self.hi[..., j]) for j in range(len(self.dims))]


def choose_grid(
    scene: Scene, i: int, box: Box, dims: tuple[int, ...], target: int
) -> tuple[int, ...]:
    """Cells per variable for entity i: about `target` cells in all, shared out so that each
    cell moves the sprite by a similar number of pixels (the displacement of its support
    corners when that variable alone sweeps its range, measured at the box centre)."""
    if not dims:
        return ()
    disp = []
    e = scene.entities[i]
    x0, y0, x1, y1 = e.support()
    cx = torch.tensor([x0, x1, x1, x0, 0.5 * (x0 + x1)], dtype=DTYPE, device=box.device)
    cy = torch.tensor([y0, y0, y1, y1, 0.5 * (y0 + y1)], dtype=DTYPE, device=box.device)
    centre = box.centre
    for j in dims:
        pts = []
        for end in (box.lo[:, j], box.hi[:, j]):
            z = centre.clone()
            z[:, j] = end
            vals = {k: z[:, m : m + 1] for m, k in enumerate(scene.variables)}
            pose = scene.world_pose(i, vals)
            pose = Pose(*(torch.as_tensor(getattr(pose, f), dtype=DTYPE) for f in Pose.FIELDS))
            pts.append(apply(pose, e.pivot, (cx[None], cy[None])))
        d = torch.sqrt((pts[0][0] - pts[1][0]) ** 2 + (pts[0][1] - pts[1][1]) ** 2)
        disp.append(float(d.max()))
    return share_cells(disp, target)


def share_cells(disp: list[float], target: int) -> tuple[int, ...]:
    """Cells per variable from each variable's pixel displacement over its range: refine the
    variable whose cells move the sprite most (doubling, else by one) until about `target`
    cells. Small boxes get the full budget too: even sub-pixel motions need several cells per
    variable for the fitted lines to follow the pixel's slope, and the policy downstream
    amplifies every bit of slack."""
    counts = [1] * len(disp)
    while disp:
        j = max(range(len(disp)), key=lambda k: disp[k] / counts[k])
        if disp[j] <= 0:
            break
        rest = math.prod(counts) // counts[j]
        grown = next((n for n in (2 * counts[j], counts[j] + 1) if rest * n <= target), None)
        if grown is None:
            break
        counts[j] = grown
    return tuple(counts)


def _magnitude(v) -> Tensor | float:
    """max |v| of a number, tensor or Interval field of a pose."""
    if isinstance(v, Interval):
        return torch.maximum(v.lo.abs(), v.hi.abs())
    if isinstance(v, Tensor):
        return v.abs()
    return abs(float(v))


def _source_rect(
    pose: Pose, e: Entity, px: Tensor, py: Tensor, size: float
) -> tuple[Interval, Interval]:
    """Interval rectangle of sprite points seen by pixel centres (px, py) under a pose whose
    fields are Intervals or numbers; `size`, the image side, bounds every real pixel centre.

    The inverse map `q = pivot + R(-angle) (p - t) / scale` runs on (boxes, pixels, cells)
    arrays, so it is computed in round-to-nearest Interval arithmetic and widened once by a
    bound of everything rounding can have moved it by. With M = |px| + |py| + |tx| + |ty| and
    I = |1 / scale| (their largest values), the differences p - t are off by at most u M, the
    rotation's products and sum (|cos|, |sin| <= 1) by 6 u M in all, the scaling by 8 u I M,
    the pivot's sum by u |q| more, |q| <= |pivot| + 2 I M: under 11 u (I M + |pivot|). The
    renderer's own float64 q (the same operations) is off by as much again. The pad,
    32 u (I M + |pivot|) + 2 u |q|, covers both with room; the pose fields themselves come
    outward rounded from the pose map."""
    _check_pose(pose, e)
    with nearest():
        qx, qy = inverse_map(pose, e.pivot, (px, py))
    qx = qx if isinstance(qx, Interval) else Interval.point(torch.as_tensor(qx, dtype=DTYPE))
    qy = qy if isinstance(qy, Interval) else Interval.point(torch.as_tensor(qy, dtype=DTYPE))
    # (pixel centres lie in [0, size]; padding slots beyond it are discarded later)
    M = 2.0 * float(size) + _magnitude(pose.tx) + _magnitude(pose.ty)
    inv = _inv_magnitude(pose.scale)
    piv = abs(e.pivot[0]) + abs(e.pivot[1])
    IM = inv * M
    pad = 32.0 * UNIT * (IM + piv) + 2.0 * UNIT * (piv + 2.0 * IM) + TINY
    return Interval(*widen(qx.lo, qx.hi, pad)), Interval(*widen(qy.lo, qy.hi, pad))


def _check_pose(pose: Pose, e: Entity) -> None:
    """Refuse, naming the entity, a pose that is NaN somewhere over the boxes or whose scale
    may be 0 there (the inverse map divides by it)."""
    for f in Pose.FIELDS:
        v = getattr(pose, f)
        parts = (v.lo, v.hi) if isinstance(v, Interval) else (torch.as_tensor(v),)
        if any(bool(torch.isnan(t).any()) for t in parts):
            raise ValueError(f"Entity {e.name!r}: its pose map gives {f} = NaN over the box")
    sc = pose.scale
    if isinstance(sc, Interval):
        zero = (sc.lo <= 0) & (sc.hi >= 0)
        if bool(zero.any()):
            k = int(zero.reshape(-1).nonzero()[0, 0])
            lo, hi = float(sc.lo.reshape(-1)[k]), float(sc.hi.reshape(-1)[k])
            raise ValueError(
                f"Entity {e.name!r}: its scale may be 0 over the box (scale in [{lo:.6g}, "
                f"{hi:.6g}]); a scale must keep away from 0 on the states verified"
            )
    elif bool((torch.as_tensor(sc) == 0).any()):
        raise ValueError(f"Entity {e.name!r}: its scale is 0; a scale must not be 0")


def _inv_magnitude(scale) -> Tensor | float:
    """max |1 / scale| over a scale field (a number, tensor or Interval away from 0)."""
    if isinstance(scale, Interval):
        return 1.0 / torch.minimum(scale.lo.abs(), scale.hi.abs()) * (1.0 + 4.0 * UNIT)
    if isinstance(scale, Tensor):
        return 1.0 / scale.abs() * (1.0 + 4.0 * UNIT)
    return 1.0 / abs(float(scale)) * (1.0 + 4.0 * UNIT)


def _window(pose: Pose, e: Entity, N: int, B: int, device) -> tuple[Tensor, Tensor, Tensor]:
    """Pixels (B, M) whose centres may see the sprite under an interval pose of shape (B, 1):
    the bounding box of the support corners' image. Returns flat indices (NN for pixels off
    the window of a smaller box) and the pixel centres."""
    x0, y0, x1, y1 = e.support()
    cx = torch.tensor([x0, x1, x1, x0], dtype=DTYPE, device=device)[None]
    cy = torch.tensor([y0, y0, y1, y1], dtype=DTYPE, device=device)[None]
    # round to nearest: the margins below (16 ulps of the coordinates, and 1e-6 px) cover the
    # few roundings of `apply` (the pose fields come outward rounded)
    with nearest():
        X, Y = apply(pose, e.pivot, (cx, cy))
    X = (
        X
        if isinstance(X, Interval)
        else Interval.point(torch.as_tensor(X, dtype=DTYPE).expand(B, 4))
    )
    Y = (
        Y
        if isinstance(Y, Interval)
        else Interval.point(torch.as_tensor(Y, dtype=DTYPE).expand(B, 4))
    )
    xlo, xhi = X.lo.expand(B, 4).amin(1), X.hi.expand(B, 4).amax(1)
    ylo, yhi = Y.lo.expand(B, 4).amin(1), Y.hi.expand(B, 4).amax(1)
    # 1e-6 px (as the renderer's own window) plus a relative term for large coordinates
    mx = 1e-6 + 16.0 * EPS * torch.maximum(xlo.abs(), xhi.abs())
    my = 1e-6 + 16.0 * EPS * torch.maximum(ylo.abs(), yhi.abs())
    j0 = torch.ceil(xlo - 0.5 - mx).clamp(0, N).long()
    j1 = torch.floor(xhi - 0.5 + mx).clamp(-1, N - 1).long()
    i0 = torch.ceil(ylo - 0.5 - my).clamp(0, N).long()
    i1 = torch.floor(yhi - 0.5 + my).clamp(-1, N - 1).long()
    W = int((j1 - j0 + 1).clamp(min=0).max()) if B else 0
    H = int((i1 - i0 + 1).clamp(min=0).max()) if B else 0
    jj = j0[:, None] + torch.arange(W, device=device)[None]
    ii = i0[:, None] + torch.arange(H, device=device)[None]
    ok = (jj[:, None, :] <= j1[:, None, None]) & (ii[:, :, None] <= i1[:, None, None])
    idx = torch.where(ok, ii[:, :, None] * N + jj[:, None, :], N * N).reshape(B, H * W)
    px = (jj.to(DTYPE) + 0.5)[:, None, :].expand(B, H, W).reshape(B, H * W)
    py = (ii.to(DTYPE) + 0.5)[:, :, None].expand(B, H, W).reshape(B, H * W)
    return idx, px, py


def _compact(keep: Tensor, idx: Tensor, *tensors: Tensor):
    """Move each row's kept entries to the front and cut every row to the longest count.

    `keep` is (B, M); `idx` (B, M) and `tensors` (B, M, ...) are gathered alike. Slots past a
    row's count get the largest integer as index, which callers treat as padding.
    """
    B, M = keep.shape
    count = keep.sum(1)
    P = int(count.max()) if B and M else 0
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :P]
    valid = torch.arange(P, device=keep.device)[None] < count[:, None]
    out = []
    for t in (idx,) + tensors:
        out.append(
            t.gather(1, order.reshape((B, P) + (1,) * (t.ndim - 2)).expand((B, P) + t.shape[2:]))
        )
    big = torch.iinfo(out[0].dtype).max
    out[0] = torch.where(valid, out[0], big)
    return valid, out


@dataclass
class CellIntervals:
    """Per-pixel, per-cell channel intervals of one layer: `index` (B, P) flat pixel indices
    (N*N marks padding), `lo`/`hi` (B, P, Q, C) with the grid they were computed on."""

    index: Tensor
    lo: Tensor
    hi: Tensor
    grid: Grid


@dataclass
class Footprint:
    """The pixels an entity can reach over a grid of cells, and the sprite rectangle each
    pixel sees on each cell: `index` (B, P) (N*N marks padding), `rect` four (B, P, Q)
    tensors x0, x1, y0, y1."""

    index: Tensor
    rect: tuple[Tensor, Tensor, Tensor, Tensor]
    grid: Grid


def footprint(
    entity: Entity,
    N: int,
    grid: Grid,
    cell_pose: Pose,
    box_pose: Pose | None,
    index: Tensor | None = None,
) -> Footprint:
    """The pixels entity's layer can reach, with their per-cell sprite rectangles.

    `cell_pose` has Interval (or number) fields of shape (B, 1, Q): the pose over each cell.
    `box_pose` has fields of shape (B, 1): the pose over the whole box, used to find the window
    of pixels the sprite may cover; pixels whose rectangle misses the sprite on every cell are
    dropped. Pass `index` (B, P) instead to use given pixels.
    """
    NN = N * N
    B, Q = grid.centres.shape[:2]
    device = grid.centres.device
    if index is None:
        idx, px, py = _window(box_pose, entity, N, B, device)
    else:
        idx = index
        px = (idx % N).to(DTYPE) + 0.5
        py = torch.div(idx, N, rounding_mode="floor").to(DTYPE) + 0.5
    qx, qy = _source_rect(cell_pose, entity, px[:, :, None], py[:, :, None], N)  # (B, M, Q)
    shape = (B, px.shape[1], Q)
    # the rectangles contain the renderer's float sprite points (outward interval arithmetic);
    # `bilinear_range` widens them for grid_sample's own rounding
    x0, x1 = qx.lo.expand(shape), qx.hi.expand(shape)
    y0, y1 = qy.lo.expand(shape), qy.hi.expand(shape)
    sx0, sy0, sx1, sy1 = entity.support()
    if index is None:
        ex = coordinate_error(x0, x1, entity.width)
        ey = coordinate_error(y0, y1, entity.height)
        meets = (x1 + ex > sx0) & (x0 - ex < sx1) & (y1 + ey > sy0) & (y0 - ey < sy1)
        keep = meets.any(2) & (idx < NN)
        _, (idx, x0, x1, y0, y1) = _compact(keep, idx, x0, x1, y0, y1)
        idx = torch.where(idx >= NN, NN, idx)
    # padding slots look far outside the sprite, so they are exactly 0
    off = (idx >= NN)[:, :, None]
    far = torch.tensor(sx0 - 10.0, dtype=DTYPE, device=device)
    x0, x1, y0, y1 = (torch.where(off, far, t) for t in (x0, x1, y0, y1))
    return Footprint(idx, (x0, x1, y0, y1), grid)


def cell_ranges(entity: Entity, fp: Footprint, under=None):
    """Exact channel ranges of the layer on every (pixel, cell) of a footprint: (B, P, Q, 4)
    lower and upper; with `under` (B, P, 3), or a (lower, upper) pair of them, also those of
    the layer over that colour (see `bilinear_range`)."""
    B, P, Q = fp.rect[0].shape
    if under is not None:
        pair = under if isinstance(under, tuple) else (under, under)
        lo = pair[0][:, :, None].expand(B, P, Q, 3)
        under = (lo, lo) if pair[1] is pair[0] else (lo, pair[1][:, :, None].expand(B, P, Q, 3))
    return bilinear_range(entity, *fp.rect, under=under)


def footprint_intervals(
    entity: Entity,
    N: int,
    grid: Grid,
    cell_pose: Pose,
    box_pose: Pose | None,
    index: Tensor | None = None,
) -> CellIntervals:
    """`footprint` and `cell_ranges` in one: the layer's channel intervals on every cell."""
    fp = footprint(entity, N, grid, cell_pose, box_pose, index)
    lo, hi = cell_ranges(entity, fp)
    return CellIntervals(fp.index, lo, hi, grid)


def _dot_last(a: Tensor, w: Tensor) -> Tensor:
    """sum_j a[..., j] w[..., j] over a short last axis, as elementwise products (a reduction
    over a few entries per row costs more than the products)."""
    out = a[..., 0] * w[..., 0]
    for j in range(1, a.shape[-1]):
        out = out + a[..., j] * w[..., j]
    return out


def fit_lines(cells: CellIntervals, d: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Sound affine bounds in the box variables from per-cell intervals.

    Returns (lA, lb, uA, ub) with lA of shape (B, P, C, d). For every z in a cell q:
    lA @ z + lb <= m_q <= value <= M_q <= uA @ z + ub.
    """
    grid = cells.grid
    B, P, Q, C = cells.lo.shape
    dims = list(grid.dims)
    if not dims:
        z = torch.zeros(B, P, C, d, dtype=DTYPE, device=cells.lo.device)
        return z, cells.lo.amin(2), z.clone(), cells.hi.amax(2)
    # the cells last: every product and reduction over them runs along contiguous rows
    m = cells.lo.transpose(2, 3).contiguous()  # (B, P, C, Q)
    M = cells.hi.transpose(2, 3).contiguous()
    c = grid.centres  # (B, Q, k)
    r = grid.radius  # (B, k)
    k = c.shape[-1]
    cbox = c.mean(1)  # (B, k): the box centre
    X = torch.cat([c - cbox[:, None], torch.ones(B, Q, 1, dtype=DTYPE, device=m.device)], -1)
    if not bool(torch.isfinite(X).all()):  # (the centres' mean overflows near 1.8e308)
        raise ValueError(
            f"pixel bounds: grid cell centres up to {float(c.abs().max())} in magnitude leave "
            "float64's range when the lines are fitted; bound values must stay finite"
        )
    # (B, Q, k), and a zero column for k = 1: a product with one column is a matrix-vector
    # one, whose rounding differs between a batch and its boxes alone
    pinv = torch.linalg.pinv(X)[:, : max(k, 2)].transpose(1, 2)
    if k == 1:
        pinv = torch.cat([pinv[..., :1], torch.zeros_like(pinv[..., :1])], -1)
    cT = c.transpose(1, 2)  # (B, k, Q)

    def slope(y):  # least-squares slopes through the cells, (B, P, C, k)
        return (y.reshape(B, P * C, Q) @ pinv)[..., :k].reshape(B, P, C, k)

    s_mid, s_m, s_M = slope(0.5 * (m + M)), slope(m), slope(M)
    zero = torch.zeros(B, P, C, k, dtype=DTYPE, device=m.device)
    cmag = (c.abs().amax(1) + r)[:, None, None]

    def terms(a):  # a.c_q, the reach of a over a cell, and its rounding pad (None: a = 0)
        if a is None:
            return None, None, 8 * 2.0**-52
        az = (a.reshape(B, P * C, k) @ cT).reshape(B, P, C, Q)
        aa = a.abs()
        reach = _dot_last(aa, r[:, None, None])  # max over a cell of |a.(z - c_q)|
        return az, reach, 8 * 2.0**-52 * (1.0 + _dot_last(aa, cmag))

    t_mid = terms(s_mid)  # (shared by both sides)

    def offset(a, t, vals, lower):
        # b = min_q (m_q - max_{z in q} a.z)  (lower)   or   max_q (M_q - min_{z in q} a.z)
        az, reach, pad = t
        if az is None:  # a = 0: nothing to take off but the pad
            return vals.amin(-1) - pad if lower else vals.amax(-1) + pad
        if lower:
            return (vals - az).amin(-1) - reach - pad
        return (vals - az).amax(-1) + reach + pad

    def best(cands, vals, lower):
        out_a, out_b, out_v = None, None, None
        for a, t in cands:
            b = offset(a, t, vals, lower)
            v = _dot_last(a, cbox[:, None, None]) + b  # mean over the box
            if out_a is None:
                out_a, out_b, out_v = a, b, v
                continue
            take = v > out_v if lower else v < out_v
            out_a = torch.where(take[..., None], a, out_a)
            out_b = torch.where(take, b, out_b)
            out_v = torch.where(take, v, out_v)
        return out_a, out_b

    cand_low = [(s_mid, t_mid), (s_m, terms(s_m)), (zero, terms(None))]
    cand_up = [(s_mid, t_mid), (s_M, terms(s_M)), (zero, terms(None))]
    la, lb = best(cand_low, m, True)
    ua, ub = best(cand_up, M, False)
    lA = torch.zeros(B, P, C, d, dtype=DTYPE, device=m.device)
    uA = torch.zeros_like(lA)
    lA[..., dims] = la
    uA[..., dims] = ua
    return lA, lb, uA, ub
