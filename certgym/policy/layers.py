"""The layers CROWN understands: a torch module flattened into `Op`s, in float64.

Holds `Network` (a plain torch module as a list of supported layers), the layer registry
(`LAYERS`: module type -> factory of an `Op`, extended with `register_layer`), the `Op`s
themselves (affine ops map a backward coefficient matrix Lambda to Lambda W; activations carry
a relaxation from `certgym.bounds.relax`), and two torch modules of certgym's own: `Clamp`
(SB3's action clip, an activation with its own relaxation) and `Affine` (a constant elementwise
`(x + pre_shift) * scale + shift`: image normalisation, `CenteredExtractor`; an exact affine
layer). `certgym.policy.sb3.extract_actor` builds actors from them.

Every op's interval propagation (`Op.interval`, the IBP half of CROWN's pre-activation bounds)
is rounded outward: a d-term dot product computed in float64 is within gamma_d = d u / (1 - d u)
(u = 2^-53) of its magnitude sum, whatever the summation order, so each interval is widened by
gamma of the magnitudes involved.

`Network(..., float32=True)` stands for the module's float32 forward pass, the one SB3's
`predict` runs: every op then also has `f32_err`, a bound on how far its float32 result can be
from the exact op applied to the same (float32) input, from a bound m on that input's magnitude.
An n-term float32 dot product is within gamma32_n |W| m (u = 2^-24, any summation order, fused
multiply-adds included) plus 2n times float32's smallest normal for underflow; reshapes, ReLU
and `Clamp` are exact; Hardtanh clamps at its limits rounded to float32, and a leaky ReLU
multiplies by its slope rounded to float32; `Affine` rounds at most four times per element
(gamma32(5) is taken); tanh and sigmoid are taken to be within 4 float32 ulps of 1 (8 u32,
absolute: their values lie in [-1, 1]), which `tests/policy/test_float32.py` checks for torch's
kernels. The model needs IEEE float32 arithmetic, which `certgym.reach.deployed` checks before a run
(TF32 or bfloat16 products, subnormals read as 0, NNPACK's Winograd convolutions, and CUDA's
convolutions and reciprocal divisions are refused). A float32 network's parameters must be
float32.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from certgym.bounds import DTYPE
from certgym.bounds.relax import PointSlope, Relaxation, clamp, get_relaxation, leaky_relu

_U = 2.0**-53  # unit roundoff of float64
_U32 = 2.0**-24  # unit roundoff of float32
# float32's smallest normal number: an underflowing product or quotient is off by less (also
# where a kernel flushes subnormal results to zero; subnormal inputs read as zero are refused)
_FLOOR32 = 2.0**-126
# tanh and sigmoid in float32: within 4 ulps of 1, which bounds their values (an assumption
# about torch's kernels, checked by tests/policy/test_float32.py)
_SMOOTH32 = 8 * _U32


def gamma(n: int) -> float:
    """gamma_n = n u / (1 - n u): the relative error bound of an n-term float64 sum of products
    (Higham, Accuracy and Stability of Numerical Algorithms, Lemma 3.1), for any order."""
    return n * _U / (1.0 - n * _U)


def gamma32(n) -> float:
    """gamma_n for float32 arithmetic (u = 2^-24), padded by 1e-9 relative for the float64
    arithmetic that evaluates it; n may be a tensor."""
    return n * _U32 / (1.0 - n * _U32) * (1.0 + 1e-9)


class Clamp(nn.Module):
    """`clamp(x, low, high)` with constant (per-element) limits: SB3's action clip.

    The limits are kept in `dtype` (float32 by default; float64 for a float64 action space)
    and the clip is computed in the wider of it and the input's dtype, as `np.clip` does: a
    float32 action clipped to a float64 bound such as 0.7 is that float64 bound, not the
    float32 number nearest to it (which may lie on the other side of it)."""

    def __init__(self, low, high, dtype: torch.dtype = torch.float32):
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=dtype).reshape(-1))
        self.register_buffer("high", torch.as_tensor(high, dtype=dtype).reshape(-1))

    def forward(self, x: Tensor) -> Tensor:
        dt = torch.promote_types(x.dtype, self.low.dtype)
        return torch.minimum(torch.maximum(x.to(dt), self.low.to(dt)), self.high.to(dt))


class Affine(nn.Module):
    """`(x / divisor + pre_shift) * scale + shift` with constant (per-element) tensors and an
    optional constant `divisor` (None: no division): SB3's image normalisation
    (`Affine(divisor=255.0)`, `obs / 255.0`), or `CenteredExtractor`'s
    `(x - reference) * scale`, computed in the same order so that the float32 module matches
    SB3's bit for bit."""

    def __init__(self, scale=1.0, shift=0.0, pre_shift=0.0, divisor: float | None = None):
        super().__init__()
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))
        self.register_buffer("shift", torch.as_tensor(shift, dtype=torch.float32))
        self.register_buffer("pre_shift", torch.as_tensor(pre_shift, dtype=torch.float32))
        self.divisor = None if divisor is None else float(divisor)

    def forward(self, x: Tensor) -> Tensor:
        if self.divisor is not None:
            # a division, as SB3 writes it: the product with the float32 nearest 1/255 rounds
            # differently for about half of the 256 pixel values
            x = x / self.divisor
        return (x + self.pre_shift.to(x.dtype)) * self.scale.to(x.dtype) + self.shift.to(x.dtype)


# ---------------------------------------------------------------------------------- layers


class Op:
    """One layer of a `Network`. Affine ops map Lambda backwards; activations have a
    relaxation.

    `exact` ops (reshapes) lose nothing to rounding; for the others `fan` is the number of
    terms of one output's dot product (for the forward rounding pad) and `terms` an upper bound
    on the number of terms of one entry of `back(lam)` and of `bias(lam)`.
    """

    affine = True
    exact = False
    relaxation: Relaxation | None = None

    def __init__(self, in_shape: tuple[int, ...]):
        self.in_shape = in_shape
        self.out_shape = in_shape
        self.fan = 1

    @property
    def terms(self) -> int:
        return math.prod(self.out_shape) + 1

    def forward(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def back(self, lam: Tensor) -> Tensor:
        """Lambda (B, c, *out_shape) -> Lambda W (B, c, *in_shape)."""
        raise NotImplementedError

    def bias(self, lam: Tensor) -> Tensor:
        """Lambda . b, shape (B, c)."""
        return torch.zeros(lam.shape[:2], dtype=lam.dtype, device=lam.device)

    def bias_abs(self) -> Tensor | float:
        """|b|, broadcastable to the output (0 without a bias)."""
        return 0.0

    def interval(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """Interval propagation, rounded outward: centre c and radius r enclose [lo, hi] (r is
        rounded up), and the image c' +- r' is widened by gamma_(fan + 3) of the magnitudes
        |W| (|c| + r) + |b| that its dot products sum."""
        c = 0.5 * lo + 0.5 * hi
        r = torch.nextafter(torch.maximum(c - lo, hi - c), torch.tensor(math.inf, dtype=lo.dtype))
        c2 = self.forward(c)
        r2 = self.forward_abs(r)
        if self.exact:
            return c2 - r2, c2 + r2
        pad = gamma(self.fan + 3) * (self.forward_abs(c.abs() + r) + self.bias_abs()) + 1e-300
        return c2 - r2 - pad, c2 + r2 + pad

    def forward_abs(self, r: Tensor) -> Tensor:
        """|W| r (no bias)."""
        raise NotImplementedError

    def f32_err(self, m: Tensor) -> Tensor | None:
        """A bound on |float32 result - exact result| per output element, for float32 inputs
        of magnitude at most m (B, *in_shape); None where the float32 op is exact."""
        raise ValueError(
            f"{type(self).__name__} has no float32 error model, which bounding the deployed "
            "(float32) forward pass needs (reach does): define f32_err(m) on the Op its "
            "register_layer factory returns (see certgym.policy.layers.Op.f32_err)"
        )


def _dot32(op: Op, m: Tensor) -> Tensor:
    """`f32_err` of a float32 dot product op of `op.fan` terms (its bias one of them)."""
    # (each product and each sum may also underflow, or be flushed to 0: under _FLOOR32 each)
    return gamma32(op.fan) * (op.forward_abs(m) + op.bias_abs()) + 2 * op.fan * _FLOOR32


class LinearOp(Op):
    def __init__(self, m: nn.Linear, in_shape):
        super().__init__(in_shape)
        if in_shape != (m.in_features,):
            raise ValueError(f"Linear layer {m} receives an input of shape {in_shape}")
        self.W = m.weight.detach().to(DTYPE)
        self.b = None if m.bias is None else m.bias.detach().to(DTYPE)
        self.out_shape = (m.out_features,)
        self.fan = m.in_features + 1

    def forward(self, x):
        return F.linear(x, self.W, self.b)

    def forward_abs(self, r):
        return F.linear(r, self.W.abs())

    def back(self, lam):
        return lam @ self.W

    def bias(self, lam):
        return super().bias(lam) if self.b is None else lam @ self.b

    def bias_abs(self):
        return 0.0 if self.b is None else self.b.abs()

    f32_err = _dot32


class ConvOp(Op):
    def __init__(self, m: nn.Conv2d, in_shape):
        super().__init__(in_shape)
        if len(in_shape) != 3 or in_shape[0] != m.in_channels:
            raise ValueError(f"Conv2d layer {m} receives an input of shape {in_shape}")
        if m.padding_mode != "zeros" or isinstance(m.padding, str):
            raise ValueError(f"Unsupported Conv2d padding {m.padding!r}/{m.padding_mode!r} in {m}")
        self.W = m.weight.detach().to(DTYPE)
        self.b = None if m.bias is None else m.bias.detach().to(DTYPE)
        self.kw = dict(stride=m.stride, padding=m.padding, dilation=m.dilation, groups=m.groups)
        probe = F.conv2d(torch.zeros((1,) + in_shape, dtype=DTYPE), self.W, None, **self.kw)
        self.out_shape = tuple(probe.shape[1:])
        self.fan = m.in_channels // m.groups * math.prod(m.kernel_size) + 1
        # output_padding so that conv_transpose2d returns exactly the input size
        self.opad = tuple(
            in_shape[1 + k]
            - (
                (self.out_shape[1 + k] - 1) * m.stride[k]
                - 2 * m.padding[k]
                + m.dilation[k] * (m.kernel_size[k] - 1)
                + 1
            )
            for k in range(2)
        )

    def forward(self, x):
        return F.conv2d(x, self.W, self.b, **self.kw)

    def forward_abs(self, r):
        return F.conv2d(r, self.W.abs(), None, **self.kw)

    def back(self, lam):
        B, c = lam.shape[:2]
        out = F.conv_transpose2d(
            lam.reshape((B * c,) + self.out_shape),
            self.W,
            None,
            output_padding=self.opad,
            **self.kw,
        )
        return out.reshape((B, c) + self.in_shape)

    def bias(self, lam):
        if self.b is None:
            return super().bias(lam)
        return (lam.sum((-2, -1)) * self.b).sum(-1)

    def bias_abs(self):
        return 0.0 if self.b is None else self.b.abs()[:, None, None]

    # (a direct or GEMM convolution: each output an fan-term dot product; a Winograd or FFT
    # kernel would round otherwise)
    f32_err = _dot32


class FlattenOp(Op):
    exact = True

    def __init__(self, m: nn.Flatten, in_shape):
        super().__init__(in_shape)
        if m.start_dim != 1 or m.end_dim != -1:
            raise ValueError(f"Only Flatten(start_dim=1, end_dim=-1) is supported, got {m}")
        self.out_shape = (math.prod(in_shape),)

    def forward(self, x):
        return x.reshape(x.shape[0], -1)

    def forward_abs(self, r):
        return self.forward(r)

    def back(self, lam):
        return lam.reshape(lam.shape[:2] + self.in_shape)

    def f32_err(self, m):
        return None


class IdentityOp(Op):
    exact = True

    def forward(self, x):
        return x

    def forward_abs(self, r):
        return r

    def back(self, lam):
        return lam

    def f32_err(self, m):
        return None


def affine32(m: Tensor, s_abs: Tensor, t_mag: Tensor) -> Tensor:
    """`AffineOp.f32_err` from its |s| and t_mag (also gathered per feature, by the fused first
    layer): x / d, + p, * scale, + shift round at most four times, each relative to a partial
    result within |s| m + t_mag (docs/soundness.md); gamma32(5) keeps one to spare."""
    return gamma32(5) * (m * s_abs + t_mag) + 4 * _FLOOR32


class AffineOp(Op):
    """`Affine` as x s + t. With a divisor, s = scale / divisor is a float64 quotient within
    one unit roundoff of the exact one (`divided`): the op's fan and terms count it as one
    more rounding, and a fused input adds it to its constants' (`certgym.policy.inputs`)."""

    def __init__(self, m: Affine, in_shape):
        super().__init__(in_shape)
        scale = m.scale.detach().to(DTYPE)
        # (x + p) s + t = x s + (p s + t); the product of two float32 numbers is exact in float64
        self.t = m.pre_shift.detach().to(DTYPE) * scale + m.shift.detach().to(DTYPE)
        self.divided = m.divisor is not None
        self.s = scale / m.divisor if self.divided else scale
        self.fan = 2 if self.divided else 1
        # |pre_shift scale| + |shift|: the magnitudes the float32 sums round at
        self.t_mag = (m.pre_shift.detach().to(DTYPE) * scale).abs() + m.shift.detach().to(
            DTYPE
        ).abs()
        self.module = m  # its float32 forward, for constant inputs (certgym.policy.inputs)

    @property
    def terms(self) -> int:
        return math.prod(self.out_shape) + (2 if self.divided else 1)

    def forward(self, x):
        return x * self.s + self.t

    def forward_abs(self, r):
        return r * self.s.abs()

    def back(self, lam):
        return lam * self.s

    def bias(self, lam):
        return (lam * self.t.expand(self.in_shape)).reshape(lam.shape[:2] + (-1,)).sum(-1)

    def bias_abs(self):
        return self.t.abs()

    def f32_err(self, m):
        return affine32(m, self.s.abs(), self.t_mag)


class ActOp(Op):
    """An elementwise activation with a relaxation. `kinks`: the points where a piecewise
    linear activation bends (it is exactly linear on any interval without one inside), or
    None for a smooth activation."""

    affine = False

    def __init__(self, relaxation: Relaxation, in_shape, kinks=None, f32_model=None):
        super().__init__(in_shape)
        self.relaxation = relaxation
        self.kinks = kinks
        # float32: "exact", "smooth" (values in [-1, 1], within `_SMOOTH32`), "leaky" (the
        # product with the slope rounded to float32), a number (a constant error: Hardtanh
        # clamps at its limits rounded to float32); None: no float32 model
        self.f32_model = f32_model

    def f32_err(self, m):
        if self.f32_model == "exact":
            return None
        if self.f32_model == "smooth":
            return torch.full_like(m, _SMOOTH32 + _FLOOR32)
        if self.f32_model == "leaky":
            return self.slope_err * m + _FLOOR32
        if isinstance(self.f32_model, float):
            return None if self.f32_model == 0.0 else torch.full_like(m, self.f32_model)
        return super().f32_err(m)

    def forward(self, x):
        return self.relaxation.f(x)

    def interval(self, lo, hi):
        if self._plain_relu():  # monotone and exact in floating point
            return lo.clamp(min=0.0), hi.clamp(min=0.0)
        return self.relaxation.image(lo, hi)  # sound and rounded outward by the relaxation

    def _plain_relu(self) -> bool:
        return getattr(self, "neg_slope", None) == 0.0

    def lines(self, l: Tensor, u: Tensor):
        """CROWN's relaxation lines on [l, u]: the relaxation table's; a ReLU's in closed form
        (`lines_with`, about 6 times faster than the table's search over candidate slopes),
        with the table's choice of slopes: below, 1 where l + u > 0, 0 where l + u < 0 and,
        where l + u = 0, the chord (0 on a narrow or stable interval): the candidate line
        highest at the midpoint, the first of equals; above, the chord; each offset padded
        for its rounding."""
        if not self._plain_relu():
            return self.relaxation.lines(l, u)
        s = l + u
        if not bool(torch.isfinite(l.abs() + u.abs()).all()):  # (the table's: huge or infinite)
            return self.relaxation.lines(l, u)
        w = u - l
        flat = w > 0
        chord = torch.where(
            flat,
            (u.clamp(min=0.0) - l.clamp(min=0.0)) / torch.where(flat, w, 1.0),
            torch.where(l >= 0, 1.0, 0.0),
        )
        # (the table takes the derivative at the midpoint for the chord of a narrow interval)
        narrow = w <= 1e-9 * (1.0 + torch.maximum(l.abs(), u.abs()))
        mid = torch.where(narrow | (l >= 0) | (u <= 0), 0.0, chord)
        kl = torch.where(s > 0, 1.0, torch.where(s < 0, 0.0, mid))
        return self.lines_with(l, u, (kl, chord))  # (the chord `lines_with` would compute)

    def lines_with(self, l: Tensor, u: Tensor, slopes):
        """Lines with the given slopes (kl, ku) and exact offsets on [l, u] (alpha-CROWN); ku
        None (a ReLU or leaky ReLU only) takes the chord of [l, u].
        A ReLU or leaky ReLU (`neg_slope` a) has them in closed form: h(v) = f(v) - k v is
        piecewise linear with its kink at 0, of slope a - k left of it and 1 - k right of it.
        For a <= 1 it is convex, so its maximum on [l, u] is at l or u, and its minimum at l
        (k <= a: h rises), at u (k >= 1: h falls) or at 0 clamped into [l, u]; for a > 1 the
        reverse. Each value is padded for its rounding (two products and a difference, under
        4 ulps of |f(v)| + |k v|; the pads carry no gradient). Others use the relaxation
        table."""
        a = getattr(self, "neg_slope", None)
        if a is None:
            return self.relaxation.lines(l, u, slopes)
        kl, ku = slopes
        if ku is None:  # the chord of [l, u] (the slope of a stable neuron where l = u)
            w = u - l
            flat = w > 0
            side = torch.where(l >= 0, 1.0, a)
            f_u = torch.where(u >= 0, u, a * u)
            f_l = torch.where(l >= 0, l, a * l)
            ku = torch.where(flat, (f_u - f_l) / torch.where(flat, w, 1.0), side)

        def h(v, k):
            f = v.clamp(min=0.0) if a == 0 else torch.where(v >= 0, v, a * v)
            kv = k * v
            with torch.no_grad():  # (|f|, not |v|: a leaky slope a may be far above 1)
                pad = (f.abs() + kv.abs()).mul_(8 * _U).add_(1e-300)
            return f - kv, pad

        def inner(k):  # where h = f - k v has the extreme that is not always at an end
            z = torch.clamp(torch.zeros_like(l), l, u)
            if a <= 1:  # the minimum: h rises for k <= a, falls for k >= 1
                return torch.where(k <= a, l, torch.where(k >= 1.0, u, z))
            # the maximum: h rises for k <= 1, falls for k >= a
            return torch.where(k <= 1.0, u, torch.where(k >= a, l, z))

        def ends(k, sign):  # the extreme of h at l and u: sign -1 the minimum, +1 the maximum
            hl, pl = h(l, k)
            hu, pu = h(u, k)
            if sign < 0:
                return torch.minimum(hl - pl, hu - pu)
            return torch.maximum(hl + pl, hu + pu)

        if a <= 1:  # convex: the minimum inside, the maximum at an end
            hv, pv = h(inner(kl), kl)
            return kl, hv - pv, ku, ends(ku, +1)
        hv, pv = h(inner(ku), ku)  # concave: the maximum inside, the minimum at an end
        return kl, ends(kl, -1), ku, hv + pv

    def inexact(self, lo: Tensor, hi: Tensor) -> Tensor:
        """Where the relaxation on [lo, hi] is not the activation itself: a kink strictly
        inside (piecewise linear), or a non-degenerate interval (smooth). Bounds of the other
        neurons cannot change any relaxation line."""
        if self.kinks is None:
            return hi > lo
        out = torch.zeros_like(lo, dtype=torch.bool)
        for k in self.kinks:
            out |= (lo < k) & (hi > k)
        return out


class ClampOp(ActOp):
    """A per-element clamp (the action clip): `clamp`'s relaxation with one (low, high) pair
    per element, its kinks."""

    def __init__(self, m: Clamp, in_shape):
        low = m.low.detach().to(DTYPE).expand(in_shape).reshape(-1)
        high = m.high.detach().to(DTYPE).expand(in_shape).reshape(-1)
        rel = PointSlope(
            "clamp",
            lambda v: torch.minimum(torch.maximum(v, low), high),
            lambda v: ((v > low) & (v < high)).to(v.dtype),
            lambda k, l, u: [low.expand_as(k), high.expand_as(k)],
            low,
            high,
        )
        # (the clip compares and selects: exact in any dtype)
        super().__init__(rel, in_shape, kinks=(low, high), f32_model="exact")


def _limits32(m: nn.Hardtanh) -> float:
    """Hardtanh in float32 clamps at its limits rounded to float32: its result is within the
    larger of their rounding errors of the clamp at the exact limits (0: exact)."""
    return max(abs(_fl32(v) - float(v)) for v in (m.min_val, m.max_val))


def _fl32(v) -> float:
    """v rounded to float32, as torch rounds a Python number it computes with in float32."""
    return float(torch.tensor(float(v), dtype=torch.float32))


def _act(name, kinks=None, f32_model=None):
    return lambda m, shape: ActOp(get_relaxation(name), shape, kinks, f32_model)


def _relu(m, shape):
    op = ActOp(get_relaxation("relu"), shape, (0.0,), "exact")
    op.neg_slope = 0.0
    return op


def _leaky(m, shape):
    op = ActOp(leaky_relu(m.negative_slope), shape, (0.0,), "leaky")
    op.neg_slope = a = float(m.negative_slope)
    # fl32(x fl32(a)) against a x: |x| |a - fl32(a)| and one rounding of |x fl32(a)|
    op.slope_err = (abs(a - _fl32(a)) + _U32 * abs(_fl32(a))) * (1.0 + 1e-9)
    return op


# module type -> factory(module, input shape) -> Op
LAYERS: dict[type, Callable[[nn.Module, tuple[int, ...]], Op]] = {
    nn.Linear: LinearOp,
    nn.Conv2d: ConvOp,
    nn.Flatten: FlattenOp,
    nn.Identity: lambda m, shape: IdentityOp(shape),
    nn.Dropout: lambda m, shape: IdentityOp(shape),  # identity in eval mode
    Affine: AffineOp,
    nn.ReLU: _relu,
    nn.Tanh: _act("tanh", f32_model="smooth"),
    nn.Sigmoid: _act("sigmoid", f32_model="smooth"),
    nn.LeakyReLU: _leaky,
    nn.Hardtanh: lambda m, shape: ActOp(
        clamp(m.min_val, m.max_val), shape, (float(m.min_val), float(m.max_val)), _limits32(m)
    ),
    Clamp: ClampOp,
}


def register_layer(module_type: type, factory: Callable[[nn.Module, tuple[int, ...]], Op]) -> None:
    """Teach CROWN a new module type: `factory(module, input_shape)` returns an `Op`. For
    `reach` (which bounds the float32 forward pass) the Op needs `f32_err(m)` too: a bound on
    its float32 result's error for inputs of magnitude at most m, or None where it is exact."""
    LAYERS[module_type] = factory


def _flatten_modules(module: nn.Module) -> list[nn.Module]:
    if isinstance(module, nn.Sequential):
        return [m for child in module for m in _flatten_modules(child)]
    return [module]


class Network:
    """A torch module as a list of supported layers, in float64.

    Args:
        module: an `nn.Sequential` (nested ones are flattened) or a single supported layer.
        input_shape: the shape of one input (without the batch dimension).
        float32: CROWN then bounds the module's float32 forward pass (the deployed one, see
            the module docstring), not the real-valued network.
    """

    def __init__(self, module: nn.Module, input_shape: tuple[int, ...], float32: bool = False):
        self.input_shape = tuple(input_shape)
        self.float32 = bool(float32)
        self.ops: list[Op] = []
        shape = self.input_shape
        for m in _flatten_modules(module):
            factory = LAYERS.get(type(m))
            if factory is None:
                raise ValueError(
                    f"Unsupported layer for CROWN: {m!r} ({type(m).__name__}); add it with "
                    "certgym.policy.register_layer(module_type, factory)"
                )
            op = factory(m, shape)
            self.ops.append(op)
            shape = op.out_shape
        self.output_shape = shape
        if self.float32:
            # (buffers may be wider: a clip to float64 action bounds computes in float64)
            other = sorted({str(t.dtype) for t in module.parameters()} - {"torch.float32"})
            if other:
                raise ValueError(
                    f"Network(float32=True): the module has {', '.join(other)} parameters, so "
                    "its forward pass is not float32; bound it with float32=False, or convert it "
                    "with module.float()"
                )
            for op in self.ops:  # (refuses, by name, an op without a float32 model)
                op.f32_err(torch.zeros((1,) + op.in_shape, dtype=DTYPE))

    def forward(self, x: Tensor) -> Tensor:
        x = x.to(DTYPE)
        for op in self.ops:
            x = op.forward(x)
        return x

    __call__ = forward
