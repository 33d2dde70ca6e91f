"""LinearBounds, the one representation every stage of certgym speaks (DESIGN §2).

Holds `LinearBounds`: for a tensor v of shape S, affine functions of z in a `Box` Z
(`certgym.bounds.box`, re-exported here with `concrete`) with
`lA @ z + lb <= v(z) <= uA @ z + ub`, together with a concrete interval `lo <= v <= hi`.

The concrete interval is the interval-arithmetic (IBP) image computed alongside the linear
part, from inputs that are themselves intersected. It costs little and gives two guarantees by
construction: concretising never gives a wider interval than plain interval arithmetic on the
same function, and a relaxation is always fitted on the tightest interval known. When the
constant `lo` lies above the linear lower function everywhere in Z, the linear part is replaced
by that constant (and likewise above), so the linear part is never dominated pointwise.

The leading dimension of every tensor is the batch of cells B; `lA` has shape `S + (d,)` with
`S = (B, ...)`. All work is vectorised and follows the device of the box.

Rounding (issue 10). The stored floats are a claim about exact reals: for every REAL z in the
box, `lA @ z + lb <= v(z) <= uA @ z + ub` with the dot products taken exactly, and
`lo <= v(z) <= hi`. Every operation keeps the claim although it computes its new A and b in
float64: it lowers the lower offset (raises the upper) by a pad that covers `|error in A| .
max|z| + |error in b|`. Each LinearBounds carries `mag`, an upper bound of
`sum_j |A_j| max|z_j| + |b|` over both sides (computed with the concretisation, for free), so
the pads are a few operations on tensors of shape S, never of shape S + (d,). The interval part
is rounded with `nextafter` (one operation per result). Every pad below states its argument;
the constants carry a factor of about 2 of slack for the rounding of the pads themselves.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from certgym.bounds.box import DTYPE, Box, _at_centre, _concrete, concrete
from certgym.bounds.interval import Interval
from certgym.bounds.relax import Relaxation, get_relaxation, mccormick
from certgym.bounds.rounding import EPS, down_, gamma, up_

__all__ = ["DTYPE", "Box", "LinearBounds", "concrete"]


def _const(v, like: Tensor) -> Tensor:
    return torch.as_tensor(v, dtype=like.dtype, device=like.device)


class LinearBounds:
    """Affine lower and upper functions of the box variables, plus a concrete interval.

    For every z in `box` (one box per cell b = 0..B-1):
        lA[b, ...] @ z + lb[b, ...]  <=  v(z)[b, ...]  <=  uA[b, ...] @ z + ub[b, ...]
    and lo <= v(z) <= hi.

    Build them with `LinearBounds.variables(box)` (the identity z -> z), `LinearBounds.constant`,
    or the constructor; combine them with + - * / @, indexing, `ops.sin` and friends.

    Example:
        >>> from certgym.bounds import Box, LinearBounds, ops
        >>> z = LinearBounds.variables(Box([0.0], [0.5]))
        >>> y = ops.sin(z[:, 0]) * z[:, 0]
        >>> bool(y.lower() >= -1e-12) and bool(y.upper() <= 0.25)  # true range [0, 0.24]
        True
    """

    __slots__ = ("lA", "lb", "uA", "ub", "lo", "hi", "box", "mag")
    __array_priority__ = 1000  # so `tensor * bounds` defers to LinearBounds.__rmul__

    def __init__(self, lA, lb, uA, ub, box: Box, lo=None, hi=None):
        d = box.dim
        shapes = (lA.shape, uA.shape, lb.shape + (d,), ub.shape + (d,))
        if len(set(shapes)) != 1 or lb.ndim < 1 or lb.shape[0] != box.batch:
            raise ValueError(
                f"LinearBounds: mismatched shapes lA {tuple(lA.shape)}, lb {tuple(lb.shape)}, "
                f"uA {tuple(uA.shape)}, ub {tuple(ub.shape)} for a box of batch {box.batch} "
                f"and dimension {d}; expected lA = uA = lb.shape + ({d},) and lb.shape[0] = "
                f"{box.batch}"
            )
        self.lA, self.lb, self.uA, self.ub, self.box = lA, lb, uA, ub, box
        # both sides in one product (one call instead of two on this hot path)
        mins, maxs, M = _concrete(
            torch.stack([lA, uA], 1), torch.stack([lb, ub], 1), box, scratch=True
        )
        cl, lmax, umin, cu = mins[:, 0], maxs[:, 0], mins[:, 1], maxs[:, 1]
        # mag bounds |A z| + |b| on both sides; a side replaced by its constant below keeps a
        # valid mag, since lo and hi lie within the concretised range of the linear sides
        self.mag = torch.maximum(M[:, 0], M[:, 1])
        total = float(self.mag.sum()) if self.mag.numel() else 0.0
        if not math.isfinite(total) and not bool(torch.isfinite(self.mag).all()):
            i = tuple((~torch.isfinite(self.mag)).nonzero()[0].tolist())
            raise ValueError(
                f"LinearBounds: the bound at index {i} is not finite (an operation overflowed "
                "float64 or was given NaN); bound values must stay finite"
            )
        if lo is None:
            lo, hi = cl, cu
        else:
            if lo.shape != lb.shape or hi.shape != lb.shape:
                raise ValueError(
                    f"LinearBounds: interval of shape {tuple(lo.shape)} for bounds of shape "
                    f"{tuple(lb.shape)}"
                )
            lo, hi = torch.maximum(lo, cl), torch.minimum(hi, cu)
            # Replace a linear side that the constant dominates everywhere in the box (any valid
            # constant is sound; this only ever tightens).
            low_dom = lo >= lmax
            up_dom = hi <= umin
            if bool(low_dom.any()):
                self.lA = torch.where(low_dom[..., None], 0.0, lA)
                self.lb = torch.where(low_dom, lo, lb)
            if bool(up_dom.any()):
                self.uA = torch.where(up_dom[..., None], 0.0, uA)
                self.ub = torch.where(up_dom, hi, ub)
        self.lo, self.hi = lo, hi

    # ---------------------------------------------------------------- construction
    @classmethod
    def variables(cls, box: Box) -> LinearBounds:
        """The identity map z -> z, shape (B, d)."""
        B, d = box.lo.shape
        eye = torch.eye(d, dtype=DTYPE, device=box.device).expand(B, d, d)
        zero = torch.zeros(B, d, dtype=DTYPE, device=box.device)
        return cls(eye, zero, eye, zero, box, box.lo.clone(), box.hi.clone())

    @classmethod
    def constant(cls, value, box: Box) -> LinearBounds:
        """A constant; `value` has shape (B, ...) or broadcasts to it."""
        v = _const(value, box.lo)
        if v.ndim == 0 or v.shape[0] != box.batch:
            v = v.expand((box.batch,) + tuple(v.shape))
        A = torch.zeros(v.shape + (box.dim,), dtype=DTYPE, device=box.device)
        return cls(A, v, A, v, box, v, v)

    @classmethod
    def from_interval(cls, lo: Tensor, hi: Tensor, box: Box) -> LinearBounds:
        A = torch.zeros(lo.shape + (box.dim,), dtype=DTYPE, device=box.device)
        return cls(A, lo, A, hi, box, lo, hi)

    # ---------------------------------------------------------------- inspection
    @property
    def shape(self):
        return self.lb.shape

    @property
    def ndim(self) -> int:
        return self.lb.ndim

    def lower(self) -> Tensor:
        """The concrete lower bound over the box (never below the IBP bound)."""
        return self.lo

    def upper(self) -> Tensor:
        return self.hi

    def interval(self) -> Interval:
        return Interval(self.lo, self.hi)

    def evaluate(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """The lower and upper bound functions at points z of shape (B, n, d) of the box.

        Returns two tensors of shape (B, n, *S[1:]), clipped to the concrete interval, rounded
        outward: each value is moved by `2 gamma(d + 2) mag`, which covers the (d + 1)-term dot
        product (`|A z| + |b| <= mag` for z in the box), so a sampled value that escapes them
        escapes the exact bound functions too.
        """
        B, d = self.box.lo.shape
        S = self.lb.shape
        lA = self.lA.reshape(B, -1, d)
        uA = self.uA.reshape(B, -1, d)
        pad = (2.0 * gamma(d + 2) * self.mag).reshape(B, 1, -1)
        lo_v = torch.einsum("bmd,bnd->bnm", lA, z) + (self.lb.reshape(B, 1, -1) - pad)
        up_v = torch.einsum("bmd,bnd->bnm", uA, z) + (self.ub.reshape(B, 1, -1) + pad)
        lo_v = torch.maximum(lo_v, self.lo.reshape(B, 1, -1))
        up_v = torch.minimum(up_v, self.hi.reshape(B, 1, -1))
        n = z.shape[1]
        return lo_v.reshape((B, n) + S[1:]), up_v.reshape((B, n) + S[1:])

    def __repr__(self) -> str:
        return f"LinearBounds(shape={tuple(self.shape)}, dim={self.box.dim})"

    # ---------------------------------------------------------------- helpers
    def _check_box(self, other: LinearBounds) -> None:
        if other.box is not self.box and not (
            other.box.lo.shape == self.box.lo.shape
            and torch.equal(other.box.lo, self.box.lo)
            and torch.equal(other.box.hi, self.box.hi)
        ):
            raise ValueError("LinearBounds: operands are bounds over different boxes")
        if other.ndim != self.ndim:
            raise ValueError(
                f"LinearBounds: mismatched shapes {tuple(self.shape)} and {tuple(other.shape)}"
            )

    def _broadcast_to(self, shape) -> LinearBounds:
        if tuple(shape) == tuple(self.shape):
            return self
        d = (self.box.dim,)
        return LinearBounds(
            self.lA.expand(tuple(shape) + d),
            self.lb.expand(shape),
            self.uA.expand(tuple(shape) + d),
            self.ub.expand(shape),
            self.box,
            self.lo.expand(shape),
            self.hi.expand(shape),
        )

    def _shape_with(self, c: Tensor):
        if c.ndim > self.ndim:
            raise ValueError(
                f"LinearBounds: constant of shape {tuple(c.shape)} does not broadcast to "
                f"bounds of shape {tuple(self.shape)}"
            )
        try:
            return torch.broadcast_shapes(self.shape, c.shape)
        except RuntimeError:
            raise ValueError(
                f"LinearBounds: mismatched shapes {tuple(self.shape)} and {tuple(c.shape)}"
            ) from None

    def _floor(self) -> Tensor:
        """The box's absolute pad floor, shaped to broadcast against S."""
        return self.box.floor.view((-1,) + (1,) * (self.lb.ndim - 1))

    def _scaled(self, k: Tensor, lower: bool) -> tuple[Tensor, Tensor]:
        """(A, b) of an affine lower (or upper) bound of `k * v` for a constant tensor k,
        unpadded: each coefficient is ONE rounded product (one of k+, k- is 0, and adding the
        exact 0 rounds nothing), so A is off by at most UNIT |k| |A| and b by UNIT |k| |b|;
        as a function that is at most UNIT |k| mag over the box. Callers pad for it."""
        kp, kn = k.clamp(min=0), k.clamp(max=0)
        if lower:
            return kp[..., None] * self.lA + kn[..., None] * self.uA, kp * self.lb + kn * self.ub
        return kp[..., None] * self.uA + kn[..., None] * self.lA, kp * self.ub + kn * self.lb

    def compose(self, kl: Tensor, bl: Tensor, ku: Tensor, bu: Tensor, lo: Tensor, hi: Tensor):
        """Bounds of g(v) from lines `kl v + bl <= g(v) <= ku v + bu` valid on [lo(v), hi(v)]
        and a sound interval [lo, hi] of g; the composition rule of DESIGN §2.

        Rounding: `_scaled` is off by UNIT |k| mag as a function, adding bl rounds by
        UNIT (|k| mag + |bl|), and the pad's own subtraction by as much again: 3 UNIT
        (|k| mag + |bl|) in all, below the pad `2 EPS (|k| mag + |bl|)` (= 4 UNIT), plus the
        box's floor for underflow."""
        lA, lb = self._scaled(kl, lower=True)
        uA, ub = self._scaled(ku, lower=False)
        f = self._floor()
        pl = kl.abs().mul_(self.mag).add_(bl.abs()).mul_(2.0 * EPS).add_(f)
        pu = ku.abs().mul_(self.mag).add_(bu.abs()).mul_(2.0 * EPS).add_(f)
        return LinearBounds(lA, lb.add_(bl).sub_(pl), uA, ub.add_(bu).add_(pu), self.box, lo, hi)

    # ---------------------------------------------------------------- arithmetic
    def __neg__(self) -> LinearBounds:
        return LinearBounds(-self.uA, -self.ub, -self.lA, -self.lb, self.box, -self.hi, -self.lo)

    def __add__(self, other) -> LinearBounds:
        if isinstance(other, LinearBounds):
            # A and b: one rounded sum per coefficient, UNIT (mag_a + mag_b) as a function,
            # and the shift by as much: the pad 2 EPS (mag_a + mag_b) = 4 UNIT (...) covers it
            self._check_box(other)
            shape = torch.broadcast_shapes(self.shape, other.shape)
            a, b = self._broadcast_to(shape), other._broadcast_to(shape)
            # The interval part: one rounded sum each, one ulp outward (as `Interval` does, so
            # the interval part is never looser than plain interval arithmetic).
            p = (a.mag + b.mag).mul_(2.0 * EPS).add_(a._floor())
            return LinearBounds(
                a.lA + b.lA,
                (a.lb + b.lb).sub_(p),
                a.uA + b.uA,
                (a.ub + b.ub).add_(p),
                self.box,
                down_(a.lo + b.lo),
                up_(a.hi + b.hi),
            )
        if isinstance(other, Interval):
            return self + LinearBounds.from_interval(other.lo, other.hi, self.box)
        # a constant: A is unchanged and each offset (and interval end) is one rounded sum
        c = _const(other, self.lb)
        a = self._broadcast_to(self._shape_with(c))
        return LinearBounds(
            a.lA, down_(a.lb + c), a.uA, up_(a.ub + c), self.box, down_(a.lo + c), up_(a.hi + c)
        )

    __radd__ = __add__

    def __sub__(self, other) -> LinearBounds:
        return self + (-other)

    def __rsub__(self, other) -> LinearBounds:
        return (-self) + other

    def __mul__(self, other) -> LinearBounds:
        if isinstance(other, LinearBounds):
            return self._mul_bounds(other)
        if isinstance(other, Interval):
            return self._mul_bounds(LinearBounds.from_interval(other.lo, other.hi, self.box))
        c = _const(other, self.lb)
        return self._scale(c, c, 2.0)

    __rmul__ = __mul__

    def _scale(self, k: Tensor, div: Tensor, factor: float) -> LinearBounds:
        """`v * k` (`div` is k) or `v / div` with k = fl(1 / div). `_scaled` is off by
        UNIT |k| mag and the shift by as much: pad `factor EPS |k| mag` with factor 2; a
        quotient adds |v| |1/div - k| <= UNIT |k| mag (so factor 4). The interval part is
        computed as products (or quotients) of the end points, each rounded outward."""
        quotient = div is not k
        a = self._broadcast_to(self._shape_with(k))
        k = k.expand(a.shape)
        lA, lb = a._scaled(k, lower=True)
        uA, ub = a._scaled(k, lower=False)
        pad = k.abs().mul_(a.mag).mul_(factor * EPS).add_(a._floor())
        # the interval part: true products (or quotients), each one rounded operation
        p, q = (a.lo / div, a.hi / div) if quotient else (a.lo * k, a.hi * k)
        lo, hi = down_(torch.minimum(p, q)), up_(torch.maximum(p, q))
        return LinearBounds(lA, lb.sub_(pad), uA, ub.add_(pad), self.box, lo, hi)

    def _mul_bounds(self, other: LinearBounds) -> LinearBounds:
        """McCormick envelopes of x*y; per element the plane with the better value at the
        box centre (largest lower, smallest upper) is kept."""
        self._check_box(other)
        shape = torch.broadcast_shapes(self.shape, other.shape)
        x, y = self._broadcast_to(shape), other._broadcast_to(shape)
        lx, ux, ly, uy = x.lo, x.hi, y.lo, y.hi

        def plane(a, b, c, lower):
            # affine bound of a*x + b*y + c with constant a, b
            Ax, bx = x._scaled(a, lower)
            Ay, by = y._scaled(b, lower)
            return Ax + Ay, bx + by + c

        (p1, p2), (p3, p4) = mccormick(lx, ux, ly, uy)
        A1, b1 = plane(*p1, True)
        A2, b2 = plane(*p2, True)
        A3, b3 = plane(*p3, False)
        A4, b4 = plane(*p4, False)
        box = self.box
        first_l = _at_centre(A1, b1, box) >= _at_centre(A2, b2, box)
        first_u = _at_centre(A3, b3, box) <= _at_centre(A4, b4, box)
        lA = torch.where(first_l[..., None], A1, A2)
        lb = torch.where(first_l, b1, b2)
        uA = torch.where(first_u[..., None], A3, A4)
        ub = torch.where(first_u, b3, b4)
        # Rounding of a plane `a x + b y + c` (a, b, -c/ab: end points of x and y): A is two
        # rounded products and a sum per coefficient, b three products and two sums, so as a
        # function it is off by 3 UNIT (|a| mag_x + |b| mag_y + |c|) and the shift by one UNIT
        # more; |a|, |b| <= mag_y, mag_x (up to the concretisation's slack) and |c| <= mag_x
        # mag_y, so 12 UNIT mag_x mag_y covers it: the pad is 8 EPS mag_x mag_y (16 UNIT).
        pad = (x.mag * y.mag).mul_(8.0 * EPS).add_(x._floor())
        iv = Interval(lx, ux) * Interval(ly, uy)  # rounded outward
        return LinearBounds(lA, lb.sub_(pad), uA, ub.add_(pad), box, iv.lo, iv.hi)

    def __truediv__(self, other) -> LinearBounds:
        if isinstance(other, (LinearBounds, Interval)):
            if isinstance(other, Interval):
                other = LinearBounds.from_interval(other.lo, other.hi, self.box)
            return self * other.apply(get_relaxation("reciprocal"))
        c = _const(other, self.lb)
        if bool((c == 0).any()):
            raise ValueError("LinearBounds: division by the constant 0")
        return self._scale(1.0 / c, c, 4.0)

    def __rtruediv__(self, other) -> LinearBounds:
        return self.apply(get_relaxation("reciprocal")) * other

    def __pow__(self, n) -> LinearBounds:
        if n != 2:
            raise ValueError(f"LinearBounds: only the power 2 is supported, got {n!r}")
        return self.apply(get_relaxation("square"))

    def apply(self, op: Relaxation) -> LinearBounds:
        """Bounds of op(v), with op's lines fitted on the concrete interval of v."""
        kl, bl, ku, bu = op.lines(self.lo, self.hi)
        lo, hi = op.image(self.lo, self.hi)
        return self.compose(kl, bl, ku, bu, lo, hi)

    def __matmul__(self, W) -> LinearBounds:
        """`v @ W` for a constant matrix W of shape (n, m), along the last dimension of v."""
        W = _const(W, self.lb)
        if self.ndim < 2:
            raise ValueError(
                f"LinearBounds: matmul needs bounds of shape (B, ..., n); got {tuple(self.shape)} "
                "(the leading axis is the batch of cells)"
            )
        if W.ndim != 2 or W.shape[0] != self.shape[-1]:
            raise ValueError(
                f"LinearBounds: cannot multiply bounds of shape {tuple(self.shape)} by a matrix "
                f"of shape {tuple(W.shape)}"
            )
        Wp, Wn = W.clamp(min=0), W.clamp(max=0)
        lA = torch.einsum("...nd,nm->...md", self.lA, Wp) + torch.einsum(
            "...nd,nm->...md", self.uA, Wn
        )
        uA = torch.einsum("...nd,nm->...md", self.uA, Wp) + torch.einsum(
            "...nd,nm->...md", self.lA, Wn
        )
        # Each coefficient (and offset, and interval end) is a sum of 2n products: off by at
        # most gamma(2n) of its terms' magnitudes, which sum to (mag @ |W|) over the box (the
        # interval ends are within mag too); the pad 2 gamma(2n + 2) (mag @ |W|) covers that
        # and the shift.
        n = W.shape[0]
        pad = torch.add(self._floor(), self.mag @ W.abs(), alpha=2.0 * gamma(2 * n + 2))
        lb = self.lb @ Wp + self.ub @ Wn
        ub = self.ub @ Wp + self.lb @ Wn
        lo = self.lo @ Wp + self.hi @ Wn
        hi = self.hi @ Wp + self.lo @ Wn
        return LinearBounds(lA, lb - pad, uA, ub + pad, self.box, lo - pad, hi + pad)

    # ---------------------------------------------------------------- shape
    def _key(self, key):
        return (key if isinstance(key, tuple) else (key,)) + (slice(None),)

    def __getitem__(self, key) -> LinearBounds:
        k = key if isinstance(key, tuple) else (key,)
        advanced = [e for e in k if isinstance(e, (Tensor, list)) or hasattr(e, "__array__")]
        if len(advanced) > 1:
            # torch would move the indexed axes to the front, displacing the batch axis
            raise ValueError(f"LinearBounds: index {key!r} has more than one tensor or list index")
        if any(e is Ellipsis for e in k):
            # x[..., i] indexes S, so the trailing variable axis must come after the ellipsis
            ka = k + (slice(None),)
        else:
            ka = self._key(key)
        lb = self.lb[key]
        if (
            lb.ndim == 0
            or lb.shape[0] != self.box.batch
            or (not isinstance(k[0], slice) and k[0] is not Ellipsis)
        ):
            raise ValueError(
                f"LinearBounds: index {key!r} must keep the leading batch dimension; "
                "index the other dimensions, for example x[:, 0]"
            )
        return LinearBounds(
            self.lA[ka], lb, self.uA[ka], self.ub[key], self.box, self.lo[key], self.hi[key]
        )

    def _sdim(self, dim: int) -> int:
        return dim if dim >= 0 else self.ndim + dim

    def reshape(self, *shape) -> LinearBounds:
        if len(shape) == 1 and isinstance(shape[0], (tuple, list)):
            shape = tuple(shape[0])
        lb = self.lb.reshape(*shape)
        if lb.shape[0] != self.box.batch:
            raise ValueError(f"LinearBounds: reshape to {shape} must keep the batch dimension")
        d = (self.box.dim,)
        return LinearBounds(
            self.lA.reshape(lb.shape + d),
            lb,
            self.uA.reshape(lb.shape + d),
            self.ub.reshape(lb.shape),
            self.box,
            self.lo.reshape(lb.shape),
            self.hi.reshape(lb.shape),
        )

    def sum(self, dim: int) -> LinearBounds:
        s = self._sdim(dim)
        if s == 0:
            raise ValueError("LinearBounds: cannot sum over the batch dimension")
        # an n-term sum per coefficient: gamma(n) of the magnitudes (see __matmul__)
        n = self.lb.shape[s]
        pad = self.mag.sum(s) * (2.0 * gamma(n + 2))
        pad = pad + self.box.floor.view((-1,) + (1,) * (pad.ndim - 1))
        return LinearBounds(
            self.lA.sum(s),
            self.lb.sum(s) - pad,
            self.uA.sum(s),
            self.ub.sum(s) + pad,
            self.box,
            self.lo.sum(s) - pad,
            self.hi.sum(s) + pad,
        )

    def unsqueeze(self, dim: int) -> LinearBounds:
        s = dim if dim >= 0 else self.ndim + 1 + dim
        return LinearBounds(
            self.lA.unsqueeze(s),
            self.lb.unsqueeze(s),
            self.uA.unsqueeze(s),
            self.ub.unsqueeze(s),
            self.box,
            self.lo.unsqueeze(s),
            self.hi.unsqueeze(s),
        )

    @staticmethod
    def stack(items, dim: int = -1) -> LinearBounds:
        return LinearBounds._join(items, dim, torch.stack, new_axis=True)

    @staticmethod
    def cat(items, dim: int = -1) -> LinearBounds:
        return LinearBounds._join(items, dim, torch.cat, new_axis=False)

    @staticmethod
    def _join(items, dim, fn, new_axis) -> LinearBounds:
        items = list(items)
        first = next(i for i in items if isinstance(i, LinearBounds))
        box = first.box
        items = [i if isinstance(i, LinearBounds) else LinearBounds.constant(i, box) for i in items]
        for i in items[1:]:
            items[0]._check_box(i)
        nd = items[0].ndim + (1 if new_axis else 0)
        s = dim if dim >= 0 else nd + dim
        if s == 0:
            raise ValueError("LinearBounds: cannot stack or concatenate along the batch dimension")
        return LinearBounds(
            fn([i.lA for i in items], s),
            fn([i.lb for i in items], s),
            fn([i.uA for i in items], s),
            fn([i.ub for i in items], s),
            box,
            fn([i.lo for i in items], s),
            fn([i.hi for i in items], s),
        )

    def to_interval_bounds(self) -> LinearBounds:
        """The same set as plain interval bounds (all slopes zero)."""
        return LinearBounds.from_interval(self.lo, self.hi, self.box)
