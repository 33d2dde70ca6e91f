"""Per-entity pixel bounds and their alpha compositing into bounds on the whole image: the
stages behind `certgym.perception.observation_bounds`, one function per mode.

Holds `Layer` (one entity's RGBA bounds on its pixels, fitted lazily), the per-entity bounds
(`_entity_state` on a grid over the state variables the entity depends on, `_entity_paper`
through its transformation parameters), the compositing of mode `state` (`_composite_state`,
where a known colour beneath a layer is composited from that layer's own cells) and of the
other modes (`_composite`, McCormick blends), mode `joint` (`_joint`), brightness and contrast,
and the outward pads of the renderer's rounding (`_COMPOSITE_PAD`, `_widen`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from certgym.bounds import DTYPE, Box, Interval, LinearBounds, ops
from certgym.bounds.rounding import EPS, gamma, widen
from certgym.perception.pixels import (
    CellIntervals,
    Footprint,
    Grid,
    _compact,
    cell_ranges,
    choose_grid,
    fit_lines,
    footprint,
    footprint_intervals,
    share_cells,
)
from certgym.perception.texels import unit_top
from certgym.scene.scene import NUISANCE, Scene
from certgym.scene.transforms import Pose

# The renderer's fl(fl(Y fl(1 - a)) + C) with Y, a, C in [0, 1]: three roundings of at most
# UNIT each; the pad is 4 UNIT.
_COMPOSITE_PAD = 2.0 * EPS
# Below this width the colour beneath a layer counts as known in mode `state` (the composite
# is then bounded from the layer's own cells over that colour's interval, which keeps the
# correlation of alpha and colour; any width is sound there, this only picks the tighter way)
_KNOWN_WIDTH = 1e-9


class Layer:
    """One entity's layer bounds: `index` (B, P) and `bounds` (LinearBounds (B, P, 4)), fitted
    on first use when the blend did not need them."""

    def __init__(
        self,
        index: Tensor,
        bounds: LinearBounds | None = None,
        cells: CellIntervals | None = None,
        box: Box | None = None,
    ):
        self.index, self._bounds, self._cells, self._box = index, bounds, cells, box

    @property
    def bounds(self) -> LinearBounds:
        if self._bounds is None:
            self._bounds = _lines(self._cells, self._box)
        return self._bounds


def _values(scene: Scene, box: Box, grid: Grid) -> dict:
    """Interval of every scene variable on every grid cell, (B, Q); ungridded ones span the
    whole box."""
    B, Q = grid.centres.shape[:2]
    out = {}
    ivs = dict(zip(grid.dims, grid.intervals(), strict=True))
    for j, name in enumerate(scene.variables):
        if j in ivs:
            out[name] = ivs[j]
        else:
            out[name] = Interval(
                box.lo[:, j : j + 1].expand(B, Q), box.hi[:, j : j + 1].expand(B, Q)
            )
    return out


def _box_values(scene: Scene, box: Box) -> dict:
    return {
        n: Interval(box.lo[:, j : j + 1], box.hi[:, j : j + 1])
        for j, n in enumerate(scene.variables)
    }


def _entity_footprint(scene: Scene, i: int, box: Box, cells: int) -> Footprint:
    """Entity i's footprint on a grid over the variables it depends on (mode `state`), or on
    the whole box as one cell (cells=1, mode `ibp`)."""
    names = scene.entity_inputs(i)
    dims = tuple(scene.variables.index(n) for n in names)
    counts = choose_grid(scene, i, box, dims, cells) if cells > 1 else (1,) * len(dims)
    grid = Grid.over(box, dims, counts)
    cell_pose = scene.world_pose(
        i, {k: v.unsqueeze(1) for k, v in _values(scene, box, grid).items()}
    )
    box_pose = scene.world_pose(i, _box_values(scene, box))
    return footprint(scene.entities[i], scene.size, grid, cell_pose, box_pose)


def _entity_state(scene: Scene, i: int, box: Box, cells: int) -> tuple[Tensor, LinearBounds]:
    fp = _entity_footprint(scene, i, box, cells)
    lo, hi = cell_ranges(scene.entities[i], fp)
    return fp.index, _lines(CellIntervals(fp.index, lo, hi, fp.grid), box)


def _lines(ci: CellIntervals, box: Box) -> LinearBounds:
    lA, lb, uA, ub = fit_lines(ci, box.dim)
    return LinearBounds(lA, lb, uA, ub, box, ci.lo.amin(2), ci.hi.amax(2))


_MU = ("angle", "tx", "ty", "scale")


def _entity_paper(scene: Scene, i: int, box: Box, cells: int) -> tuple[Tensor, LinearBounds]:
    """The paper's route: pixel bounds in the transformation parameters mu over the interval
    hull of mu(box), composed with linear bounds of mu(z)."""
    e = scene.entities[i]
    mu_box = scene.world_pose(i, _box_values(scene, box))  # Interval fields (B, 1)
    z = LinearBounds.variables(box)
    mu_lin = scene.world_pose(i, {n: z[:, j] for j, n in enumerate(scene.variables)})
    fields = [f for f in _MU if isinstance(getattr(mu_box, f), Interval)]
    B = box.batch
    lo = (
        torch.stack([getattr(mu_box, f).lo.reshape(B) for f in fields], 1)
        if fields
        else torch.zeros(B, 0, dtype=DTYPE, device=box.device)
    )
    hi = (
        torch.stack([getattr(mu_box, f).hi.reshape(B) for f in fields], 1)
        if fields
        else torch.zeros(B, 0, dtype=DTYPE, device=box.device)
    )
    mbox = Box(lo, hi, device=box.device)
    # cells shared out by the pixel displacement each parameter causes across its range
    x0, y0, x1, y1 = e.support()
    reach = max(abs(x0 - e.pivot[0]), abs(x1 - e.pivot[0])) + max(
        abs(y0 - e.pivot[1]), abs(y1 - e.pivot[1])
    )
    w = (hi - lo).amax(0)
    disp = [float(w[k]) * (reach if f in ("angle", "scale") else 1.0) for k, f in enumerate(fields)]
    counts = share_cells(disp, cells)
    grid = Grid.over(mbox, tuple(range(len(fields))), tuple(counts))
    ivs = grid.intervals()
    cell_pose = Pose(
        **{
            f: (ivs[fields.index(f)].unsqueeze(1) if f in fields else getattr(mu_box, f))
            for f in _MU
        }
    )
    box_pose = Pose(**{f: getattr(mu_box, f) for f in _MU})
    ci = footprint_intervals(e, scene.size, grid, cell_pose, box_pose)
    lA, lb, uA, ub = fit_lines(ci, len(fields))  # affine in mu
    # substitute the linear bounds of mu(z): a.mu >= a+ . lower(mu) + a- . upper(mu)
    d = box.dim
    P, C = lb.shape[1], lb.shape[2]
    LA = torch.zeros(B, P, C, d, dtype=DTYPE, device=box.device)
    UA = torch.zeros_like(LA)
    LB, UB = lb.clone(), ub.clone()
    # Rounding: each field adds two rounded products and a rounded sum per coefficient, whose
    # function magnitudes are |a_k| mag(mu_k); over all fields the error is within
    # gamma(2 n + 2) (|b| + sum_k |a_k| mag(mu_k)) (n fields), padded with a factor 2.
    size_l, size_u = lb.abs(), ub.abs()
    for k, f in enumerate(fields):
        m = getattr(mu_lin, f)
        mlA, mlb, muA, mub = (
            m.lA[:, None, None],
            m.lb[:, None, None],
            m.uA[:, None, None],
            m.ub[:, None, None],
        )
        al, au = lA[..., k], uA[..., k]
        LA = LA + al.clamp(min=0)[..., None] * mlA + al.clamp(max=0)[..., None] * muA
        LB = LB + al.clamp(min=0) * mlb + al.clamp(max=0) * mub
        UA = UA + au.clamp(min=0)[..., None] * muA + au.clamp(max=0)[..., None] * mlA
        UB = UB + au.clamp(min=0) * mub + au.clamp(max=0) * mlb
        mag = m.mag[:, None, None]
        size_l, size_u = size_l + al.abs() * mag, size_u + au.abs() * mag
    g = 2.0 * gamma(2 * len(fields) + 2)
    floor = box.floor.view(B, 1, 1)
    LB, UB = LB - (g * size_l + floor), UB + (g * size_u + floor)
    return ci.index, LinearBounds(LA, LB, UA, UB, box, ci.lo.amin(2), ci.hi.amax(2))


# ------------------------------------------------------------------------------------ blending


def _union(indices: list[Tensor], B: int, NN: int, device) -> tuple[Tensor, Tensor]:
    """Union of per-entity pixel lists per box: (index (B, P), dense position map (B, NN + 1))."""
    mask = torch.zeros(B, NN + 1, dtype=torch.bool, device=device)
    for idx in indices:
        mask.scatter_(1, idx.clamp(max=NN), True)
    mask[:, NN] = False
    count = mask.sum(1)
    P = int(count.max()) if B else 0
    order = torch.argsort((~mask[:, :NN]).to(torch.int8), dim=1, stable=True)[:, :P]
    valid = torch.arange(P, device=device)[None] < count[:, None]
    index = torch.where(valid, order, NN)
    pos = torch.full((B, NN + 1), P, dtype=torch.long, device=device)
    pos.scatter_(1, index, torch.arange(P, device=device).expand(B, P).contiguous())
    pos[:, NN] = P
    return index, pos


def _gather_into(lb: LinearBounds, idx: Tensor, pos: Tensor, P: int, box: Box) -> LinearBounds:
    """An entity's bounds (B, P_e, C) moved to union positions (B, P, C); absent pixels are
    exactly 0."""
    B, Pe, C = lb.lb.shape
    d = box.dim
    where = pos.gather(1, idx.clamp(max=pos.shape[1] - 1))  # (B, P_e), P for padding

    def move(t, extra):
        out = torch.zeros((B, P + 1, C) + extra, dtype=DTYPE, device=t.device)
        out.scatter_(1, where.reshape((B, Pe) + (1,) * (1 + len(extra))).expand_as(t), t)
        return out[:, :P]

    return LinearBounds(
        move(lb.lA, (d,)),
        move(lb.lb, ()),
        move(lb.uA, (d,)),
        move(lb.ub, ()),
        box,
        move(lb.lo, ()),
        move(lb.hi, ()),
    )


def _pixels_of(base: Tensor, index: Tensor) -> Tensor:
    """base (B, C, NN) at pixel indices (B, P) -> (B, P, C) (padding reads pixel 0)."""
    NN = base.shape[2]
    safe = torch.where(index < NN, index, 0)
    return base.gather(2, safe[:, None].expand(-1, base.shape[1], -1)).transpose(1, 2)


def _brightness_contrast(scene: Scene, box: Box, base: Tensor, index: Tensor, Y: LinearBounds):
    """clamp(contrast * Y + brightness, 0, 1): every pixel becomes a bounded one."""
    B, _, NN = base.shape
    z = LinearBounds.variables(box)
    vars_ = scene.variables
    full_index = torch.arange(NN, device=base.device).expand(B, NN).contiguous()
    dense = LinearBounds.constant(base.transpose(1, 2), box)  # (B, NN, 3)
    if Y is not None:
        dense = _put(dense, index, Y)  # padding (index N*N) lands in _put's sink
    c = z[:, vars_.index("contrast")] if "contrast" in vars_ else NUISANCE["contrast"]
    b = z[:, vars_.index("brightness")] if "brightness" in vars_ else NUISANCE["brightness"]
    if isinstance(c, LinearBounds):
        c = c.reshape(B, 1, 1)
    if isinstance(b, LinearBounds):
        b = b.reshape(B, 1, 1)
    # the renderer's fl(fl(Y c) + b): two roundings of at most UNIT (|Y c| + |b|) each
    size = _magnitude(c) * unit_top(scene.entities) + _magnitude(b)
    out = ops.clamp(_widen(dense * c + b, 2.0 * EPS * size), 0.0, 1.0)
    return full_index, out


def _magnitude(v):
    """max |v| as a number or a (B, 1, 1) tensor."""
    if isinstance(v, LinearBounds):
        return torch.maximum(v.lo.abs(), v.hi.abs())
    return abs(float(v))


def _widen(Y: LinearBounds, pad) -> LinearBounds:
    """Y widened outward by pad (a number or a tensor broadcasting to Y's shape)."""
    lb, ub = widen(Y.lb, Y.ub, pad)
    lo, hi = widen(Y.lo, Y.hi, pad)
    return LinearBounds(Y.lA, lb, Y.uA, ub, Y.box, lo, hi)


def _composite(scene, box, base, first, results) -> tuple[Tensor, LinearBounds | None]:
    B, _, NN = base.shape
    if not results:
        return torch.full((B, 0), NN, dtype=torch.long, device=base.device), None
    index, pos = _union([idx for idx, _ in results], B, NN, base.device)
    P = index.shape[1]
    Y = LinearBounds.constant(_pixels_of(base, index), box)  # (B, P, 3)
    top = unit_top(scene.entities)
    for idx, lb in results:
        layer = _gather_into(lb, idx, pos, P, box)  # (B, P, 4)
        alpha = layer[:, :, 3:4]
        Y = _in_unit(_widen(Y * (1.0 - alpha) + layer[:, :, 0:3], _COMPOSITE_PAD), top)
    return index, Y


def _take(Y: LinearBounds, where: Tensor) -> LinearBounds:
    """Y (B, P, C) at positions `where` (B, M); position P (padding) reads position P - 1,
    whose value is then never used."""
    P = Y.shape[1]
    w = where.clamp(max=max(P - 1, 0))

    def g(t):
        return t.gather(1, w.reshape(w.shape + (1,) * (t.ndim - 2)).expand(w.shape + t.shape[2:]))

    return LinearBounds(g(Y.lA), g(Y.lb), g(Y.uA), g(Y.ub), Y.box, g(Y.lo), g(Y.hi))


def _put(Y: LinearBounds, where: Tensor, new: LinearBounds) -> LinearBounds:
    """Y with positions `where` (B, M) replaced by `new` (B, M, C); position P is dropped."""
    P = Y.shape[1]

    def s(t, v):
        full = torch.cat([t, torch.zeros_like(t[:, :1])], 1)
        idx = where.reshape(where.shape + (1,) * (v.ndim - 2)).expand_as(v)
        return full.scatter(1, idx, v)[:, :P]

    return LinearBounds(
        s(Y.lA, new.lA),
        s(Y.lb, new.lb),
        s(Y.uA, new.uA),
        s(Y.ub, new.ub),
        Y.box,
        s(Y.lo, new.lo),
        s(Y.hi, new.hi),
    )


def _cells_at(ci: CellIntervals, at: Tensor) -> CellIntervals:
    """The cell intervals of positions `at` (B, M) of each box's pixel list (position P, past
    the list, reads the last one)."""
    P = ci.lo.shape[1]
    w = at.clamp(max=max(P - 1, 0))
    g = w[:, :, None, None].expand(-1, -1, *ci.lo.shape[2:])
    return CellIntervals(ci.index.gather(1, w), ci.lo.gather(1, g), ci.hi.gather(1, g), ci.grid)


def _in_unit(Y: LinearBounds, top: float = 1.0) -> LinearBounds:
    """Every composited pixel lies in [0, 1]: Y (1 - a) + C <= (1 - a) + a when Y <= 1, C <= a,
    in float64 too (`texels.unit_top`; `top` is above 1 only for sprites whose colour exceeds
    their alpha)."""
    return LinearBounds(Y.lA, Y.lb, Y.uA, Y.ub, Y.box, Y.lo.clamp(min=0.0), Y.hi.clamp(max=top))


def _composite_state(scene, box, base, first, cells):
    """Mode `state`: each entity on its own grid. Where the image beneath an entity is still
    known (a colour u, up to the pads of the layers below), the composited pixel
    u (1 - alpha) + C is bounded directly from
    the same cells, which keeps the correlation between alpha and colour; elsewhere the
    entity's channel bounds are blended with McCormick products."""
    B, _, NN = base.shape
    dyn = list(range(first, len(scene.entities)))
    fps = [_entity_footprint(scene, i, box, cells) for i in dyn]
    entities = {}
    if not fps:
        return torch.full((B, 0), NN, dtype=torch.long, device=base.device), None, entities
    index, pos = _union([fp.index for fp in fps], B, NN, base.device)
    Y = LinearBounds.constant(_pixels_of(base, index), box)  # (B, P, 3)
    top = unit_top(scene.entities)
    for i, fp in zip(dyn, fps, strict=True):
        e = scene.entities[i]
        where = pos.gather(1, fp.index)  # (B, P_e); P for padding
        under = _take(Y, where)
        # "known" beneath: exact, or within the few ulps that the pads of the layers already
        # composited there leave (their composite range over a pixel they never cover is
        # [u - pad, u + pad]); the composite is bounded over the colour's interval
        known = ((under.hi - under.lo) <= _KNOWN_WIDTH).all(-1)
        lo, hi, clo, chi = cell_ranges(e, fp, (under.lo, under.hi))
        layer = Layer(fp.index, cells=CellIntervals(fp.index, lo, hi, fp.grid), box=box)
        entities[e.name] = layer
        new = _lines(CellIntervals(fp.index, clo, chi, fp.grid), box)
        if not bool(known.all()):
            # only the pixels over a colour not known (a tenth of the pole's, where it
            # crosses the cart) need the layer's own lines and the blend: they are gathered
            # to the front of each cell's list (P_e, the sink, in the slots past its count)
            Pe = known.shape[1]
            valid, (at,) = _compact(~known, torch.arange(Pe, device=box.device).expand_as(known))
            at = torch.where(valid, at, Pe)
            lb = _lines(_cells_at(layer._cells, at), box)  # (B, M, 4)
            u = _take(under, at)
            blend = _widen(u * (1.0 - lb[:, :, 3:4]) + lb[:, :, 0:3], _COMPOSITE_PAD)
            new = _put(new, at, blend)
        Y = _put(Y, where, _in_unit(new, top))
    return index, Y, entities


def _joint(scene: Scene, box: Box, base: Tensor, first: int, cells: int):
    """Bound the composited pixel directly on cells over all the variables the layers use."""
    B, _, NN = base.shape
    dyn = list(range(first, len(scene.entities)))
    names = sorted({n for i in dyn for n in scene.entity_inputs(i)}, key=scene.variables.index)
    dims = tuple(scene.variables.index(n) for n in names)
    # share the cells out by the largest displacement any entity sees for each variable
    counts = [1] * len(dims)
    if dims:
        per = [choose_grid(scene, i, box, dims, cells) for i in dyn]
        counts = [max(p[k] for p in per) for k in range(len(dims))]
        while math.prod(counts) > cells:
            k = max(range(len(dims)), key=lambda j: counts[j])
            counts[k] = max(1, counts[k] // 2)
    grid = Grid.over(box, dims, tuple(counts))
    values = {k: v.unsqueeze(1) for k, v in _values(scene, box, grid).items()}
    bvals = _box_values(scene, box)
    own = []
    for i in dyn:
        e = scene.entities[i]
        bp = scene.world_pose(i, bvals)
        cp = scene.world_pose(i, values)
        own.append(footprint_intervals(e, scene.size, grid, cp, bp).index)
    index, _ = _union(own, B, NN, base.device)
    Q = grid.size
    top = unit_top(scene.entities)
    ylo = _pixels_of(base, index)[:, :, None].expand(-1, -1, Q, -1)  # (B, P, Q, 3)
    yhi = ylo
    entities = {}
    for i in dyn:
        e = scene.entities[i]
        cp = scene.world_pose(i, values)
        ci = footprint_intervals(e, scene.size, grid, cp, None, index=index)
        entities[e.name] = Layer(index, cells=ci, box=box)
        a = Interval(ci.lo[..., 3:4], ci.hi[..., 3:4])
        col = Interval(ci.lo[..., :3], ci.hi[..., :3])
        y = Interval(ylo, yhi) * (1.0 - a) + col
        lo, hi = widen(y.lo, y.hi, _COMPOSITE_PAD)
        ylo, yhi = lo.clamp(0.0, top), hi.clamp(0.0, top)
    return index, _lines(CellIntervals(index, ylo, yhi, grid), box), entities
