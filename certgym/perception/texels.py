"""The exact range of a sprite's bilinear interpolant over rectangles of sprite coordinates.

Holds `bilinear_range` (per rectangle, the RGBA range, optionally also that of the layer
composited over a colour or an interval of colours), `coordinate_error` (how far
`grid_sample`'s texel coordinate can be from the real one) and `unit_top` (the largest value a
composite can take in float64). `certgym.perception.pixels` calls it on every (pixel, cell)
of a footprint.

Within a texel square the interpolant is bilinear, so over a rectangle its extremes lie on a
small lattice: the rectangle's corners, where its edges cross texel-centre lines, and the
texel centres inside it. The lattice is evaluated with `grid_sample`, the renderer's own
arithmetic, and the range padded for that arithmetic's rounding (`_VALUE_PAD`). A rectangle
whose texels all hold one value (the zeros around a sprite, its solid interior: most of them
for the built-in sprites) skips the lattice: the interpolant is that value (`_uniform`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from certgym.bounds import DTYPE, Interval
from certgym.bounds.rounding import EPS
from certgym.scene.scene import Entity, normalised, sample_normalised

_K_MAX = 8  # lattice points per axis; wider rectangles fall back to the sprite's range
# grid_sample's weighted sum of four texels in [0, 1] with weights from rounded distances:
# at most 16 UNIT (8 EPS) from the exact bilinear value at its coordinate; a lattice value and
# the rendered value each carry that, a composite over a colour adds 3 UNIT more per value.
_VALUE_PAD = 36.0 * EPS
# Below this many rectangles one lattice of the largest size serves them all: each group costs
# about 0.15 ms of calls, more than the points it saves on a small batch.
_GROUP_FROM = 4096


def coordinate_error(a0: Tensor, a1: Tensor, size: int) -> Tensor:
    """Bound on |x - q| where x is the texel coordinate `grid_sample` computes for a sprite
    coordinate q in [a0, a1] (size: the sprite's width, or height for y).

    `bilinear` passes g = (2 q + 1) / size - 1 and the kernel (align_corners=False, zero
    padding) unnormalises x = (g + 1) size / 2 - 0.5: six rounded operations on magnitudes
    |q| and size, which add up to UNIT (6 |q| + size / 2 + 3) (worked through in the notes).
    Returned with a factor 2 of slack (and one more |q| for the caller's own widening), as
    EPS (5 |q| + size + 4)."""
    return EPS * (5.0 * torch.maximum(a0.abs(), a1.abs()) + (size + 4.0))


def unit_top(entities) -> float:
    """Upper bound of any composited value, for the renderer's float64 arithmetic: 1 when every
    sprite's colour is at most its alpha texel by texel (the built-in ones: then
    Y (1 - a) + C <= 1 holds in float64 too, by monotone rounding), else 1 plus twice the
    largest excess summed over the entities (a user sprite may exceed by up to 1e-12)."""
    excess = 0.0
    for e in entities:
        excess += max(0.0, float((e.sprite[:3] - e.sprite[3:]).max()))
    return 1.0 if excess == 0.0 else 1.0 + 2.0 * excess + 8.0 * EPS


def bilinear_range(entity: Entity, x0: Tensor, x1: Tensor, y0: Tensor, y1: Tensor, under=None):
    """Exact [min, max] of the entity's bilinear interpolant over sprite rectangles
    [x0, x1] x [y0, y1]; returns two tensors of shape (*x0.shape, 4).

    Within a texel square the interpolant is bilinear, so over a rectangle its extremes lie on
    the lattice {x0, texel-centre lines crossing (x0, x1), x1} x {the same in y}. A rectangle
    whose texels hold one value gets that value, at any width; the others spanning more than
    _K_MAX - 1 texels get the sprite's global range instead (sound, loose).

    With `under` (*x0.shape, 3), the exact range of the layer composited over that constant
    colour, `under (1 - alpha) + C`, is returned too (a linear combination of the channels, so
    also bilinear per texel square): then four tensors. `under` may also be a pair (lower,
    upper) of colours bounding the colour beneath, w apart: the range is taken over the lower
    colour, and widened by w (1 + 4 EPS) above and 4 EPS w below, since the composite rises by
    (u - lower) (1 - alpha) with the colour u, 0 <= 1 - alpha <= 1 (in float64 too, up to a few
    ulps of alpha). Sound for any w; tight for the tiny ones the layers' pads leave.

    The ranges hold for what the float64 renderer computes at any float point of the
    rectangle: the rectangle is widened by `coordinate_error` (grid_sample's texel coordinate
    may leave it by that much), and the range by that error (the interpolant moves by at most
    one sprite value per texel of coordinate) plus `_VALUE_PAD` for the rounded weighted sums.
    """
    W, H = entity.width, entity.height
    gap = None
    if isinstance(under, tuple):
        under, upper = under
        if upper is not under:
            gap = upper - under  # >= 0
    ex, ey = coordinate_error(x0, x1, W), coordinate_error(y0, y1, H)
    x0, x1, y0, y1 = x0 - ex, x1 + ex, y0 - ey, y1 + ey
    pad = ex + ey + _VALUE_PAD
    got = _bilinear_range(entity, x0, x1, y0, y1, under)
    out = []
    p = pad[..., None]
    # the composite's pads (each one rounded sum or product, within the slack of _VALUE_PAD)
    pads = (p, p) if gap is None else (p + 4.0 * EPS * gap, p + gap * (1.0 + 4.0 * EPS))
    for k, t in enumerate(got):
        q = p if k < 2 else pads[k - 2]
        out.append(t - q if k % 2 == 0 else t + q)
    return tuple(out)


def _bilinear_range(entity: Entity, x0, x1, y0, y1, under):
    fx0 = torch.floor(x0)
    fy0 = torch.floor(y0)
    flat, val = _uniform(entity, fx0, torch.ceil(x1), fy0, torch.ceil(y1))
    if bool(flat.all()):
        return _constant_range(val, under)
    if not bool(flat.any()):
        return _varying_range(entity, x0, x1, y0, y1, fx0, fy0, under)
    # Only the rectangles over texels of more than one value pay for the lattice (at 25 px,
    # CartPole's cart had 59% of its rectangles over one value, its pole 82%: the zeros around
    # a sprite and its solid interior).
    rest = (~flat).reshape(-1).nonzero()[:, 0]  # (one index for all the tensors below)
    part = [t.reshape(-1)[rest] for t in (x0, x1, y0, y1, fx0, fy0)]
    got = _varying_range(entity, *part, None if under is None else under.reshape(-1, 3)[rest])
    out = _constant_range(val, under)
    for o, g in zip(out, got, strict=True):
        o.view(-1, o.shape[-1])[rest] = g
    return out


def _uniform(entity: Entity, fx0: Tensor, cx1: Tensor, fy0: Tensor, cy1: Tensor):
    """Which rectangles see one RGBA value only, and that value: (*shape) booleans and
    (*shape, 4) values. Over [x0, x1] the interpolant mixes the texel columns floor(x0) ..
    ceil(x1) (at an integer x1 the next column has weight 0), and rows likewise; when every
    texel of that block, the zero texels beyond the sprite included, has one value c, the
    interpolant is c on the whole rectangle (its weights sum to 1), which is its exact range.

    The sprite is padded with one ring of zero texels; clamping a block's columns and rows
    into the padded sprite keeps its set of values, since every texel beyond the ring is 0
    as well. Which blocks of the padded sprite hold one value is tabulated once per sprite
    (`_block_table`), so a rectangle costs one lookup."""
    H, W = entity.height, entity.width
    table, p, values = _block_table(entity, fx0.device)
    # the block's first and last column and row in the padded sprite
    c0, c1 = ((t + 1.0).clamp_(0.0, W + 1.0).long() for t in (fx0, cx1))
    r0, r1 = ((t + 1.0).clamp_(0.0, H + 1.0).long() for t in (fy0, cy1))
    h, w = H + 2, W + 2
    if table is None:  # a large sprite: the counts from summed-area tables, 8 lookups
        flat = _block_counts(p, c0, c1, r0, r1) == 0
    else:
        flat = table[((r0 * h + r1) * w + c0) * w + c1]
    return flat, values[r0 * w + c0]  # (*shape, 4)


# Sprites whose table of blocks (rows r0 <= r1 by columns c0 <= c1 of the padded sprite, all
# pairs stored) has at most this many entries get one; larger ones count per rectangle.
_TABLE_MAX = 1 << 22


def _block_table(entity: Entity, device):
    """For the sprite padded with a ring of zeros, (H + 2, W + 2): a flat boolean table over
    (r0, r1, c0, c1) of whether the block rows r0..r1 x columns c0..c1 holds one value (None
    for a sprite too large to tabulate), the padded sprite, and its texels pixel-major
    ((h w, 4)). Cached on the entity with a copy of the sprite it was made from, and used only
    while the sprite still equals that copy: an edit through NumPy or `.data` leaves torch's
    in-place version as it was, and a table of a sprite's older texels would be unsound. (The
    comparison costs a few microseconds; the table, milliseconds.)"""
    got = getattr(entity, "_block_cache", None)
    sprite = entity.sprite
    if (
        got is not None
        and got[1] == device
        and got[0].shape == sprite.shape
        and got[0].dtype == sprite.dtype
        and got[0].device == sprite.device
        and torch.equal(got[0], sprite)
    ):
        return got[2:]
    p = torch.nn.functional.pad(sprite.to(device), (1, 1, 1, 1))  # (4, H + 2, W + 2)
    h, w = p.shape[1:]
    values = p.reshape(4, -1).t().contiguous()
    table = None
    if h * h * w * w <= _TABLE_MAX:
        r = torch.arange(h, device=device)
        c = torch.arange(w, device=device)
        r0, r1, c0, c1 = torch.meshgrid(r, r, c, c, indexing="ij")
        table = (_block_counts(p, c0, c1, r0, r1) == 0).reshape(-1)
    entity._block_cache = (sprite.detach().clone(), device, table, p, values)
    return table, p, values


def _block_counts(p: Tensor, c0, c1, r0, r1) -> Tensor:
    """How many pairs of neighbouring texels differ within the blocks rows r0..r1 x columns
    c0..c1 of the padded sprite p (4, h, w): summed-area tables of the horizontal and the
    vertical differences give each block's count in four lookups each."""
    dh = (p[:, :, 1:] != p[:, :, :-1]).any(0)  # (h, w - 1): texel (r, c) vs (r, c + 1)
    dv = (p[:, 1:] != p[:, :-1]).any(0)  # (h - 1, w): texel (r, c) vs (r + 1, c)
    sh = torch.nn.functional.pad(dh.long().cumsum(0).cumsum(1), (1, 0, 1, 0))  # (h + 1, w)
    sv = torch.nn.functional.pad(dv.long().cumsum(0).cumsum(1), (1, 0, 1, 0))  # (h, w + 1)
    # horizontal differences in rows r0..r1, columns c0..c1-1 (entry [i, j] of sh sums dh
    # over rows < i and columns < j); vertical ones in rows r0..r1-1, columns c0..c1
    fh, fv = sh.view(-1), sv.view(-1)
    nh = p.shape[2]
    nv = nh + 1
    count = fh[(r1 + 1) * nh + c1] - fh[r0 * nh + c1] - fh[(r1 + 1) * nh + c0] + fh[r0 * nh + c0]
    count += fv[r1 * nv + c1 + 1] - fv[r0 * nv + c1 + 1] - fv[r1 * nv + c0] + fv[r0 * nv + c0]
    return count


def _constant_range(val: Tensor, under):
    """`_bilinear_range` of rectangles whose interpolant is the constant `val` (*shape, 4),
    and of its composite over `under`, by the lattice's own arithmetic."""
    if under is None:
        return val, val.clone()
    comp = (under * (1.0 - val[..., 3:4])).add_(val[..., :3])
    return val, val.clone(), comp, comp.clone()


def _varying_range(entity: Entity, x0, x1, y0, y1, fx0, fy0, under):
    """`_bilinear_range` on the lattice, or the sprite's global range where a rectangle
    spans more than _K_MAX - 1 texels."""
    wide = (_points(x1, fx0) > _K_MAX) | (_points(y1, fy0) > _K_MAX)
    if not bool(wide.any()):
        return _lattice_range(entity, x0, x1, y0, y1, fx0, fy0, under)
    # Wide rectangles get the sprite's global range (and interval arithmetic for the
    # composite); only the others pay for the lattice.
    s = entity.sprite.to(x0.device)
    glo = torch.minimum(s.amin((1, 2)), torch.zeros(4, dtype=DTYPE, device=x0.device))
    ghi = s.amax((1, 2))
    lo = glo.expand(x0.shape + (4,)).clone()
    hi = ghi.expand(x0.shape + (4,)).clone()
    if under is not None:
        a = Interval(lo[..., 3:4], hi[..., 3:4])
        c = Interval(under, under) * (1.0 - a) + Interval(lo[..., :3], hi[..., :3])
        # a layer over [0, 1] stays there (also in float64, see `unit_top`)
        clo, chi = c.lo.clamp(min=0.0), c.hi.clamp(max=unit_top([entity]))
    keep = ~wide
    if bool(keep.any()):
        part = [t[keep] for t in (x0, x1, y0, y1, fx0, fy0)]
        got = _lattice_range(entity, *part, None if under is None else under[keep])
        lo[keep], hi[keep] = got[0], got[1]
        if under is not None:
            clo[keep], chi[keep] = got[2], got[3]
    return (lo, hi) if under is None else (lo, hi, clo, chi)


def _points(x1: Tensor, fx0: Tensor) -> Tensor:
    """Lattice points per axis a rectangle [x0, x1] needs, fx0 = floor(x0): the texel-centre
    lines fx0 + k, k = 0 .. ceil(x1) - fx0, clamped into [x0, x1], so the first is x0 and the
    last x1 (integer arithmetic on floats, exact: no rounding can drop x1)."""
    return torch.ceil(x1) - fx0 + 1.0


def _lattice_range(entity: Entity, x0, x1, y0, y1, fx0, fy0, under):
    """`bilinear_range` for rectangles spanning at most _K_MAX - 1 texels: the exact range
    over the lattice. From _GROUP_FROM rectangles on, they are grouped by the lattice they
    need (most need 2 x 2 or 2 x 3 points, a few 3 x 3 or more), each group on a lattice of
    its own size: the same points as one lattice of the largest size, less the copies of x1
    and y1 that the clamp makes of the points past them."""
    shape = x0.shape
    if not x0.numel():
        return _lattice_group(entity, x0, x1, y0, y1, fx0, fy0, under, 1, 1)
    kx = _points(x1, fx0).clamp(1, _K_MAX).reshape(-1).long()
    ky = _points(y1, fy0).clamp(1, _K_MAX).reshape(-1).long()
    groups = None
    if kx.numel() >= _GROUP_FROM:  # (few rectangles: one lattice for all, fewer calls)
        key = kx * (_K_MAX + 1) + ky
        groups, counts = torch.unique(key, return_counts=True)
    if groups is None or len(groups) == 1:
        return _lattice_group(entity, x0, x1, y0, y1, fx0, fy0, under, int(kx.max()), int(ky.max()))
    # sorted by group, each group is one slice
    perm = torch.argsort(key)
    flat = [t.reshape(-1)[perm] for t in (x0, x1, y0, y1, fx0, fy0)]
    und = None if under is None else under.reshape(-1, under.shape[-1])[perm]
    parts, start = [], 0
    for g, n in zip(groups.tolist(), counts.tolist(), strict=True):
        s = slice(start, start + n)
        start += n
        parts.append(
            _lattice_group(
                entity,
                *(t[s] for t in flat),
                None if und is None else und[s],
                g // (_K_MAX + 1),
                g % (_K_MAX + 1),
            )
        )
    outs = []
    for k in range(len(parts[0])):
        got = torch.cat([p[k] for p in parts])
        o = torch.empty_like(got)
        o[perm] = got
        outs.append(o.reshape(shape + got.shape[-1:]))
    return tuple(outs)


def _lattice_group(entity: Entity, x0, x1, y0, y1, fx0, fy0, under, Kx: int, Ky: int):
    """The exact range over lattices of Kx x Ky points (enough for every rectangle given)."""
    shape = x0.shape
    x0, x1, y0, y1, fx0, fy0 = (t.reshape(-1) for t in (x0, x1, y0, y1, fx0, fy0))
    ax = torch.arange(Kx, dtype=DTYPE, device=x0.device)[:, None]
    ay = torch.arange(Ky, dtype=DTYPE, device=x0.device)[:, None]
    xs = torch.minimum(torch.maximum(fx0 + ax, x0), x1)  # (Kx, S)
    ys = torch.minimum(torch.maximum(fy0 + ay, y0), y1)  # (Ky, S)
    # `bilinear` at the lattice (Kx, Ky, S), the rectangles last so that the reductions over
    # the lattice run along contiguous rows; the normalisation is elementwise, so it is taken
    # on xs and ys before they are broadcast (the same floats, Kx + Ky instead of Kx Ky work)
    gx = normalised(xs, entity.width)[:, None]
    gy = normalised(ys, entity.height)[None]
    v = sample_normalised(entity, gx, gy).reshape(4, Kx * Ky, x0.shape[0])  # (4, Kx Ky, S)
    lo = v.amin(1).t().reshape(shape + (4,))
    hi = v.amax(1).t().reshape(shape + (4,))
    if under is None:
        return lo, hi
    u = under.reshape(-1, 3).t()[:, None]  # (3, 1, S)
    comp = (u * (1.0 - v[3:4])).add_(v[:3])  # (3, Kx Ky, S); in place: the same floats
    clo = comp.amin(1).t().reshape(shape + (3,))
    chi = comp.amax(1).t().reshape(shape + (3,))
    return lo, hi, clo, chi
