"""The exact range of a sprite's bilinear interpolant over rectangles (perception.texels).

Containment runs at tolerance 0 against `bilinear` (grid_sample, the renderer's float64
arithmetic); exactness allows the documented pad (coordinate error plus 36 EPS, ~1e-13)."""

from __future__ import annotations

import pytest
import torch
from helpers import TOL_EXACT as TOL

from certgym.bounds import DTYPE
from certgym.perception import texels
from certgym.perception.texels import _K_MAX, bilinear_range
from certgym.scene import Entity, Pose
from certgym.scene.scene import bilinear


def _entity(seed: int) -> Entity:
    g = torch.Generator().manual_seed(seed)
    alpha = torch.rand(1, 6, 9, generator=g, dtype=DTYPE)
    alpha[alpha < 0.3] = 0.0  # transparent texels too
    rgb = torch.rand(3, 6, 9, generator=g, dtype=DTYPE) * alpha  # premultiplied
    return Entity("blob", torch.cat([rgb, alpha]), (0.0, 0.0), lambda: Pose())


def _rectangles(n: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Rectangles over and around the sprite: points, sub-texel, a few texels, and wider than
    the lattice (which fall back to the global range), mixed in one batch."""
    g = torch.Generator().manual_seed(seed)
    x0 = torch.rand(n, generator=g, dtype=DTYPE) * 13.0 - 2.0
    y0 = torch.rand(n, generator=g, dtype=DTYPE) * 10.0 - 2.0
    scale = torch.tensor([0.0, 0.3, 3.0, 2.0 * _K_MAX], dtype=DTYPE)[torch.arange(n) % 4]
    x1 = x0 + torch.rand(n, generator=g, dtype=DTYPE) * scale
    y1 = y0 + torch.rand(n, generator=g, dtype=DTYPE) * scale
    return x0, x1, y0, y1


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("with_under", [False, True])
def test_bilinear_range_contains_every_sampled_value(seed, with_under):
    e = _entity(seed)
    x0, x1, y0, y1 = _rectangles(64, seed)
    under = torch.rand(64, 3, generator=torch.Generator().manual_seed(seed), dtype=DTYPE)
    got = bilinear_range(e, x0, x1, y0, y1, under if with_under else None)
    g = torch.Generator().manual_seed(seed + 10)
    # corners of each rectangle plus 400 uniform points in it
    t = torch.rand(2, 64, 400, generator=g, dtype=DTYPE)
    t = torch.cat(
        [
            torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 1.0], dtype=DTYPE)
            .view(2, 1, 4)
            .expand(2, 64, 4),
            t,
        ],
        -1,
    )
    X = x0[:, None] + t[0] * (x1 - x0)[:, None]
    Y = y0[:, None] + t[1] * (y1 - y0)[:, None]
    v = bilinear(e, X, Y)  # (4, 64, 404)
    lo, hi = got[0].movedim(-1, 0)[..., None], got[1].movedim(-1, 0)[..., None]
    assert bool((v >= lo - TOL).all()) and bool((v <= hi + TOL).all())
    if with_under:
        comp = under.T[..., None] * (1.0 - v[3:4]) + v[:3]
        clo, chi = got[2].movedim(-1, 0)[..., None], got[3].movedim(-1, 0)[..., None]
        assert bool((comp >= clo - TOL).all()) and bool((comp <= chi + TOL).all())


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("gap", [0.0, 1e-15, 1e-9, 0.5])
def test_composite_over_an_interval_colour_contains_every_sampled_value(seed, gap):
    """`under` as a (lower, upper) pair: the composite over any colour between them, at any
    point of the rectangle, lies within the range (it rises with the colour since 1 - alpha
    >= 0); with equal colours it is the single-colour range."""
    e = _entity(seed)
    x0, x1, y0, y1 = _rectangles(64, seed)
    g = torch.Generator().manual_seed(seed + 20)
    ulo = torch.rand(64, 3, generator=g, dtype=DTYPE) * (1.0 - gap)
    uhi = ulo + gap
    got = bilinear_range(e, x0, x1, y0, y1, (ulo, uhi))
    if gap == 0.0:
        single = bilinear_range(e, x0, x1, y0, y1, ulo)
        assert all(torch.equal(a, b) for a, b in zip(got, single, strict=True))
    t = torch.rand(3, 64, 300, generator=g, dtype=DTYPE)
    t[:, :, :4] = torch.tensor([[0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 1.0, 1.0], [0.0, 1.0, 1.0, 0.0]])[
        :, None
    ]
    X = x0[:, None] + t[0] * (x1 - x0)[:, None]
    Y = y0[:, None] + t[1] * (y1 - y0)[:, None]
    v = bilinear(e, X, Y)  # (4, 64, 300)
    u = ulo.T[..., None] + t[2][None] * gap  # colours between the two, the ends included
    u = torch.minimum(torch.maximum(u, ulo.T[..., None]), uhi.T[..., None])
    comp = u * (1.0 - v[3:4]) + v[:3]
    clo, chi = got[2].movedim(-1, 0)[..., None], got[3].movedim(-1, 0)[..., None]
    assert bool((comp >= clo - TOL).all()) and bool((comp <= chi + TOL).all())


def test_bilinear_range_is_exact_on_narrow_rectangles_and_global_on_wide_ones():
    e = _entity(3)
    x0, x1, y0, y1 = _rectangles(64, 3)
    lo, hi = bilinear_range(e, x0, x1, y0, y1)
    narrow = ((x1 - x0.floor()) <= _K_MAX - 1) & ((y1 - y0.floor()) <= _K_MAX - 1)

    # narrow: the range is attained at points of the rectangle; a fine grid plus the
    # texel-centre lines (where a bilinear patch's extremes lie) finds it
    def coords(a0, a1):
        t = torch.linspace(0.0, 1.0, 101, dtype=DTYPE)
        lines = a0.floor()[:, None] + torch.arange(_K_MAX + 1, dtype=DTYPE)
        pts = torch.cat([a0[:, None] + t * (a1 - a0)[:, None], lines], 1)
        return torch.minimum(torch.maximum(pts, a0[:, None]), a1[:, None])

    cx, cy = coords(x0, x1), coords(y0, y1)
    X = cx[:, :, None].expand(-1, -1, cy.shape[1])
    Y = cy[:, None, :].expand(-1, cx.shape[1], -1)
    v = bilinear(e, X, Y).flatten(2)
    assert torch.allclose(v.amin(-1).T[narrow], lo[narrow], atol=1e-12)
    assert torch.allclose(v.amax(-1).T[narrow], hi[narrow], atol=1e-12)
    # wide: the sprite's global range (with 0 for the transparent surroundings), or, where a
    # rectangle lies wholly in those surroundings, 0 (test_rectangles_over_one_value_...)
    glo = torch.minimum(e.sprite.amin((1, 2)), torch.zeros(4, dtype=DTYPE))
    ghi = e.sprite.amax((1, 2))
    outside = (x0.ceil() > e.width) | (y0.ceil() > e.height) | (x1 < -1.0) | (y1 < -1.0)
    wide = ~narrow & ~outside
    k = int(wide.sum())
    assert k and bool((~narrow & outside).any())
    assert bool((lo[wide] <= glo).all()) and torch.allclose(lo[wide], glo.expand(k, 4))
    assert bool((hi[wide] >= ghi).all()) and torch.allclose(hi[wide], ghi.expand(k, 4))
    far = ~narrow & outside
    assert bool((lo[far] <= 0).all() & (hi[far] >= 0).all() & (hi[far] - lo[far] < 1e-12).all())


def _plateaus() -> Entity:
    """A sprite like the built-in ones: solid blocks of one colour (a transparent hole, an
    opaque core, a translucent band), an antialiased edge of random texels, zeros around."""
    g = torch.Generator().manual_seed(7)
    s = torch.zeros(4, 12, 16, dtype=DTYPE)
    s[:, 1:11, 1:15] = torch.tensor([0.3, 0.2, 0.1, 1.0], dtype=DTYPE)[:, None, None]
    s[:, 4:7, 5:9] = 0.0  # a hole
    s[:, 8:10, 2:14] = torch.tensor([0.1, 0.1, 0.2, 0.4], dtype=DTYPE)[:, None, None]
    a = torch.rand(1, 12, 16, generator=g, dtype=DTYPE)
    edge = torch.ones(12, 16, dtype=torch.bool)
    edge[1:11, 1:15] = False
    s[3:4, edge] = a[0, edge]
    s[:3, edge] = torch.rand(3, 12, 16, generator=g, dtype=DTYPE)[:, edge] * a[0, edge]
    return Entity("plateaus", s, (0.0, 0.0), lambda: Pose())


def _block_values(e: Entity, x0, x1, y0, y1):
    """The distinct RGBA values of each rectangle's texel block (columns floor(x0) ..
    ceil(x1), rows likewise, zero texels beyond the sprite), after `bilinear_range`'s own
    widening by `coordinate_error`: a count per rectangle, and the first texel's value."""
    ex, ey = texels.coordinate_error(x0, x1, e.width), texels.coordinate_error(y0, y1, e.height)
    counts, first = [], []
    for a0, a1, b0, b1 in zip(x0 - ex, x1 + ex, y0 - ey, y1 + ey, strict=True):
        # (columns and rows beyond the first ring of zeros add only more zeros)
        c0, c1 = (min(max(int(v), -1), e.width) for v in (a0.floor(), a1.ceil()))
        r0, r1 = (min(max(int(v), -1), e.height) for v in (b0.floor(), b1.ceil()))
        cols, rows = range(c0, c1 + 1), range(r0, r1 + 1)
        vals = [
            tuple(e.sprite[:, r, c].tolist()) if 0 <= r < e.height and 0 <= c < e.width
            else (0.0,) * 4
            for r in rows for c in cols
        ]  # fmt: skip
        counts.append(len(set(vals)))
        first.append(vals[0])
    return torch.tensor(counts), torch.tensor(first, dtype=DTYPE)


@pytest.mark.parametrize("table", [True, False])
@pytest.mark.parametrize("with_under", [False, True])
def test_rectangles_over_one_value_get_it_exactly(with_under, table, monkeypatch):
    """A rectangle whose texels (the zeros around the sprite included) hold one value gets
    that value, padded as the lattice's, at any width and far outside the sprite; the others
    get the lattice's ranges bit for bit. Sampled values lie inside at tolerance 0. Both ways
    of finding the one-value blocks: the sprite's table of blocks, and the per-rectangle
    counts that sprites too large for a table use."""
    if not table:
        monkeypatch.setattr(texels, "_TABLE_MAX", 0)
    e = _plateaus()
    assert (texels._block_table(e, torch.device("cpu"))[0] is None) is not table
    g = torch.Generator().manual_seed(11)
    n = 600
    x0 = torch.rand(n, generator=g, dtype=DTYPE) * 22.0 - 3.0
    y0 = torch.rand(n, generator=g, dtype=DTYPE) * 18.0 - 3.0
    scale = torch.tensor([0.0, 0.4, 1.5, 4.0, 40.0], dtype=DTYPE)[torch.arange(n) % 5]
    x1 = x0 + torch.rand(n, generator=g, dtype=DTYPE) * scale
    y1 = y0 + torch.rand(n, generator=g, dtype=DTYPE) * scale
    x0[::9], x1[::9] = x0[::9].floor(), x1[::9].ceil()  # edges on texel-centre lines
    x0[5::37] += 1e12  # large magnitudes, far outside
    x1[5::37] += 1e12
    y0[6::41], y1[6::41] = -1e9, 1e9  # spanning the sprite and far beyond
    under = torch.rand(n, 3, generator=g, dtype=DTYPE) if with_under else None
    got = bilinear_range(e, x0, x1, y0, y1, under)
    count, first = _block_values(e, x0, x1, y0, y1)
    one = count == 1
    assert 100 < int(one.sum()) < n - 100  # both kinds, many of each
    # the one-value rectangles: the value, padded (for the coordinate's rounding, which grows
    # with its magnitude, and the weighted sum's); far less than the global range
    pad = texels.coordinate_error(x0, x1, e.width) + texels.coordinate_error(y0, y1, e.height)
    pad = (2.0 * pad + 1e-12)[one, None]
    for t in got[:2]:
        assert bool(((t[one] - first[one]).abs() <= pad).all())
    if with_under:
        comp = under * (1.0 - first[:, 3:]) + first[:, :3]
        for t in got[2:]:
            assert bool(((t[one] - comp[one]).abs() <= pad).all())
    # the others: the lattice's (or the global) ranges, bit for bit
    monkeypatch.setattr(
        texels, "_uniform", lambda ent, a, *_: (torch.zeros_like(a, dtype=torch.bool), None)
    )
    lattice = bilinear_range(e, x0, x1, y0, y1, under)
    assert all(torch.equal(a[~one], b[~one]) for a, b in zip(got, lattice, strict=True))
    # containment, at tolerance 0: corners, texel-centre lines and random points
    t = torch.rand(2, n, 300, generator=g, dtype=DTYPE)
    t[:, :, :4] = torch.tensor([[0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 1.0, 1.0]], dtype=DTYPE)[:, None]
    X = x0[:, None] + t[0] * (x1 - x0)[:, None]
    Y = y0[:, None] + t[1] * (y1 - y0)[:, None]
    X[:, 4:12] = torch.minimum(
        torch.maximum(x0.floor()[:, None] + torch.arange(8), x0[:, None]), x1[:, None]
    )
    v = bilinear(e, X, Y)  # (4, n, 300)
    lo, hi = got[0].movedim(-1, 0)[..., None], got[1].movedim(-1, 0)[..., None]
    assert bool((v >= lo).all()) and bool((v <= hi).all())
    if with_under:
        comp = under.T[..., None] * (1.0 - v[3:4]) + v[:3]
        clo, chi = got[2].movedim(-1, 0)[..., None], got[3].movedim(-1, 0)[..., None]
        assert bool((comp >= clo).all()) and bool((comp <= chi).all())


@pytest.mark.parametrize("with_under", [False, True])
def test_rectangles_of_mixed_lattice_sizes_get_what_each_gets_alone(with_under, monkeypatch):
    """Large batches of rectangles are grouped by the lattice they need (2 x 2 points up to
    _K_MAX x _K_MAX, and the wide ones' global range), each group on a lattice of its own
    size; small ones share one lattice of the largest size. Both give bit for bit the ranges
    of each rectangle bounded on its own."""
    e = _entity(4)
    x0, x1, y0, y1 = _rectangles(96, 4)
    x1[::7] = x1[::7].ceil()  # right edges on texel-centre lines, where a lattice ends
    under = torch.rand(96, 3, generator=torch.Generator().manual_seed(4), dtype=DTYPE)
    u = under if with_under else None
    shared = bilinear_range(e, x0, x1, y0, y1, u)  # 96 < _GROUP_FROM: one lattice
    monkeypatch.setattr(texels, "_GROUP_FROM", 1)
    grouped = bilinear_range(e, x0, x1, y0, y1, u)
    assert all(torch.equal(a, b) for a, b in zip(shared, grouped, strict=True))
    for i in range(96):
        s = slice(i, i + 1)
        alone = bilinear_range(e, x0[s], x1[s], y0[s], y1[s], None if u is None else u[s])
        assert all(torch.equal(a[s], b) for a, b in zip(grouped, alone, strict=True)), i


@pytest.mark.parametrize("how", ["torch", "numpy", "data", "replace"])
def test_the_table_of_blocks_follows_an_edit_of_the_sprite_and_copies_leave_it_out(how):
    """`_block_table` is cached with the sprite it was made from: after an edit (here: the
    sprite made one value), in place through torch, through a NumPy view or `.data` (which
    torch's in-place version does not count), or by a new tensor, a rectangle gets the edited
    sprite's range; a copy of the entity carries no table, so its own sprite's is built."""
    import copy

    e = _plateaus()
    # a rectangle across several values, and one inside the hole: one value (0), in the table
    x0, x1 = torch.tensor([0.3, 5.6], dtype=DTYPE), torch.tensor([5.3, 6.4], dtype=DTYPE)
    y0, y1 = torch.tensor([0.3, 4.6], dtype=DTYPE), torch.tensor([5.3, 5.4], dtype=DTYPE)
    before = bilinear_range(e, x0, x1, y0, y1)
    assert float(before[1][1].abs().max()) < 1e-12  # the hole's rectangle: 0 (and its pad)
    assert texels._block_table(e, torch.device("cpu")) is not None
    twin = copy.deepcopy(e)
    assert not hasattr(twin, "_block_cache")
    if how == "torch":
        with torch.no_grad():
            e.sprite.fill_(0.25)
    elif how == "numpy":
        e.sprite.numpy()[:] = 0.25
    elif how == "data":
        e.sprite.data.fill_(0.25)
    else:
        e.sprite = torch.full_like(e.sprite, 0.25)
    lo, hi = bilinear_range(e, x0, x1, y0, y1)
    assert float((hi - lo).max()) < 1e-9 and float((lo - 0.25).abs().max()) < 1e-9
    again = bilinear_range(twin, x0, x1, y0, y1)  # the copy kept the sprite as it was
    assert all(torch.equal(a, b) for a, b in zip(again, before, strict=True))
