"""CROWN from linear input bounds: soundness on random networks, tightness, and bad input."""

from __future__ import annotations

import copy

import pytest
import torch
from helpers import assert_network_sound, random_affine, random_box, sample_box, sample_inside
from hypothesis import example, given, settings
from hypothesis import strategies as st
from torch import nn

from certgym.bounds import DTYPE, Box, LinearBounds
from certgym.perception import ObservationBounds
from certgym.policy import Affine, Clamp, CrownConfig, Network, crown, ibp, register_layer

ACTS = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid, "leaky": lambda: nn.LeakyReLU(0.1)}


def mlp(n_in, widths, act, seed, n_out=3, scale=1.0):
    torch.manual_seed(seed)
    layers, d = [], n_in
    for w in widths:
        layers += [nn.Linear(d, w), ACTS[act]()]
        d = w
    layers.append(nn.Linear(d, n_out))
    net = nn.Sequential(*layers)
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(scale)
    return net


def cnn(seed):
    torch.manual_seed(seed)
    return nn.Sequential(
        nn.Conv2d(2, 4, 3, stride=2, padding=1),
        nn.ReLU(),
        nn.Conv2d(4, 3, 3, stride=1),
        nn.Tanh(),
        nn.Flatten(),
        nn.Linear(3 * 2 * 2, 5),
        nn.ReLU(),
        nn.Linear(5, 2),
    )


def _check_sound(module, x: LinearBounds, box: Box, g, C=None, config=None, n=1000):
    net = Network(module, tuple(x.shape[1:]))
    out = crown(net, x, C=C, config=config)
    z = sample_box(box, n, g)
    v = sample_inside(x, z, g)  # (B, n, *input)
    B = v.shape[0]
    y = net(v.reshape((B * v.shape[1],) + tuple(x.shape[1:]))).reshape(B, v.shape[1], -1)
    if C is not None:
        y = y @ torch.as_tensor(C, dtype=DTYPE).T
    assert_network_sound(module, v, y, out, z, C, "CROWN bound")
    return net, out


case = st.fixed_dictionaries(
    {
        "d": st.integers(1, 6),
        "depth": st.integers(1, 5),  # hidden layers: 2 to 6 linear layers in all
        "act": st.sampled_from(sorted(ACTS)),
        "width": st.floats(0.0, 2.0),
        "scale": st.floats(0.3, 2.0),
        "seed": st.integers(0, 2**31 - 1),
    }
)


@settings(max_examples=40, deadline=None)
@given(c=case)
def test_crown_sound_on_random_mlps(c):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"])
    x = random_affine(box, 12, g, scale=0.7)
    module = mlp(12, [10] * c["depth"], c["act"], c["seed"], scale=c["scale"])
    _check_sound(module, x, box, g)


@settings(max_examples=15, deadline=None)
@given(c=case)
def test_alpha_crown_sound_and_never_looser(c):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"])
    x = random_affine(box, 8, g, scale=0.7)
    module = mlp(8, [8] * c["depth"], c["act"], c["seed"], scale=c["scale"])
    net, plain = _check_sound(module, x, box, g)
    _, alpha = _check_sound(module, x, box, g, config=CrownConfig(alpha=True, alpha_steps=15))
    assert (alpha.lower() >= plain.lower() - 1e-12).all() and (
        alpha.upper() <= plain.upper() + 1e-12
    ).all()


@settings(max_examples=15, deadline=None)
@given(d=st.integers(1, 6), width=st.floats(0.0, 1.5), seed=st.integers(0, 2**31 - 1))
def test_crown_sound_through_conv2d(d, width, seed):
    g = torch.Generator().manual_seed(seed)
    box = random_box(d, g, width)
    x = random_affine(box, 2 * 7 * 7, g, scale=0.5).reshape(box.batch, 2, 7, 7)
    _check_sound(cnn(seed), x, box, g, n=600)


@settings(max_examples=25, deadline=None)
@given(c=case)
def test_crown_never_looser_than_ibp(c):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"] + 0.5)
    x = random_affine(box, 10, g)
    net = Network(mlp(10, [12] * c["depth"], c["act"], c["seed"], scale=c["scale"]), (10,))
    out = crown(net, x)
    lo, hi = ibp(net, x)[-1]
    assert (out.lower() >= lo - 1e-12).all() and (out.upper() <= hi + 1e-12).all()


def test_logit_differences_from_a_specification_matrix():
    """Bounds on e_0 - e_1 directly are sound and tighter than the difference of bounds."""
    g = torch.Generator().manual_seed(0)
    box = random_box(3, g, 1.0, batch=8)
    x = random_affine(box, 10, g)
    module = mlp(10, [16, 16], "relu", 0)
    C = torch.tensor([[1.0, -1.0, 0.0], [0.0, 1.0, -1.0]], dtype=DTYPE)
    _, diff = _check_sound(module, x, box, g, C=C)
    out = crown(Network(module, (10,)), x)
    naive_lo = out.lower()[:, 0] - out.upper()[:, 1]
    assert (diff.lower()[:, 0] >= naive_lo - 1e-12).all()
    assert (diff.lower()[:, 0] > naive_lo + 1e-9).any()


def test_divided_affine_is_bounded_soundly():
    """`Affine(divisor=255.0)` (SB3's image normalisation) before a centring Affine and the
    first Linear: CROWN from a sparse input (the affines fused into the Linear, s = 1 / 255
    rounded in float64) and from the dense one bounds the network soundly, alike; the float32
    module divides exactly as `x / 255.0` does."""
    g = torch.Generator().manual_seed(4)
    box = random_box(2, g, 0.8, batch=3)
    B, F, K = 3, 30, 6
    base = 255.0 * torch.rand(B, F, generator=g, dtype=DTYPE)
    index = torch.stack([torch.randperm(F, generator=g)[:K] for _ in range(B)])
    sparse = ObservationBounds(base, index, random_affine(box, K, g, scale=20.0, offset=100.0))
    ref = torch.rand(F, generator=g)
    module = nn.Sequential(
        nn.Flatten(), Affine(divisor=255.0), Affine(0.5, 0.0, -ref), *mlp(F, [12], "relu", 4)
    )
    x = torch.arange(256, dtype=torch.float32)
    assert torch.equal(module[1](x), x / 255.0)
    net = Network(module, (F,))
    a, b = crown(net, sparse), crown(net, sparse.dense())
    assert torch.allclose(a.lower(), b.lower(), atol=1e-9)
    assert torch.allclose(a.upper(), b.upper(), atol=1e-9)
    z = sample_box(box, 300, g)
    v = sample_inside(sparse.dense(), z, g)
    # against the module itself in float64 (and the exact network where float64 cannot
    # decide), not Network's own model of it: a wrong model of the divisor would show
    with torch.no_grad():
        y = copy.deepcopy(module).double()(v.reshape(-1, F)).reshape(B, z.shape[1], -1)
    for out in (a, b):
        assert_network_sound(module, v, y, out, z)


def test_sparse_observation_input_matches_dense():
    """The fused sparse input (only bounded features touch the first layer) gives the same
    bounds as the dense input."""
    g = torch.Generator().manual_seed(1)
    box = random_box(2, g, 0.8, batch=3)
    B, F, K = 3, 40, 7
    base = torch.rand(B, F, generator=g, dtype=DTYPE)
    index = torch.stack([torch.randperm(F - 1, generator=g)[:K] + 1 for _ in range(B)])
    index[0, 0] = 0  # feature 0 is bounded in a row that also has padding...
    index[0, -1] = F  # ...a padding slot, which must not touch feature 0
    xb = random_affine(box, K, g, scale=0.3)
    sparse = ObservationBounds(base, index, xb)
    module = nn.Sequential(nn.Flatten(), *mlp(F, [12, 12], "tanh", 3))
    net = Network(module, (F,))
    a = crown(net, sparse)
    b = crown(net, sparse.dense())
    assert torch.allclose(a.lA, b.lA, atol=1e-12) and torch.allclose(a.lb, b.lb, atol=1e-12)
    assert torch.allclose(a.uA, b.uA, atol=1e-12) and torch.allclose(a.ub, b.ub, atol=1e-12)
    z = sample_box(box, 500, g)
    dense = sparse.dense()
    v = sample_inside(dense, z, g)
    y = net(v.reshape(-1, F)).reshape(B, z.shape[1], -1)
    assert_network_sound(module, v, y, a, z, what="CROWN bound (sparse input)")


def _flat_features(box, n, g, width, centre):
    """n features at most `width` wide: constants padded to [v - w/2, v + w/2], and tiny
    affine functions of z around v (a linear part the substitution drops)."""
    B = box.batch
    v = centre + torch.rand(B, n, generator=g, dtype=DTYPE)
    w = width * torch.rand(B, n, generator=g, dtype=DTYPE)
    w[:, 0] = width  # as wide as a flat feature can be
    w[:, 1] = 0.0  # exact
    const = LinearBounds.from_interval(v - w / 2, v + w / 2, box)
    span = float((box.hi - box.lo).abs().sum(1).max()) + 1.0
    tiny = random_affine(box, n, g, scale=0.5, slack=0.1) * (width / (8.0 * span)) + v
    return LinearBounds.cat([const, tiny], 1)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    act=st.sampled_from(["relu", "tanh"]),
    width=st.sampled_from([0.0, 1e-9, 4.8e-7, 1e-6]),
    box_width=st.sampled_from([0.0, 0.3, 3.0]),
    centre=st.sampled_from([0.0, 0.5, 1e3]),
)
# (found by CI: the two paths' rounding pads differ by 4e-12 at features near 1000)
@example(seed=588230, act="tanh", width=1e-9, box_width=3.0, centre=1e3)
def test_flat_features_enter_the_substitution_by_their_interval(
    seed, act, width, box_width, centre
):
    """A sparse input whose features are mostly flat (at most `_FLAT` wide, as the pixels no
    sprite edge crosses): CROWN's bounds hold at every sample, at tolerance 0 (flat features
    at their lower and upper functions too), and are within 1e-6 of those computed with every
    feature taken exactly (`_FLAT` below 0)."""
    import importlib

    inputs = importlib.import_module("certgym.policy.inputs")

    g = torch.Generator().manual_seed(seed)
    box = random_box(3, g, box_width, batch=3)
    B, F = 3, 60
    moving = random_affine(box, 6, g, scale=0.3)  # made 1e-3 wider, never flat:
    moving = moving + LinearBounds.from_interval(
        torch.zeros(3, 6, dtype=DTYPE), torch.full((3, 6), 1e-3, dtype=DTYPE), box
    )
    flat = _flat_features(box, 9, g, width, centre)
    xb = LinearBounds.cat([moving, flat], 1)
    # in cell 0, three of the moving features are flat too: cells differ in how many are not,
    # so some flat features of the others go through the exact product
    alt = LinearBounds.cat(
        [_flat_features(box, 3, g, width, centre)[:, :3], moving[:, 3:], flat], 1
    )
    first = (torch.arange(3) == 0)[:, None]
    parts = [torch.where(first[..., None], a, b) for a, b in ((alt.lA, xb.lA), (alt.uA, xb.uA))]
    vals = [
        torch.where(first, a, b)
        for a, b in zip((alt.lb, alt.ub, alt.lo, alt.hi), (xb.lb, xb.ub, xb.lo, xb.hi), strict=True)
    ]
    xb = LinearBounds(parts[0], vals[0], parts[1], vals[1], box, vals[2], vals[3])
    narrow = (xb.hi - xb.lo <= 1e-6).sum(1)
    assert narrow[0] > narrow[1:].max()  # (a feature at 1e-6 may round just wider)
    K = xb.shape[1]
    base = torch.rand(B, F, generator=g, dtype=DTYPE)
    index = torch.stack([torch.randperm(F, generator=g)[:K] for _ in range(B)])
    index[1, -2:] = F  # padding slots
    sparse = ObservationBounds(base, index, xb)
    module = nn.Sequential(nn.Flatten(), *mlp(F, [12, 12], act, seed % 1000))
    net = Network(module, (F,))
    out = crown(net, sparse)
    z = sample_box(box, 300, g)
    dense = sparse.dense()
    v = sample_inside(dense, z, g)
    y = net(v.reshape(-1, F)).reshape(B, z.shape[1], -1)
    assert_network_sound(module, v, y, out, z, what="CROWN bound (flat features)")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(inputs, "_FLAT", -1.0)
        exact = crown(net, sparse)
    # never tighter than the exact path but for their rounding pads, which grow with the
    # features' magnitude; within 1e-6 of it
    for a, b in ((out.lower(), exact.lower()), (exact.upper(), out.upper())):
        assert (a <= b + 1e-12 * (1.0 + centre)).all() and (b - a <= 1e-6 * (1.0 + centre)).all()


def test_clamp_affine_identity_layers_sound():
    g = torch.Generator().manual_seed(2)
    box = random_box(4, g, 2.0)
    x = random_affine(box, 6, g)
    module = nn.Sequential(
        Affine(0.5, 0.1),
        nn.Identity(),
        nn.Linear(6, 4),
        nn.Hardtanh(-0.5, 0.5),
        nn.Linear(4, 2),
        Clamp([-1.0, -0.25], [1.0, 0.375]),
    )
    _, out = _check_sound(module, x, box, g)
    assert (out.upper()[:, 1] <= 0.375).all() and (out.lower()[:, 1] >= -0.25).all()


def test_degenerate_and_wide_boxes():
    g = torch.Generator().manual_seed(3)
    for width in (0.0, 50.0):
        box = random_box(3, g, width)
        x = random_affine(box, 6, g)
        _check_sound(mlp(6, [8, 8, 8], "tanh", 4), x, box, g)


def test_unsupported_layer_names_the_registry():
    class Swish(nn.Module):
        def forward(self, x):
            return x * torch.sigmoid(x)

    with pytest.raises(ValueError, match=r"Unsupported layer for CROWN: Swish\(\).*register_layer"):
        Network(nn.Sequential(nn.Linear(3, 3), Swish()), (3,))
    with pytest.raises(ValueError, match="Linear layer .* receives an input of shape"):
        Network(nn.Sequential(nn.Linear(4, 3)), (3,))
    box = Box([0.0], [1.0])
    with pytest.raises(
        ValueError, match=r"input bounds of shape \(2,\) for a network input of shape \(3,\)"
    ):
        crown(Network(nn.Linear(3, 1), (3,)), LinearBounds.variables(Box([0.0, 0.0], [1.0, 1.0])))
    with pytest.raises(TypeError, match="input must be ObservationBounds or LinearBounds"):
        crown(Network(nn.Linear(1, 1), (1,)), box)


def test_register_layer_extends_crown():
    from certgym.policy import LAYERS, Op

    class Half(nn.Module):
        def forward(self, x):
            return 0.5 * x

    def factory(m, shape) -> Op:
        return Network(Affine(0.5, 0.0), shape).ops[0]

    register_layer(Half, factory)
    try:
        g = torch.Generator().manual_seed(5)
        box = random_box(2, g, 1.0)
        x = random_affine(box, 3, g)
        _check_sound(nn.Sequential(Half(), nn.Linear(3, 2)), x, box, g)
    finally:
        LAYERS.pop(Half)
    with pytest.raises(ValueError, match="Unsupported layer for CROWN: Half"):
        Network(nn.Sequential(Half()), (3,))


@pytest.mark.parametrize("seed", range(6))
def test_a_cells_bounds_do_not_depend_on_its_batch(seed):
    """Boxes of very different widths (so their cells need different numbers of neurons
    bounded) give the same bounds in one batch and one at a time, to float64 rounding (torch
    may sum a batch of one in another order). Before, a cell's intermediate bounds used the
    rows that padded it up to its neediest batch-mate's count, and differed by up to 0.6%."""
    g = torch.Generator().manual_seed(seed)
    box = random_box(4, g, 1.0, batch=6)
    w = torch.tensor([0.0, 1e-3, 0.05, 0.3, 1.0, 3.0], dtype=DTYPE)[:, None]
    box = Box(box.lo, box.lo + w * (box.hi - box.lo))
    x = random_affine(box, 10, g)
    net = Network(mlp(10, [16, 16, 16], "relu", seed), (10,))
    C = torch.tensor([[1.0, -1.0, 0.0]], dtype=DTYPE)
    whole = crown(net, x, C=C)
    for i in range(box.batch):
        k = slice(i, i + 1)
        xi = LinearBounds(
            x.lA[k], x.lb[k], x.uA[k], x.ub[k], Box(box.lo[k], box.hi[k]), x.lo[k], x.hi[k]
        )
        one = crown(net, xi, C=C)
        for a, b in zip(
            (whole.lA, whole.lb, whole.uA, whole.ub, whole.lo, whole.hi),
            (one.lA, one.lb, one.uA, one.ub, one.lo, one.hi),
            strict=True,
        ):
            assert ((a[k] - b).abs() <= 1e-12 * (1.0 + b.abs())).all()


def _half(box: Box, bits: int) -> Box:
    """One half of every box along each variable: the lower half where bit k of `bits` is 0
    (dyadic corners stay dyadic, so the halves lie inside exactly)."""
    mid = 0.5 * box.lo + 0.5 * box.hi
    up_ = torch.tensor([(bits >> k) & 1 for k in range(box.dim)], dtype=torch.bool)
    return Box(torch.where(up_, mid, box.lo), torch.where(up_, box.hi, mid))


@settings(max_examples=30, deadline=None)
@given(c=case, bits=st.integers(0, 2**12 - 1))
def test_bounds_kept_on_a_box_start_sound_passes_on_the_boxes_inside_it(c, bits):
    """`keep` and `prior`: the activations' input bounds kept on a box start the passes on a
    half of it, and those kept there on a half of the half (the reach loop's bisected cells):
    every generation's outputs hold at sampled points of its own box (corners included), and
    its kept bounds lie inside its prior. A prior that is wrong for the box (kept on a far
    away box) changes the outputs: the prior is used."""
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"] + 0.1)
    x = random_affine(box, 12, g, scale=0.7)
    module = mlp(12, [10] * c["depth"], c["act"], c["seed"], scale=c["scale"])
    net = Network(module, (12,))
    _, pre = crown(net, x, keep=True)
    assert pre[0].shape == (box.batch, 10 * c["depth"])
    for gen in range(2):
        box = _half(box, bits >> (6 * gen))
        xc = LinearBounds(x.lA, x.lb, x.uA, x.ub, box)  # the same functions, on the half
        out, kept = crown(net, xc, prior=pre, keep=True)
        z = sample_box(box, 600, g)
        v = sample_inside(xc, z, g)
        y = net(v.reshape(-1, 12)).reshape(box.batch, v.shape[1], -1)
        assert_network_sound(module, v, y, out, z, None, f"CROWN from the prior, generation {gen}")
        assert (kept[0] >= pre[0]).all() and (kept[1] <= pre[1]).all()
        pre = kept


def test_a_wrong_prior_is_used_and_a_misshapen_one_is_named():
    g = torch.Generator().manual_seed(3)
    box = random_box(3, g, 1.0)
    x = random_affine(box, 12, g)
    net = Network(mlp(12, [10, 10], "relu", 3), (12,))
    plain = crown(net, x)
    far = Box(box.lo + 50.0, box.hi + 50.0)
    _, wrong = crown(net, random_affine(far, 12, g, offset=40.0), keep=True)
    fooled = crown(net, x, prior=wrong)
    assert not torch.equal(fooled.lo, plain.lo)
    msg = r"prior must be \(lo, hi\), each \(2, 20\).*got \[\(2, 19\)"
    with pytest.raises(ValueError, match=msg):
        crown(net, x, prior=(wrong[0][:, 1:], wrong[1][:, 1:]))
