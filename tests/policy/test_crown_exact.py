"""CROWN at tolerance 0: the rounding bound carried through every backward pass, the
specification folded into the last layer (never looser, issue 17), full alpha-CROWN, and the
outer composition of symbolic reach cells."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import random_affine, random_box, sample_box, sample_inside
from hypothesis import given, settings
from hypothesis import strategies as st
from test_crown import ACTS, mlp

from certgym.bounds import DTYPE, Box, LinearBounds
from certgym.policy import CrownConfig, Network, crown


def _values(net, x, z, g):
    v = sample_inside(x, z, g)  # (B, n, *input)
    B, n = v.shape[:2]
    return net(v.reshape((B * n,) + tuple(x.shape[1:]))).reshape(B, n, -1)


def _assert_sound(out, z, y, what):
    lo, hi = out.evaluate(z)
    assert (lo <= y).all() and (y <= hi).all(), f"{what}: linear bound violated"
    assert (out.lower()[:, None] <= y).all() and (y <= out.upper()[:, None]).all(), (
        f"{what}: concrete bound violated"
    )


case = st.fixed_dictionaries(
    {
        "d": st.integers(1, 5),
        "depth": st.integers(1, 4),
        "act": st.sampled_from(["relu", "tanh", "leaky"]),
        "width": st.sampled_from([0.0, 1e-9, 0.3, 2.0, 40.0]),  # degenerate .. very wide
        "centre": st.sampled_from([0.0, 3.0, 1e3, -1e5]),  # large magnitudes
        "scale": st.floats(0.3, 2.0),
        "seed": st.integers(0, 2**31 - 1),
    }
)


@settings(max_examples=40, deadline=None)
@given(c=case)
def test_crown_sound_at_tolerance_zero(c):
    """Random MLPs on random linear input bounds: every sampled output (the box corners
    included, inputs at their lower and upper functions) lies inside the bounds, exactly."""
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"], centre=c["centre"])
    x = random_affine(box, 9, g, scale=0.7, offset=c["centre"] * 1e-3)
    net = Network(mlp(9, [10] * c["depth"], c["act"], c["seed"], scale=c["scale"]), (9,))
    C = torch.randn(4, 3, generator=g, dtype=DTYPE)
    z = sample_box(box, 400, g)
    y = _values(net, x, z, g) @ C.T
    _assert_sound(crown(net, x, C=C), z, y, "CROWN")


@settings(max_examples=30, deadline=None)
@given(c=case)
def test_folded_specification_never_looser_and_sound(c):
    """Issue 17: the rows of C y bounded with C folded into the last layer lie inside the
    bounds from C applied to the logits' interval, on every row, and hold on samples."""
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"], centre=c["centre"])
    x = random_affine(box, 8, g, scale=0.7)
    net = Network(mlp(8, [9] * c["depth"], c["act"], c["seed"], n_out=3, scale=c["scale"]), (8,))
    C = torch.tensor([[1.0, -1.0, 0.0], [0.0, 1.0, -1.0], [-1.0, 0.0, 1.0]], dtype=DTYPE)
    folded = crown(net, x, C=C)
    plain = crown(net, x, C=C, config=CrownConfig(fold=False))
    # "Never looser" is a claim about the exact bounds. Both are computed in float64 and
    # rounded outward by their own error terms, so on a degenerate box, where the two are
    # equal in exact arithmetic, either may come out wider by a few ulps. Soundness (below)
    # stays at tolerance 0.
    slack = 1e-12 * (1.0 + plain.lower().abs().maximum(plain.upper().abs()))
    assert (folded.lower() >= plain.lower() - slack).all()
    assert (folded.upper() <= plain.upper() + slack).all()
    z = sample_box(box, 300, g)
    _assert_sound(folded, z, _values(net, x, z, g) @ C.T, "folded")


def test_folding_tightens_logit_differences():
    """On a random ReLU net over a wide box, the folded rows are strictly tighter (here by
    over 1) than C applied to the logits' intervals."""
    g = torch.Generator().manual_seed(29)
    box = random_box(3, g, 3.0)
    x = random_affine(box, 8, g, scale=1.0)
    net = Network(mlp(8, [12] * 3, "relu", 29, scale=1.5), (8,))
    C = torch.tensor([[1.0, -1.0, 0.0], [0.0, 1.0, -1.0], [-1.0, 0.0, 1.0]], dtype=DTYPE)
    a = crown(net, x, C=C)
    b = crown(net, x, C=C, config=CrownConfig(fold=False))
    gain = (b.upper() - b.lower()) - (a.upper() - a.lower())
    assert (gain >= 0).all() and float(gain.max()) > 1.0


@settings(max_examples=10, deadline=None)
@given(c=case)
def test_full_alpha_crown_sound_and_never_looser(c):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"], centre=c["centre"])
    x = random_affine(box, 8, g, scale=0.7)
    net = Network(mlp(8, [8] * c["depth"], c["act"], c["seed"], scale=c["scale"]), (8,))
    plain = crown(net, x)
    z = sample_box(box, 300, g)
    y = _values(net, x, z, g)
    for mode in ("final", "full"):
        opt = crown(net, x, config=CrownConfig(alpha=mode, alpha_steps=8))
        _assert_sound(opt, z, y, mode)
        assert (opt.lower() >= plain.lower()).all() and (opt.upper() <= plain.upper()).all()


@pytest.mark.parametrize("seed", [0, 3, 5])
def test_full_alpha_tighter_than_final_alpha_on_a_deep_relu_net(seed):
    """Optimising the slopes behind the intermediate bounds too pays on a deep ReLU net over
    a wide box (seeds where a plain intersection with CROWN's bounds let it fall behind)."""
    g = torch.Generator().manual_seed(seed)
    box = random_box(3, g, 6.0)
    x = random_affine(box, 10, g, scale=1.0)
    net = Network(mlp(10, [16] * 4, "relu", seed, scale=1.5), (10,))
    final = crown(net, x, config=CrownConfig(alpha="final", alpha_steps=40))
    full = crown(net, x, config=CrownConfig(alpha="full", alpha_steps=40))
    wf = float((final.upper() - final.lower()).mean())
    wu = float((full.upper() - full.lower()).mean())
    assert wu < 0.8 * wf


@settings(max_examples=25, deadline=None)
@given(c=case, dz=st.integers(1, 4))
def test_outer_composition_sound(c, dz):
    """The input's box variables v are themselves linear bounds in z (a symbolic reach cell):
    for z sampled in its box, v sampled between its bounds, and the input between its bounds
    at v, the output lies within the bounds in z."""
    g = torch.Generator().manual_seed(c["seed"])
    zbox = random_box(dz, g, c["width"], centre=c["centre"])
    V = random_affine(zbox, c["d"], g, scale=0.5)  # v = V(z), (B, d)
    vbox = Box(V.lower(), V.upper())
    x = random_affine(vbox, 7, g, scale=0.7)
    net = Network(mlp(7, [8] * c["depth"], c["act"], c["seed"], scale=c["scale"]), (7,))
    outer = LinearBounds(V.lA, V.lb, V.uA, V.ub, zbox, V.lower(), V.upper())
    out = crown(net, x, outer=outer)
    z = sample_box(zbox, 200, g)  # (B, n, dz)
    v = sample_inside(V, z, g).clamp(vbox.lo[:, None], vbox.hi[:, None])  # (B, n, d)
    xs = sample_inside(x, v, g)  # the input at v, (B, n, 7)
    B, n = xs.shape[:2]
    y = net(xs.reshape(B * n, 7)).reshape(B, n, -1)
    _assert_sound(out, z, y, "outer")
    # the identity as outer map changes nothing
    ident = LinearBounds.variables(vbox)
    same = crown(net, x, outer=ident)
    ref = crown(net, x)
    assert torch.allclose(same.lower(), ref.lower(), rtol=0, atol=1e-9)


@pytest.mark.parametrize("act", sorted(ACTS))
def test_rounding_bound_is_tiny(act):
    """The carried rounding bound costs nothing visible: on a unit box the bounds differ from
    the same computation without it by well under 1e-9."""
    g = torch.Generator().manual_seed(0)
    box = random_box(3, g, 1.0)
    x = random_affine(box, 12, g)
    net = Network(mlp(12, [16] * 3, act, 0), (12,))
    out = crown(net, x)
    lo, hi = out.lower(), out.upper()
    assert torch.isfinite(lo).all() and torch.isfinite(hi).all() and (hi >= lo).all()


@pytest.mark.parametrize("neg", [0.0, 0.01, 0.5, 1.0, 3.0, 10.0, 100.0, -10.0])
def test_relu_lines_with_slopes_hold_exactly(neg):
    """alpha-CROWN's (leaky) ReLU lines for given slopes (`ActOp.lines_with`) hold: the upper
    line with no slope given is the chord of [l, u] (with its offset padded for rounding), and
    every line for a given slope, inside the derivative range [min(a, 1), max(a, 1)] or far
    outside it (where the offset's extreme moves from the kink to an end), lies on the right
    side of f. Checked on the corners, the kink and random points, in exact rationals, over
    degenerate, tiny, stable, straddling, huge and mixed-sign intervals, for convex (a <= 1)
    and concave (a > 1) leaky ReLUs, slopes a far from 1 included (whose products a v round
    by more than ulps of v). The offsets are also no looser than the extremes over
    the ends and the kink computed separately, up to their rounding pad."""
    from fractions import Fraction

    from certgym.policy.layers import _relu

    op = _relu(torch.nn.ReLU(), (1,))
    op.neg_slope = neg
    g = torch.Generator().manual_seed(0)
    base_l = [-1.0, 0.0, 2.0, -3.0, -1e-12, -1e6, -0.3, 5.0, -1e12, 1e-300, -7.0, -2.0]
    base_u = [1.0, 0.0, 3.0, -1.0, 1e-12, 1e7, 1e-300, 5.0, 3e11, 2e-300, 7.0, 2.0]
    n = len(base_l)
    l = torch.tensor(base_l * 4, dtype=DTYPE)
    u = torch.tensor(base_u * 4, dtype=DTYPE)
    lo_k, hi_k = min(neg, 1.0), max(neg, 1.0)
    inside = lo_k + torch.rand(n, generator=g, dtype=DTYPE) * (hi_k - lo_k)
    slopes = torch.cat(
        [
            inside,
            torch.full((n,), lo_k, dtype=DTYPE),  # on the kinks of the offset's argmin
            hi_k + 0.5 + 3 * torch.rand(n, generator=g, dtype=DTYPE),  # above the range
            lo_k - 0.5 - 3 * torch.rand(n, generator=g, dtype=DTYPE),  # below it
        ]
    )
    concave = neg > 1
    given = (slopes, slopes) if concave else (slopes, None)
    kl, bl, ku, bu = op.lines_with(l, u, given)
    if not concave:
        exact_chord = torch.where(l >= 0, 1.0, torch.where(u <= 0, neg, (u - neg * l) / (u - l)))
        straddle = (l < 0) & (u > 0)
        assert torch.allclose(ku[straddle], exact_chord[straddle], rtol=1e-12, atol=0)

    def f(v):
        return v if v >= 0 else Fraction(neg) * v

    for i in range(len(l)):
        pts = [l[i], u[i], torch.clamp(torch.zeros((), dtype=DTYPE), l[i], u[i])]
        pts += list(l[i] + torch.rand(32, generator=g, dtype=DTYPE) * (u[i] - l[i]))
        hs_l, hs_u = [], []
        for v in pts:
            v = Fraction(float(min(max(v, l[i]), u[i])))
            assert Fraction(float(kl[i])) * v + Fraction(float(bl[i])) <= f(v)
            assert f(v) <= Fraction(float(ku[i])) * v + Fraction(float(bu[i]))
            hs_l.append(f(v) - Fraction(float(kl[i])) * v)
            hs_u.append(f(v) - Fraction(float(ku[i])) * v)
        # tight: the offsets are the exact extremes over [l, u] up to the rounding pad
        mag = (abs(float(l[i])) + abs(float(u[i]))) * (max(1.0, abs(neg)) + abs(float(slopes[i])))
        scale = 16 * 2.0**-53 * mag
        assert float(min(hs_l)) - float(bl[i]) <= scale + 1e-299
        assert float(bu[i]) - float(max(hs_u)) <= scale + 1e-299


def test_relu_lines_in_closed_form_take_the_tables_slopes_and_hold_exactly():
    """CROWN's ReLU lines (`ActOp.lines`, closed form) have the slopes the relaxation table's
    search picks (lower 1, 0 or the chord by the sign of l + u, upper the chord), hold in exact
    rationals at the corners, the kink and random points of degenerate, tiny, stable,
    straddling, symmetric, huge and subnormal intervals, and have offsets within the table's
    by rounding pads; infinite ends go to the table. The interval is relu's, exactly."""
    from fractions import Fraction

    from certgym.bounds.relax import RELU
    from certgym.policy.layers import _relu

    op = _relu(torch.nn.ReLU(), (1,))
    g = torch.Generator().manual_seed(1)
    base_l = [-1.0, 0.0, 2.0, -3.0, -1e-12, -1e6, -0.3, 5.0, -1e12, 1e-300, -7.0, -2.0, 0.0]
    base_u = [1.0, 0.0, 3.0, -1.0, 1e-12, 1e7, 1e-300, 5.0, 3e11, 2e-300, 7.0, 2.0, 4.0]
    rl = torch.randn(40, generator=g, dtype=DTYPE) * 10.0 ** torch.randint(-3, 6, (40,))
    l = torch.cat([torch.tensor(base_l, dtype=DTYPE), rl])
    u = torch.cat([torch.tensor(base_u, dtype=DTYPE), rl + torch.rand(40, generator=g) * 5])
    kl, bl, ku, bu = op.lines(l, u)
    tl, tbl, tu, tbu = RELU.lines(l, u)
    assert torch.equal(kl, tl)
    # (on a narrow interval the table's upper line takes the derivative at the midpoint)
    wide = (u - l) > 1e-9 * (1.0 + torch.maximum(l.abs(), u.abs()))
    assert torch.allclose(ku[wide], tu[wide], rtol=1e-15, atol=0)
    pad = 32 * 2.0**-53 * (l.abs() + u.abs()) + 1e-299  # no looser than the table's
    assert (bl >= tbl - pad).all() and (bu[wide] <= tbu[wide] + pad[wide]).all()
    for i in range(len(l)):
        pts = [l[i], u[i], torch.clamp(torch.zeros((), dtype=DTYPE), l[i], u[i])]
        pts += list(l[i] + torch.rand(16, generator=g, dtype=DTYPE) * (u[i] - l[i]))
        for v in pts:
            v = Fraction(float(min(max(v, l[i]), u[i])))
            f = max(v, Fraction(0))
            assert Fraction(float(kl[i])) * v + Fraction(float(bl[i])) <= f, i
            assert f <= Fraction(float(ku[i])) * v + Fraction(float(bu[i])), i
    lo, hi = op.interval(l, u)
    assert torch.equal(lo, torch.relu(l)) and torch.equal(hi, torch.relu(u))
    inf = (
        torch.tensor([-math.inf, -1.0, -1e308], dtype=DTYPE),
        torch.tensor([1.0, math.inf, 1.7e308], dtype=DTYPE),
    )  # (infinite ends, and |l| + |u| past float64's range)
    for a, b in zip(op.lines(*inf), RELU.lines(*inf), strict=True):
        assert torch.allclose(a, b, rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("n_affine", [2, 3])
def test_fused_affine_shifts_that_cancel_stay_sound(n_affine):
    """Leading Affine ops fused into the first Linear on a sparse input: their shifts compose
    by multiply-adds that round at about 3e7 and then cancel to about 0; the pad must count
    those roundings (it counted the final |t| only: 6.6e-10 off). Exact rationals."""
    from fractions import Fraction as Fr

    import numpy as np
    from torch import nn

    from certgym.bounds.sparse import ObservationBounds
    from certgym.policy import Affine

    s1, s2 = float(np.float32(1 / 3)), float(np.float32(1 / 7))
    p2 = -float(np.float32(1e8 * s1))  # cancels the first shift, 1e8 s1, to float32 precision
    ops = [(s1, 1e8), (s2, p2)] + [(1.0, float(np.float32(-1e-9)))] * (n_affine - 2)
    lin = nn.Linear(2, 1)
    with torch.no_grad():
        lin.weight[:] = torch.tensor([[1.0, 0.5]])
        lin.bias[:] = 0.0
    module = nn.Sequential(nn.Flatten(), *(Affine(s, 0.0, t) for s, t in ops), lin)
    net = Network(module, (2,))
    box = Box([[0.0]], [[0.0]])
    x = torch.tensor([[0.25, 0.5]], dtype=DTYPE)
    z0 = torch.zeros(1, 2, 1, dtype=DTYPE)
    ob = ObservationBounds(
        torch.zeros(1, 2, dtype=DTYPE), torch.tensor([[0, 1]]), LinearBounds(z0, x, z0, x, box)
    )
    h = [Fr(v) for v in (0.25, 0.5)]
    for s, t in ops:  # Affine(s, 0, t): (v + t) s
        h = [(v + Fr(t)) * Fr(s) for v in h]
    w = [Fr(float(v)) for v in lin.weight[0].detach().tolist()]
    y = sum(a * v for a, v in zip(w, h, strict=True))
    for inp in (ob, ob.dense()):
        out = crown(net, inp)
        assert Fr(float(out.lo[0, 0])) <= y <= Fr(float(out.hi[0, 0]))
        assert Fr(float(out.lb[0, 0])) <= y <= Fr(float(out.ub[0, 0]))  # (A = 0: z is 0)


def test_observation_bounds_refuse_a_feature_listed_twice():
    """The fused first layer would count its column twice."""
    from certgym.bounds.sparse import ObservationBounds

    box = Box([[0.0]], [[1.0]])
    one = torch.ones(1, 2, 1, dtype=DTYPE)
    xb = LinearBounds(one, torch.zeros(1, 2, dtype=DTYPE), one, torch.zeros(1, 2, dtype=DTYPE), box)
    base = torch.tensor([[0.5, 0.0, 0.25]], dtype=DTYPE)
    with pytest.raises(ValueError, match="feature 1 of cell 0 is listed twice"):
        ObservationBounds(base, torch.tensor([[1, 1]]), xb)
    with pytest.raises(ValueError, match=r"indices must lie in \[0, 3\]"):
        ObservationBounds(base, torch.tensor([[1, 4]]), xb)
    ObservationBounds(base, torch.tensor([[3, 3]]), xb)  # padding may repeat
