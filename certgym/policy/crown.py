"""CROWN through policy networks whose input is given as linear bounds (the paper's modified
CROWN, Theorem lirpa; DESIGN §3.4).

Holds `CrownConfig`, `crown` (bounds of C @ f(x) as LinearBounds in the box variables) and
`ibp` (interval propagation, the baseline); the layers are in `certgym.policy.layers` and
alpha-CROWN in `certgym.policy.alpha`.

The input is `ObservationBounds` (sparse, from the perception stage) or dense `LinearBounds`.
A sparse input is fused with the first Linear layer (and any Flatten/Affine before it), so
only the columns of its weight that belong to bounded features are touched. With `outer`, the
input's own box variables v are themselves bounded linearly in other variables z (a symbolic
reach cell: the state, linear in the cell's initial states): every backward pass then
substitutes those bounds at the very end, by the signs of the summed coefficients, and the
result is linear in z.

Backward CROWN from an output (or a layer's pre-activations) keeps a matrix Lambda of
coefficients and walks back through the layers: a linear layer maps Lambda to Lambda W and adds
Lambda b to the offset; an activation is replaced by its relaxation lines from the table in
`certgym.bounds.relax`, the lower line where Lambda is positive and the upper one where it is
negative. At the input, Lambda @ x is bounded by substituting the input's *linear* bounds in the
box variables z, again by the sign of Lambda, which leaves an affine function of z: nothing is
concretised before the dynamics. Pre-activation bounds of every activation come from the same
backward pass started at that layer, intersected with interval propagation, so they are never
looser than IBP. Upper bounds are lower bounds of -C.

The specification C is folded into the network's trailing affine layers before any interval
is taken: the interval part of the result is that of `(C W) h + C b` over the last hidden
layer's interval h, never looser than C applied to the logits' interval.

Rounding. Every backward pass carries, beside Lambda and the offset, a bound on what float64
rounding can have lost: a product `Lambda W` with n-term dot products is within gamma_n
|Lambda| |W| of the exact one (Higham, Lemma 3.1, for any summation order), and its effect on
the bound is at most gamma_n |Lambda| (|W| m), where m bounds the layer input's magnitude (from
the intervals computed front to back); likewise for the offsets, the relaxation lines, the
input substitution and the outer composition. That bound is subtracted from the offset, so the
returned affine functions bound the exact real-valued network. The float32 arithmetic of the
deployed forward pass is not modelled (the reach loop's `float32_margin` covers it).

The verified function is the real-valued network with the deployed (float32) weights converted
to float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from certgym.bounds import DTYPE, LinearBounds, ObservationBounds, concrete
from certgym.policy.layers import (
    AffineOp,
    FlattenOp,
    IdentityOp,
    LinearOp,
    Network,
    gamma,
)

_U = 2.0**-53
_INF = math.inf


@dataclass
class CrownConfig:
    """Options of `crown`.

    alpha: "off" (CROWN), "final" (alpha-CROWN: the relaxation slopes of the final pass
        optimised by gradient steps) or "full" (the slopes behind every layer's pre-activation
        bounds optimised too, as auto_LiRPA's optimised CROWN does); True means "final".
    alpha_steps, alpha_lr: at most this many Adam iterations, and their learning rate.
    patience: alpha-CROWN stops once the bound has not improved by a relative 1e-4 for this
        many iterations.
    chunk: how many neurons' pre-activation bounds one backward pass computes (memory).
    fold: fold the specification C into the trailing affine layers for the interval part.
    intermediate: where the backward passes for pre-activation bounds end: "input" (at the
        network input, by the signs per input feature: tightest) or "first" (at the first
        layer's own linear bounds, by the signs per neuron: much cheaper for wide sparse
        inputs, a little looser). The final pass always ends at the input.
    """

    alpha: bool | str = False
    alpha_steps: int = 30
    alpha_lr: float = 0.1
    patience: int = 5
    chunk: int = 512
    fold: bool = True
    intermediate: str = "input"

    def __post_init__(self):
        if self.alpha is True or self.alpha is False:
            self.alpha = "final" if self.alpha else "off"
        if self.alpha not in ("off", "final", "full"):
            raise ValueError(
                f"CrownConfig: alpha must be 'off', 'final' or 'full', got {self.alpha!r}"
            )
        if self.intermediate not in ("input", "first"):
            raise ValueError(
                f"CrownConfig: intermediate must be 'input' or 'first', got {self.intermediate!r}"
            )


def _enclose(lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Centre and radius whose interval contains [lo, hi] in exact arithmetic."""
    c = 0.5 * lo + 0.5 * hi
    r = torch.nextafter(torch.maximum(c - lo, hi - c), torch.tensor(_INF, dtype=lo.dtype))
    return c, r


def _mag(lo: Tensor, hi: Tensor) -> Tensor:
    return torch.maximum(lo.abs(), hi.abs())


# features narrower than this enter the fused input's substitution by their interval (the
# float32 pads of a pixel no sprite edge crosses leave it 4.8e-7 wide at two entities)
_FLAT = 1e-6


def _absdot(lam: Tensor, v: Tensor) -> Tensor:
    """sum over the trailing dims of |lam| * v for lam (B, c, *S) and v (B, *S): (B, c)."""
    B, c = lam.shape[:2]
    return torch.bmm(lam.abs().reshape(B, c, -1), v.reshape(B, -1, 1))[..., 0]


class _Input:
    """The network input as linear bounds in z, either sparse (ObservationBounds) or dense
    (LinearBounds over the flattened input), optionally composed with `outer`. Sparse inputs
    are fused with a leading Linear layer: only the bounded features' columns of its weight are
    ever touched."""

    def __init__(self, x, net: Network, outer: LinearBounds | None = None):
        self.net = net
        if isinstance(x, ObservationBounds):
            self.sparse = x
            inner = x.bounds.box
            if x.features != math.prod(net.input_shape):
                raise ValueError(
                    f"crown: the observation has {x.features} features but the network expects "
                    f"an input of shape {net.input_shape}"
                )
        elif isinstance(x, LinearBounds):
            self.sparse = None
            inner = x.box
            if math.prod(x.shape[1:]) != math.prod(net.input_shape):
                raise ValueError(
                    f"crown: input bounds of shape {tuple(x.shape[1:])} for a network input of "
                    f"shape {net.input_shape}"
                )
        else:
            raise TypeError(
                f"crown: input must be ObservationBounds or LinearBounds, got {type(x).__name__}"
            )
        self.inner = inner
        self.outer = outer
        if outer is not None:
            if not isinstance(outer, LinearBounds) or tuple(outer.shape) != (
                inner.batch,
                inner.dim,
            ):
                got = tuple(outer.shape) if isinstance(outer, LinearBounds) else type(outer)
                raise ValueError(
                    f"crown: outer must be LinearBounds of shape ({inner.batch}, {inner.dim}) "
                    f"(one per input box variable), got {got}"
                )
            mz = _mag(outer.box.lo, outer.box.hi)  # (B, d_z)
            vz = torch.bmm(outer.lA.abs() + outer.uA.abs(), mz[..., None])[..., 0]
            self.vout = vz + outer.lb.abs() + outer.ub.abs()  # (B, d_v)
            self.box = outer.box
        else:
            self.box = inner
        self._mz = torch.cat(
            [
                _mag(inner.lo, inner.hi),
                torch.ones(inner.batch, 1, dtype=DTYPE, device=inner.device),
            ],
            1,
        )  # magnitudes of [v, 1]
        if self.sparse is None:
            self._stack(x.reshape(x.shape[0], -1))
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

    def _fuse(self, pre: list, op: LinearOp):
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
        base = base[:, :F_]
        self.wb = base @ W.t() + b  # (B, h)
        # what rounding can have moved the fused constants by: W s and t (a few roundings per
        # entry), then F-term dot products
        Wabs = op.W.abs() * s.abs()
        self.wb_err = gamma(F_ + 2 * len(pre) + 4) * (
            base.abs() @ Wabs.t() + op.W.abs() @ t.abs() + (0.0 if op.b is None else op.b.abs())
        )
        self.xb = x.bounds  # LinearBounds (B, K)
        # Features narrower than _FLAT (pixels a cell's sprite never moves across: their
        # value up to the float32 pads, three quarters of a CartPole cell's) enter by their
        # interval; see `substitute`
        flat = (self.xb.hi - self.xb.lo) <= _FLAT
        self._stack(self.xb, flat)
        mx = _mag(self.xb.lo, self.xb.hi)  # (B, K)
        self.h = op.W.shape[0]
        Wabs = self.Wa.abs()
        va = (Wabs @ mx[..., None])[..., 0]  # (B, h): |Wa| |x|
        # per unit of |lam| at the fused layer's output, all that `substitute` can lose: the
        # product lam Wa and its offset (|lam_k| <= |lam| |Wa|), the input's [A | b]
        # substitution, and the fused constants
        self.lam_err = (
            gamma(self.h + 2) * (va + self.wb.abs())
            + self.wb_err
            + gamma(self.K + 3) * (Wabs @ self.vin[..., None])[..., 0]
        )
        # lam Wa mid in one small product: (lam Wa) mid = lam (Wa mid); the reassociation
        # changes the rounding only, covered by gamma_(h + K + 3) of the same magnitudes
        self.Wmid = self.Wa @ self.mid  # (B, h, d + 1)
        self.lam_err = (
            self.lam_err + gamma(self.h + self.K + 3) * (Wabs @ self.vin[..., None])[..., 0]
        )
        # lam_k = lam Wa, the one product per pass that is as wide as the input, is taken on
        # each cell's other features only (`Wv`, `radv`: as many columns as the cell with most
        # has; the rest of that cell's columns are flat ones, exact there too). A flat
        # feature's rad is (0, r_k), and sum_k |lam_k| r_k <= |lam| (|Wa| r) over the flat
        # ones left out (`flat_rad`, (B, h)): at most some 1e-4 looser, on bounds about 1 wide
        order = torch.argsort(flat.to(torch.int8), dim=1, stable=True)
        nv = int((~flat).sum(1).max()) if self.K else 0
        sel = order[:, :nv]
        if nv == self.K:  # (no flat feature left out: the columns as they are)
            self.Wv, self.radv = self.Wa, self.rad
        else:
            self.Wv = self.Wa.gather(2, sel[:, None].expand(-1, self.h, -1))  # (B, h, nv)
            self.radv = self.rad.gather(1, sel[..., None].expand(-1, -1, self.rad.shape[-1]))
        rest = torch.ones_like(flat).scatter_(1, sel, False)
        self.flat_rad = (Wabs @ torch.where(rest, self.rad[..., -1], 0.0)[..., None])[..., 0]

    def _stack(self, xb: LinearBounds, flat: Tensor | None = None) -> None:
        """[A | b] of each side, (B, K, d + 1), so one product gives a bound's A and b, and
        the interval (the input of op 0 when nothing is fused). Features where `flat` (B, K)
        holds get their interval instead, [0 | lo] and [0 | hi] (sound: lo <= x <= hi)."""
        self.low = torch.cat([xb.lA, xb.lb[..., None]], -1)
        self.up = torch.cat([xb.uA, xb.ub[..., None]], -1)
        if flat is not None:
            f = flat[..., None]
            zero = torch.zeros_like(xb.lA)
            self.low = torch.where(f, torch.cat([zero, xb.lo[..., None]], -1), self.low)
            self.up = torch.where(f, torch.cat([zero, xb.hi[..., None]], -1), self.up)
        self.interval = (xb.lo, xb.hi)
        self.K = self.low.shape[1]
        self.mid = 0.5 * self.low + 0.5 * self.up
        self.rad = 0.5 * self.up - 0.5 * self.low
        # |[A | b]| @ [|v|, 1] per feature (both sides), for the substitution's rounding bound
        self.vin = torch.bmm(self.low.abs() + self.up.abs(), self._mz[..., None])[..., 0]

    def _first(self):
        """The fused first layer's output as linear bounds in the box variables ("forward
        mode"): [A | b] of its lower and upper bounds, (B, h, d + 1) each, and their rounding
        bound (B, h). Computed once per call."""
        if getattr(self, "_first_cache", None) is None:
            Wp, Wn = self.Wa.clamp(min=0), self.Wa.clamp(max=0)
            lo = Wp @ self.low + Wn @ self.up
            hi = Wp @ self.up + Wn @ self.low
            lo[..., -1] += self.wb
            hi[..., -1] += self.wb
            err = gamma(self.K + 2) * (self.Wa.abs() @ self.vin[..., None])[..., 0]
            err = err + self.wb_err + 2 * _U * self.wb.abs()
            vh = torch.bmm(lo.abs() + hi.abs(), self._mz[..., None])[..., 0]
            self._first_cache = (lo, hi, err, vh)
        return self._first_cache

    def substitute(self, lam: Tensor, shallow=False, folded=False) -> tuple[Tensor, Tensor, Tensor]:
        """Lower bound of lam . x as (A (B, c, d), b (B, c), err (B, c)), valid as
        A z + b - err; lam is at the input of op `self.fused` ((B, c, h) for a fused input,
        (B, c, *input_shape) otherwise). `shallow` substitutes the first layer's own linear
        bounds (by the signs of lam per neuron, not per input feature): looser, and far cheaper
        for wide inputs. `folded`: the rounding terms proportional to |lam| (`lam_err`) are
        already counted by the caller."""
        if self.fused and shallow:
            lo, hi, e1, vh = self._first()
            Ab = lam.clamp(min=0) @ lo + lam.clamp(max=0) @ hi
            err = gamma(self.h + 2) * _absdot(lam, vh) + _absdot(lam, e1)  # (not lam_err)
            A, b = Ab[..., :-1], Ab[..., -1]
            off = torch.zeros_like(b)
            return self._outer_compose(A, b, err, off)
        # lam+ low + lam- up = lam mid - |lam| rad, mid and rad the half sum and half
        # difference of the two sides' [A | b] (their rounding is within the `vin` term)
        if self.fused:
            lam_k = lam @ self.Wv  # (B, c, nv): the features that are not flat, and a few
            off = (lam @ self.wb[..., None])[..., 0]
            err = torch.zeros_like(off) if folded else _absdot(lam, self.lam_err)
            Ab = lam @ self.Wmid - lam_k.abs() @ self.radv  # (B, c, d + 1)
            # the flat features left out: sum_k |lam_k| r_k <= |lam| flat_rad, whose own
            # rounding (h + K terms) goes to err. The subtraction's, U |Ab_b - t| <= U |Ab_b|
            # + U t: the first part as for the addition of `off` below (within the slack of
            # lam_err, which bounds |Ab_b|), the second within gamma(h + K + 4) t
            t = _absdot(lam, self.flat_rad)
            Ab[..., -1] -= t
            err = err + gamma(self.h + self.K + 4) * t
        else:
            lam_k = lam.reshape(lam.shape[:2] + (-1,))
            off = torch.zeros(lam.shape[:2], dtype=DTYPE, device=lam.device)
            err = gamma(self.K + 3) * _absdot(lam_k, self.vin)
            Ab = lam_k @ self.mid - lam_k.abs() @ self.rad
        A, b = Ab[..., :-1], Ab[..., -1] + off
        return self._outer_compose(A, b, err, off)

    def _outer_compose(self, A, b, err, off):
        if self.outer is not None:
            o = self.outer
            Ap, An = A.clamp(min=0), A.clamp(max=0)
            b = b + (Ap @ o.lb[..., None] + An @ o.ub[..., None])[..., 0]
            A = Ap @ o.lA + An @ o.uA
            err = err + gamma(o.shape[1] + 2) * _absdot(Ap - An, self.vout)
        err = err + 4 * _U * (b.abs() + off.abs())
        return A, b, err

    def intervals(self) -> tuple[Tensor, Tensor]:
        """Concrete bounds of the input of op `self.fused`, rounded outward."""
        if self.fused:
            c, r = _enclose(self.xb.lo, self.xb.hi)
            mid = (self.Wa @ c[..., None])[..., 0] + self.wb
            rad = (self.Wa.abs() @ r[..., None])[..., 0]
            pad = (
                gamma(self.K + 3)
                * ((self.Wa.abs() @ (c.abs() + r)[..., None])[..., 0] + self.wb.abs())
                + self.wb_err
                + 1e-300
            )
            return mid - rad - pad, mid + rad + pad
        lo, hi = self.interval
        shape = (lo.shape[0],) + self.net.input_shape
        return lo.reshape(shape), hi.reshape(shape)


def _concrete_lower(A: Tensor, b: Tensor, box) -> Tensor:
    return concrete(A, b, box)[0]


class _Pass:
    """State shared by the backward passes of one `crown` call: the pre-activation bounds, the
    relaxation lines, and per op the magnitude bounds its rounding terms need."""

    def __init__(self, net: Network, inp: _Input):
        self.net, self.inp = net, inp
        self.pre: dict[int, tuple[Tensor, Tensor]] = {}  # op index -> bounds of its input
        self.lines: dict[int, tuple[Tensor, Tensor, Tensor, Tensor]] = {}
        self.ivs: dict[int, tuple[Tensor, Tensor]] = {}  # op index -> interval of its input
        self.vabs: dict[int, Tensor] = {}  # affine op -> |W| m + |b|, (B, *out_shape)
        self.mag: dict[int, Tensor] = {}  # activation -> |input| bound, (B, n)
        self.pre_err: dict[int, Tensor] = {}  # activation -> rounding of the op before, (B, n)
        self.out: tuple[Tensor, Tensor] | None = None  # interval of the network's output

    def record(self, j: int, lo: Tensor, hi: Tensor) -> None:
        """The interval of op j's input, and the magnitude terms derived from it."""
        op = self.net.ops[j]
        self.ivs[j] = (lo, hi)
        m = _mag(lo, hi)
        if not op.affine:
            self.mag[j] = m.reshape(m.shape[0], -1)
            # the rounding of the op just before (per unit of |Lambda| at its output), folded
            # into this activation's lines in every pass that crosses it
            B = m.shape[0]
            if j == self.inp.fused and self.inp.fused:
                self.pre_err[j] = self.inp.lam_err
            elif j - 1 in self.vabs:
                prev = self.net.ops[j - 1]
                self.pre_err[j] = gamma(prev.terms) * self.vabs[j - 1].reshape(B, -1)
        elif not op.exact:
            self.vabs[j] = op.forward_abs(m) + op.bias_abs()

    def lines_of(self, j: int):
        if j not in self.lines:
            l, u = self.pre[j]
            self.lines[j] = self.net.ops[j].relaxation.lines(l, u)
        return self.lines[j]

    def back(self, k: int, C: Tensor, stop: int, slopes=None, pre=None):
        """Walk C (B, c, *out_shape of op k) back to the input of op `stop`: returns (Lambda,
        offset, rounding bound, whether the rounding of the op before `stop` is included).
        `slopes` {j: (kl, ku)} overrides relaxation slopes, fitted on `pre` {j: (l, u)} when
        given (alpha-CROWN).

        An activation's Lambda is `lp kl + ln ku` with lp >= 0 >= ln of disjoint supports, so
        |Lambda| = lp |kl| - ln |ku| exactly; every rounding term proportional to |Lambda|
        (the product's own, and that of the affine op before, `pre_err`) therefore folds into
        two vectors applied to lp and ln, with no pass over |Lambda|."""
        lam = C
        off = torch.zeros(C.shape[:2], dtype=DTYPE, device=C.device)
        err = torch.zeros_like(off)
        folded = False  # the rounding of the next op down is already in err
        for j in range(k, stop - 1, -1):
            op = self.net.ops[j]
            if op.affine:
                if op.exact:
                    lam = op.back(lam)
                    continue
                t = op.bias(lam)
                if not folded:
                    err = err + gamma(op.terms) * _absdot(lam, self.vabs[j])
                off = off + t
                err = err + 2 * _U * off.abs()
                lam = op.back(lam)
                folded = False
                continue
            flat = lam.reshape(lam.shape[:2] + (-1,))
            if slopes is not None and j in slopes:
                l, u = (pre or self.pre)[j]
                kl, bl, ku, bu = op.lines_with(l[:, None], u[:, None], slopes[j])
            elif pre is not None and j in pre:
                l, u = pre[j]
                kl, bl, ku, bu = (t[:, None] for t in op.relaxation.lines(l, u))
            else:
                kl, bl, ku, bu = (t[:, None] for t in self.lines_of(j))
            lp, ln = flat.clamp(min=0), flat.clamp(max=0)
            new = lp * kl + ln * ku
            n = flat.shape[-1]
            g, mag = gamma(n + 2), self.mag[j][:, None]
            vl = g * bl.abs() + _U * kl.abs() * mag
            vu = g * bu.abs() + _U * ku.abs() * mag
            pe = self.pre_err.get(j)
            if pe is not None:
                vl = vl + kl.abs() * pe[:, None]
                vu = vu + ku.abs() * pe[:, None]
            off = off + (lp * bl).sum(-1) + (ln * bu).sum(-1)
            err = err + (lp * vl).sum(-1) - (ln * vu).sum(-1) + 2 * _U * off.abs()
            folded = pe is not None
            lam = new.reshape(lam.shape)
        return lam, off, err, folded

    def backward(self, k: int, C: Tensor, slopes: dict | None = None, pre=None, shallow=False):
        """Lower bound of C . (output of op k) as an affine function (A, b) of z, with every
        rounding loss already taken off b."""
        lam, off, err, folded = self.back(k, C, self.inp.fused, slopes, pre)
        A, b, e = self.inp.substitute(lam, shallow, folded)
        b = b + off
        total = (err + e) * (1.0 + 8 * _U) + 4 * _U * b.abs() + 1e-300
        return A, b - total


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


def _crown_layer(p: _Pass, k: int, chunk: int, shallow=False, need=None):
    """Concrete CROWN bounds of op k's output neurons, (B, *shape) each, computed `chunk`
    neurons (times two: lower and upper) per backward pass. With `need` (B, n), only those
    neurons of each cell are bounded (their rows gathered per cell, as many per cell as the
    neediest cell has); the others get (-inf, inf), which the caller's interval intersection
    leaves to IBP, so that a cell's bounds are the same in any batch."""
    box = p.inp.box
    B = box.batch
    shape = p.net.ops[k].out_shape if k >= 0 else p.net.input_shape
    n = math.prod(shape)
    if need is not None:
        count = need.sum(1)
        R = int(count.max()) if B else 0
        lo = torch.full((B, n), -_INF, dtype=DTYPE, device=box.device)
        hi = torch.full((B, n), _INF, dtype=DTYPE, device=box.device)
        if R == 0:
            return lo.reshape((B,) + shape), hi.reshape((B,) + shape)
        # each cell's needed neurons first; the rest of its R rows are other (distinct)
        # neurons, computed and dropped
        order = torch.argsort((~need).to(torch.int8), dim=1, stable=True)[:, :R]
        for s in range(0, R, chunk):
            e = min(R, s + chunk)
            idx = order[:, s:e]  # (B, m)
            rows = torch.zeros(B, e - s, n, dtype=DTYPE, device=box.device)
            rows.scatter_(2, idx[..., None], 1.0)
            rows = torch.cat([rows, -rows], 1).reshape((B, 2 * (e - s)) + shape)
            A, b = p.backward(k, rows, shallow=shallow)
            low = _concrete_lower(A, b, box)
            # only the cell's own needed neurons: the others' rows (padding up to the
            # neediest cell's count) would tighten a cell by what its batch-mates need, and
            # make its bounds depend on the batch it was cut into
            mine = torch.gather(need, 1, idx)
            lo.scatter_(1, idx, torch.where(mine, low[:, : e - s], -_INF))
            hi.scatter_(1, idx, torch.where(mine, -low[:, e - s :], _INF))
        return lo.reshape((B,) + shape), hi.reshape((B,) + shape)
    los, his = [], []
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        eye = torch.zeros(e - s, n, dtype=DTYPE, device=box.device)
        eye[torch.arange(e - s), torch.arange(s, e)] = 1.0
        rows = torch.cat([eye, -eye]).reshape((2 * (e - s),) + shape)
        A, b = p.backward(k, rows.expand((B,) + rows.shape), shallow=shallow)
        low = _concrete_lower(A, b, box)
        los.append(low[:, : e - s])
        his.append(-low[:, e - s :])
    return torch.cat(los, 1).reshape((B,) + shape), torch.cat(his, 1).reshape((B,) + shape)


def _spec_interval(p: _Pass, rows: Tensor) -> Tensor:
    """Lower bounds of rows . (network output) from intervals alone, with the rows folded into
    the trailing affine layers first: Lambda is walked back to the input of the first of them
    and bounded over that input's interval. (B, R)."""
    ops = p.net.ops
    last = len(ops) - 1
    stop = last + 1
    while stop - 1 >= p.inp.fused and ops[stop - 1].affine:
        stop -= 1
    if stop == last + 1:  # the network ends with an activation: its output interval
        lo, hi = p.out
        lam, off, err = rows, 0.0, 0.0
    else:
        lam, off, err, _ = p.back(last, rows, stop)
        lo, hi = p.ivs[stop] if stop in p.ivs else p.inp.intervals()
    B, R = lam.shape[:2]
    flat = lam.reshape(B, R, -1)
    lo, hi = lo.reshape(B, -1, 1), hi.reshape(B, -1, 1)
    v = torch.bmm(flat.clamp(min=0), lo)[..., 0] + torch.bmm(flat.clamp(max=0), hi)[..., 0]
    n = flat.shape[-1]
    v = v + off
    pad = gamma(n + 3) * _absdot(lam, _mag(lo, hi)[..., 0]) + err + 4 * _U * v.abs() + 1e-300
    if stop == last + 1:  # rows that pick one output (+-1 at one place) select it exactly
        pick = (flat.abs().sum(-1) == 1) & ((flat != 0).sum(-1) == 1)
        pad = torch.where(pick, 0.0, pad)
    return v - pad


def crown(
    net: Network,
    x,
    C: Tensor | None = None,
    config: CrownConfig | None = None,
    outer: LinearBounds | None = None,
) -> LinearBounds:
    """Bounds of `C @ net(x)` as LinearBounds (B, c) in the box variables.

    Args:
        net: the `Network`.
        x: the input, as `ObservationBounds` (sparse, from the perception stage) or
            `LinearBounds` of shape (B, *input_shape) or (B, prod(input_shape)).
        C: specification matrix (c, n_out) or (B, c, n_out); the identity by default. Rows
            such as e_i - e_j give bounds on logit differences directly.
        config: `CrownConfig` (alpha-CROWN, folding and memory options).
        outer: LinearBounds (B, d) of the input box's d variables in other variables; the
            result is then linear in those (over `outer.box`).
    """
    config = config or CrownConfig()
    inp = _Input(x, net, outer)
    box = inp.box
    B = box.batch
    n_out = math.prod(net.output_shape)
    if C is None:
        C = torch.eye(n_out, dtype=DTYPE, device=box.device)
    C = torch.as_tensor(C, dtype=DTYPE, device=box.device)
    given = tuple(C.shape)
    if C.ndim == 2:
        C = C.expand(B, -1, -1)
    if C.ndim != 3 or C.shape[0] != B or C.shape[-1] != n_out:
        raise ValueError(
            f"crown: C must be (c, {n_out}) or ({B}, c, {n_out}) for {n_out} outputs and batch "
            f"{B}, got {given}"
        )
    p = _Pass(net, inp)
    # Front to back: interval propagation, where each activation's input bounds are first
    # tightened by a CROWN pass started at that layer (so they are never looser than IBP).
    cur = inp.intervals()  # the input of op `fused`
    for j in range(inp.fused, len(net.ops)):
        op = net.ops[j]
        if not op.affine:
            # only neurons whose relaxation on the interval so far is inexact need CROWN
            need = op.inexact(cur[0], cur[1]).reshape(B, -1)
            lo, hi = _crown_layer(p, j - 1, config.chunk, config.intermediate == "first", need)
            cur = (
                torch.maximum(cur[0], lo.reshape(cur[0].shape)),
                torch.minimum(cur[1], hi.reshape(cur[1].shape)),
            )
            p.pre[j] = (cur[0].reshape(B, -1), cur[1].reshape(B, -1))
        p.record(j, *cur)
        cur = op.interval(*cur)
    p.out = cur
    # the final pass on [C; -C]
    c = C.shape[1]
    rows = torch.cat([C, -C], 1).reshape((B, 2 * c) + net.output_shape)
    last = len(net.ops) - 1
    A, b = p.backward(last, rows)
    if config.alpha != "off":
        from certgym.policy.alpha import optimise

        A, b = optimise(p, last, rows, A, b, config)
    if config.fold:
        iv = _spec_interval(p, rows)
        ilo, ihi = iv[:, :c], -iv[:, c:]
    else:  # C applied to the output's interval (before issue 17; kept for comparisons)
        olo, ohi = cur[0].reshape(B, -1), cur[1].reshape(B, -1)
        Cp, Cn = C.clamp(min=0), C.clamp(max=0)
        ilo = (Cp @ olo[..., None] + Cn @ ohi[..., None])[..., 0]
        ihi = (Cp @ ohi[..., None] + Cn @ olo[..., None])[..., 0]
        pad = gamma(n_out + 2) * (C.abs() @ _mag(olo, ohi)[..., None])[..., 0] + 1e-300
        ilo, ihi = ilo - pad, ihi + pad
    return LinearBounds(A[:, :c], b[:, :c], -A[:, c:], -b[:, c:], box, ilo, ihi)
