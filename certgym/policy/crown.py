"""CROWN through policy networks whose input is given as linear bounds (the paper's modified
CROWN, Theorem lirpa; DESIGN §3.4).

Holds `Network` (a plain torch module flattened into supported layers, in float64), the layer
registry (`LAYERS`: module type -> factory of an `Op`, extended with `register_layer`),
`CrownConfig`, `crown` (bounds of C @ f(x) as LinearBounds in the box variables) and `ibp`
(interval propagation, the baseline). `Clamp` (SB3's action clip) and `Affine` (a constant
elementwise `(x + pre_shift) * scale + shift`: image normalisation, `CenteredExtractor`) are
the torch modules `certgym.policy.sb3.extract_actor` builds actors from: Affine is an exact
affine layer for CROWN, Clamp an activation with its own relaxation.

The input is `ObservationBounds` (sparse, from the perception stage) or dense `LinearBounds`.
A sparse input is fused with the first Linear layer (and any Flatten/Affine before it), so
only the columns of its weight that belong to bounded features are touched.

Backward CROWN from an output (or a layer's pre-activations) keeps a matrix Lambda of
coefficients and walks back through the layers: a linear layer maps Lambda to Lambda W and adds
Lambda b to the offset; an activation is replaced by its relaxation lines from the table in
`certgym.bounds.relax`, the lower line where Lambda is positive and the upper one where it is
negative. At the input, Lambda @ x is bounded by substituting the input's *linear* bounds in the
box variables z, again by the sign of Lambda, which leaves an affine function of z: nothing is
concretised before the dynamics. Pre-activation bounds of every activation come from the same
backward pass started at that layer, intersected with interval propagation, so they are never
looser than IBP. Upper bounds are lower bounds of -C.

alpha-CROWN (optional, `CrownConfig(alpha=True)`) then optimises the slopes of every relaxation
line used in the final pass by gradient steps; offsets stay exact for any slope, so every
iterate is sound, and the best bound seen per output is kept, so it is never looser than CROWN.

The verified function is the real-valued network with the deployed (float32) weights converted
to float64; float32 rounding inside the deployed forward pass is not modelled.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from certgym.bounds import DTYPE, LinearBounds, ObservationBounds, concrete
from certgym.bounds.relax import PointSlope, Relaxation, clamp, get_relaxation, leaky_relu


class Clamp(nn.Module):
    """`clamp(x, low, high)` with constant (per-element) limits: SB3's action clip."""

    def __init__(self, low, high):
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).reshape(-1))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).reshape(-1))

    def forward(self, x: Tensor) -> Tensor:
        return torch.minimum(torch.maximum(x, self.low.to(x.dtype)), self.high.to(x.dtype))


class Affine(nn.Module):
    """`(x + pre_shift) * scale + shift` with constant (per-element) tensors: image
    normalisation, or `CenteredExtractor`'s `(x - reference) * scale`, computed in the same
    order so that the float32 module matches SB3's bit for bit."""

    def __init__(self, scale=1.0, shift=0.0, pre_shift=0.0):
        super().__init__()
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))
        self.register_buffer("shift", torch.as_tensor(shift, dtype=torch.float32))
        self.register_buffer("pre_shift", torch.as_tensor(pre_shift, dtype=torch.float32))

    def forward(self, x: Tensor) -> Tensor:
        return (x + self.pre_shift.to(x.dtype)) * self.scale.to(x.dtype) + self.shift.to(x.dtype)


# ---------------------------------------------------------------------------------- layers


class Op:
    """One layer of a `Network`. Affine ops map Lambda backwards; activations have a
    relaxation."""

    affine = True
    relaxation: Relaxation | None = None

    def __init__(self, in_shape: tuple[int, ...]):
        self.in_shape = in_shape
        self.out_shape = in_shape

    def forward(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def back(self, lam: Tensor) -> Tensor:
        """Lambda (B, c, *out_shape) -> Lambda W (B, c, *in_shape)."""
        raise NotImplementedError

    def bias(self, lam: Tensor) -> Tensor:
        """Lambda . b, shape (B, c)."""
        return torch.zeros(lam.shape[:2], dtype=lam.dtype, device=lam.device)

    def interval(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
        c2 = self.forward(c)
        r2 = self.forward_abs(r)
        return c2 - r2, c2 + r2

    def forward_abs(self, r: Tensor) -> Tensor:
        """|W| r (no bias)."""
        raise NotImplementedError


class LinearOp(Op):
    def __init__(self, m: nn.Linear, in_shape):
        super().__init__(in_shape)
        if in_shape != (m.in_features,):
            raise ValueError(f"Linear layer {m} receives an input of shape {in_shape}")
        self.W = m.weight.detach().to(DTYPE)
        self.b = None if m.bias is None else m.bias.detach().to(DTYPE)
        self.out_shape = (m.out_features,)

    def forward(self, x):
        return F.linear(x, self.W, self.b)

    def forward_abs(self, r):
        return F.linear(r, self.W.abs())

    def back(self, lam):
        return lam @ self.W

    def bias(self, lam):
        return super().bias(lam) if self.b is None else lam @ self.b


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


class FlattenOp(Op):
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


class IdentityOp(Op):
    def forward(self, x):
        return x

    def forward_abs(self, r):
        return r

    def back(self, lam):
        return lam


class AffineOp(Op):
    def __init__(self, m: Affine, in_shape):
        super().__init__(in_shape)
        self.s = m.scale.detach().to(DTYPE)
        # (x + p) s + t = x s + (p s + t); the product of two float32 numbers is exact in float64
        self.t = m.pre_shift.detach().to(DTYPE) * self.s + m.shift.detach().to(DTYPE)

    def forward(self, x):
        return x * self.s + self.t

    def forward_abs(self, r):
        return r * self.s.abs()

    def back(self, lam):
        return lam * self.s

    def bias(self, lam):
        return (lam * self.t.expand(self.in_shape)).reshape(lam.shape[:2] + (-1,)).sum(-1)


class ActOp(Op):
    affine = False

    def __init__(self, relaxation: Relaxation, in_shape):
        super().__init__(in_shape)
        self.relaxation = relaxation

    def forward(self, x):
        return self.relaxation.f(x)

    def interval(self, lo, hi):
        return self.relaxation.image(lo, hi)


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
        super().__init__(rel, in_shape)


def _act(name):
    return lambda m, shape: ActOp(get_relaxation(name), shape)


# module type -> factory(module, input shape) -> Op
LAYERS: dict[type, Callable[[nn.Module, tuple[int, ...]], Op]] = {
    nn.Linear: LinearOp,
    nn.Conv2d: ConvOp,
    nn.Flatten: FlattenOp,
    nn.Identity: lambda m, shape: IdentityOp(shape),
    nn.Dropout: lambda m, shape: IdentityOp(shape),  # identity in eval mode
    Affine: AffineOp,
    nn.ReLU: _act("relu"),
    nn.Tanh: _act("tanh"),
    nn.Sigmoid: _act("sigmoid"),
    nn.LeakyReLU: lambda m, shape: ActOp(leaky_relu(m.negative_slope), shape),
    nn.Hardtanh: lambda m, shape: ActOp(clamp(m.min_val, m.max_val), shape),
    Clamp: ClampOp,
}


def register_layer(module_type: type, factory: Callable[[nn.Module, tuple[int, ...]], Op]) -> None:
    """Teach CROWN a new module type: `factory(module, input_shape)` returns an `Op`."""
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
    """

    def __init__(self, module: nn.Module, input_shape: tuple[int, ...]):
        self.input_shape = tuple(input_shape)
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

    def forward(self, x: Tensor) -> Tensor:
        x = x.to(DTYPE)
        for op in self.ops:
            x = op.forward(x)
        return x

    __call__ = forward


# ---------------------------------------------------------------------------------- bounds


@dataclass
class CrownConfig:
    """Options of `crown`.

    alpha: optimise the relaxation slopes of the final pass (alpha-CROWN).
    alpha_steps, alpha_lr: Adam iterations and learning rate of alpha-CROWN.
    chunk: how many neurons' pre-activation bounds one backward pass computes (memory).
    """

    alpha: bool = False
    alpha_steps: int = 30
    alpha_lr: float = 0.1
    chunk: int = 512


class _Input:
    """The network input as linear bounds in z, either sparse (ObservationBounds) or dense
    (LinearBounds over the flattened input). Sparse inputs are fused with a leading Linear
    layer: only the bounded features' columns of its weight are ever touched."""

    def __init__(self, x, net: Network):
        self.net = net
        if isinstance(x, ObservationBounds):
            self.sparse = x
            self.box = x.bounds.box
            if x.features != math.prod(net.input_shape):
                raise ValueError(
                    f"crown: the observation has {x.features} features but the network expects "
                    f"an input of shape {net.input_shape}"
                )
        elif isinstance(x, LinearBounds):
            self.sparse = None
            self.box = x.box
            if math.prod(x.shape[1:]) != math.prod(net.input_shape):
                raise ValueError(
                    f"crown: input bounds of shape {tuple(x.shape[1:])} for a network input of "
                    f"shape {net.input_shape}"
                )
            self._stack(x.reshape(x.shape[0], -1))
        else:
            raise TypeError(
                f"crown: input must be ObservationBounds or LinearBounds, got {type(x).__name__}"
            )
        self.fused = 0  # number of leading ops fused into the input
        if self.sparse is not None:
            k = 0
            while k < len(net.ops) and isinstance(net.ops[k], (FlattenOp, IdentityOp, AffineOp)):
                k += 1
            if k < len(net.ops) and isinstance(net.ops[k], LinearOp):
                self._fuse(net.ops[:k], net.ops[k])
                self.fused = k + 1
            else:
                self._stack(x.dense())

    def _fuse(self, pre: list[Op], op: LinearOp):
        """Fold leading flatten/identity/elementwise-affine ops into the first Linear, then keep
        only the bounded features' columns: W (s x + t) + b = (W diag s) x + (W t + b)."""
        x = self.sparse
        B, F_ = x.base.shape
        s = torch.ones(F_, dtype=DTYPE, device=x.base.device)
        t = torch.zeros(F_, dtype=DTYPE, device=x.base.device)
        for p in pre:
            if isinstance(p, AffineOp):
                ps = p.s.expand(p.in_shape).reshape(-1)
                pt = p.t.expand(p.in_shape).reshape(-1)
                s, t = s * ps, t * ps + pt
        W = op.W * s
        b = op.W @ t + (op.b if op.b is not None else 0.0)
        ok = x.index < F_
        safe = torch.where(ok, x.index, 0)
        Wa = W.t()[safe]  # (B, K, h)
        self.Wa = torch.where(ok[..., None], Wa, 0.0).transpose(1, 2)  # (B, h, K)
        # the bounded features' values come from their bounds, not from `base`; padding
        # (index F) zeroes a sink column, never a real feature
        base = torch.cat([x.base, torch.zeros_like(x.base[:, :1])], 1)
        base.scatter_(1, x.index, 0.0)
        self.wb = base[:, :F_] @ W.t() + b  # (B, h)
        self.xb = x.bounds  # LinearBounds (B, K)
        self._stack(self.xb)

    def _stack(self, xb: LinearBounds) -> None:
        """[A | b] of each side, (B, K, d + 1), so one product gives a bound's A and b, and
        the interval (the input of op 0 when nothing is fused)."""
        self.low = torch.cat([xb.lA, xb.lb[..., None]], -1)
        self.up = torch.cat([xb.uA, xb.ub[..., None]], -1)
        self.interval = (xb.lo, xb.hi)

    def substitute(self, lam: Tensor) -> tuple[Tensor, Tensor]:
        """Lower bound of lam . x as (A (B, c, d), b (B, c)); lam is at the input of op
        `self.fused` ((B, c, h) for a fused input, (B, c, *input_shape) otherwise)."""
        if self.fused:
            lam_k = lam @ self.Wa  # (B, c, K)
            off = (lam * self.wb[:, None]).sum(-1)
        else:
            lam_k = lam.reshape(lam.shape[:2] + (-1,))
            off = 0.0
        Ab = lam_k.clamp(min=0) @ self.low + lam_k.clamp(max=0) @ self.up  # (B, c, d + 1)
        return Ab[..., :-1], Ab[..., -1] + off

    def intervals(self) -> tuple[Tensor, Tensor]:
        """Concrete bounds of the input of op `self.fused`."""
        if self.fused:
            c = 0.5 * (self.xb.lo + self.xb.hi)
            r = 0.5 * (self.xb.hi - self.xb.lo)
            mid = (self.Wa @ c[..., None])[..., 0] + self.wb
            rad = (self.Wa.abs() @ r[..., None])[..., 0]
            return mid - rad, mid + rad
        lo, hi = self.interval
        shape = (lo.shape[0],) + self.net.input_shape
        return lo.reshape(shape), hi.reshape(shape)


def _concrete_lower(A: Tensor, b: Tensor, box) -> Tensor:
    return concrete(A, b, box)[0]


class _Pass:
    """State shared by the backward passes of one `crown` call."""

    def __init__(self, net: Network, inp: _Input):
        self.net, self.inp = net, inp
        self.pre: dict[int, tuple[Tensor, Tensor]] = {}  # op index -> bounds of its input
        self.lines: dict[int, tuple[Tensor, Tensor, Tensor, Tensor]] = {}

    def lines_of(self, j: int):
        if j not in self.lines:
            l, u = self.pre[j]
            self.lines[j] = self.net.ops[j].relaxation.lines(l, u)
        return self.lines[j]

    def backward(self, k: int, C: Tensor, slopes: dict | None = None) -> tuple[Tensor, Tensor]:
        """Lower bound of C . (output of op k) as an affine function of z. C is
        (B, c, *out_shape of op k). `slopes` {j: (kl, ku)} overrides relaxation slopes."""
        lam = C
        off = torch.zeros(C.shape[:2], dtype=DTYPE, device=C.device)
        for j in range(k, self.inp.fused - 1, -1):
            op = self.net.ops[j]
            if op.affine:
                off = off + op.bias(lam)
                lam = op.back(lam)
                continue
            flat = lam.reshape(lam.shape[:2] + (-1,))
            if slopes is not None and j in slopes:
                l, u = self.pre[j]
                kl, bl, ku, bu = op.relaxation.lines(l[:, None], u[:, None], slopes[j])
            else:
                kl, bl, ku, bu = (t[:, None] for t in self.lines_of(j))
            lp, ln = flat.clamp(min=0), flat.clamp(max=0)
            off = off + (lp * bl).sum(-1) + (ln * bu).sum(-1)
            lam = (lp * kl + ln * ku).reshape(lam.shape)
        A, b = self.inp.substitute(lam)
        return A, b + off


def ibp(net: Network, x) -> list[tuple[Tensor, Tensor]]:
    """Interval bounds of every op's output (index i: output of op i), from an input's
    concrete bounds."""
    inp = x if isinstance(x, _Input) else _Input(x, net)
    lo, hi = inp.intervals()
    out: list = [None] * len(net.ops)  # ops fused into the input have no own bounds...
    if inp.fused:
        out[inp.fused - 1] = (lo, hi)  # ...except the fused Linear's output
    for i in range(inp.fused, len(net.ops)):
        lo, hi = net.ops[i].interval(lo, hi)
        out[i] = (lo, hi)
    return out


def _crown_layer(p: _Pass, k: int, chunk: int) -> tuple[Tensor, Tensor]:
    """Concrete CROWN bounds of every neuron of op k's output, (B, *shape) each, computed
    `chunk` neurons (times two: lower and upper) per backward pass."""
    box = p.inp.box
    B = box.batch
    shape = p.net.ops[k].out_shape
    n = math.prod(shape)
    los, his = [], []
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        eye = torch.zeros(e - s, n, dtype=DTYPE, device=box.device)
        eye[torch.arange(e - s), torch.arange(s, e)] = 1.0
        rows = torch.cat([eye, -eye]).reshape((2 * (e - s),) + shape)
        A, b = p.backward(k, rows.expand((B,) + rows.shape))
        low = _concrete_lower(A, b, box)
        los.append(low[:, : e - s])
        his.append(-low[:, e - s :])
    return torch.cat(los, 1).reshape((B,) + shape), torch.cat(his, 1).reshape((B,) + shape)


def crown(
    net: Network, x, C: Tensor | None = None, config: CrownConfig | None = None
) -> LinearBounds:
    """Bounds of `C @ net(x)` as LinearBounds (B, c) in the box variables.

    Args:
        net: the `Network`.
        x: the input, as `ObservationBounds` (sparse, from the perception stage) or
            `LinearBounds` of shape (B, *input_shape) or (B, prod(input_shape)).
        C: specification matrix (c, n_out) or (B, c, n_out); the identity by default. Rows
            such as e_i - e_j give bounds on logit differences directly.
        config: `CrownConfig` (alpha-CROWN and memory options).
    """
    config = config or CrownConfig()
    inp = _Input(x, net)
    box = inp.box
    B = box.batch
    n_out = math.prod(net.output_shape)
    if C is None:
        C = torch.eye(n_out, dtype=DTYPE, device=box.device)
    C = torch.as_tensor(C, dtype=DTYPE, device=box.device)
    if C.ndim == 2:
        C = C.expand(B, -1, -1)
    if C.shape[0] != B or C.shape[-1] != n_out:
        raise ValueError(f"crown: C of shape {tuple(C.shape)} for {n_out} outputs and batch {B}")
    p = _Pass(net, inp)
    # Front to back: interval propagation, where each activation's input bounds are first
    # tightened by a CROWN pass started at that layer (so they are never looser than IBP).
    cur = inp.intervals()  # the input of op `fused`
    for j in range(inp.fused, len(net.ops)):
        op = net.ops[j]
        if not op.affine:
            if j > 0:
                lo, hi = _crown_layer(p, j - 1, config.chunk)
                cur = (torch.maximum(cur[0], lo), torch.minimum(cur[1], hi))
            p.pre[j] = (cur[0].reshape(B, -1), cur[1].reshape(B, -1))
        cur = op.interval(*cur)
    # the final pass on [C; -C]
    c = C.shape[1]
    rows = torch.cat([C, -C], 1).reshape((B, 2 * c) + net.output_shape)
    last = len(net.ops) - 1
    A, b = p.backward(last, rows)
    if config.alpha:
        A, b = _alpha(p, last, rows, A, b, config)
    olo, ohi = cur[0].reshape(B, -1), cur[1].reshape(B, -1)
    Cp, Cn = C.clamp(min=0), C.clamp(max=0)
    ilo = (Cp @ olo[..., None] + Cn @ ohi[..., None])[..., 0]
    ihi = (Cp @ ohi[..., None] + Cn @ olo[..., None])[..., 0]
    return LinearBounds(A[:, :c], b[:, :c], -A[:, c:], -b[:, c:], box, ilo, ihi)


def _alpha(p: _Pass, last: int, rows: Tensor, A0: Tensor, b0: Tensor, config: CrownConfig):
    """alpha-CROWN: Adam on every activation's line slopes (one pair per output row and
    neuron) in the final pass, keeping per row the best sound bound seen."""
    box = p.inp.box
    acts = [j for j, op in enumerate(p.net.ops) if not op.affine and j >= p.inp.fused]
    if not acts:
        return A0, b0
    R = rows.shape[1]
    params, ranges = {}, {}
    for j in acts:
        kl, _, ku, _ = p.lines_of(j)
        l, u = p.pre[j]
        rel = p.net.ops[j].relaxation
        d = [kl, ku]
        if hasattr(rel, "df"):
            d += [rel.df(l), rel.df(u), rel.df(0.5 * (l + u))]
        lo_k = torch.stack(d).amin(0)[:, None].expand(-1, R, -1)
        hi_k = torch.stack(d).amax(0)[:, None].expand(-1, R, -1)
        ranges[j] = (lo_k, hi_k)
        params[j] = (
            kl[:, None].expand(-1, R, -1).clone().requires_grad_(True),
            ku[:, None].expand(-1, R, -1).clone().requires_grad_(True),
        )
    opt = torch.optim.Adam([t for pair in params.values() for t in pair], lr=config.alpha_lr)
    best_A, best_b = A0.clone(), b0.clone()
    best_v = _concrete_lower(A0, b0, box)
    for _ in range(config.alpha_steps):
        opt.zero_grad()
        A, b = p.backward(last, rows, slopes={j: params[j] for j in acts})
        v = _concrete_lower(A, b, box)
        if torch.isfinite(v).all():
            better = v > best_v
            best_A = torch.where(better[..., None], A.detach(), best_A)
            best_b = torch.where(better, b.detach(), best_b)
            best_v = torch.maximum(best_v, v.detach())
            (-v.sum()).backward()
            opt.step()
        with torch.no_grad():
            for j in acts:
                lo_k, hi_k = ranges[j]
                for t in params[j]:
                    t.copy_(torch.minimum(torch.maximum(t, lo_k), hi_k))
    return best_A, best_b
