"""The relaxation table: one entry per unary op that certgym can bound.

Holds `Relaxation` (a unary op: its torch function, its sound interval image and its sound
linear lines), the point-and-slope helper `PointSlope` that nearly every entry is built from,
the float32 rounding op `Float32Rounding`, and the registry (`register_relaxation`,
`get_relaxation`, `RELAXATIONS`).

Every entry follows one recipe (DESIGN §3.5). For a candidate slope `k`, the offsets of the
lines `k v + b` below and above `f` on `[l, u]` are the exact minimum and maximum of
`h(v) = f(v) - k v` on `[l, u]`. `h` is extremal at an endpoint or where `f'(v) = k` (or at a
kink), so an entry only writes `f`, a derivative and those critical points. This is sound for
ANY slope and ANY interval width: for `sin` the critical points form two families
`±acos(k) + 2πn`, and `h` is linear in `n` along a family, so the first and last member inside
`[l, u]` are the only ones to check. Several slopes are tried (chord, tangents at both ends and
the middle, zero); the lower line keeps the candidate with the largest value at the middle of
the interval (the largest mean over it), the upper line the smallest.

All functions are pure and vectorised; CROWN, interval arithmetic and the forward
`LinearBounds` mode all read this one table.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

TWO_PI = 2.0 * math.pi
_EPS = 2.0**-52  # float64 machine epsilon
_F32_UNIT = 2.0**-24  # unit roundoff of float32
_F32_TINY = 2.0**-149  # smallest float32 subnormal: the absolute error floor


# Up to this many elements, a relaxation evaluates all its candidate points (and slopes) as one
# stacked tensor: small inputs (the dynamics, CROWN's layers) are bound by per-op overhead.
# Larger ones loop over the candidates, which keeps the temporaries small.
_STACK_MAX = 1 << 16


def _clamp_into(p: Tensor, l: Tensor, u: Tensor) -> Tensor:
    """Clamp candidate points into [l, u]; NaN or infinite candidates become endpoints."""
    p = torch.nan_to_num(p, nan=0.0, posinf=math.inf, neginf=-math.inf)
    return torch.minimum(torch.maximum(p, l), u)


def _family(base: Tensor, l: Tensor, u: Tensor) -> list[Tensor]:
    """First and last member of `base + 2πn` inside [l, u] (they fall outside when none is)."""
    first = base + TWO_PI * torch.ceil((l - base) / TWO_PI)
    last = base + TWO_PI * torch.floor((u - base) / TWO_PI)
    return [first, last]


class Relaxation:
    """A unary op with a sound interval image and sound linear lines on any interval."""

    name = "relaxation"

    def f(self, v: Tensor) -> Tensor:  # the real function
        raise NotImplementedError

    def check(self, l: Tensor, u: Tensor) -> None:
        """Raise ValueError when [l, u] leaves the op's domain."""

    def image(self, l: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Sound [lo, hi] containing f(v) for every v in [l, u]."""
        raise NotImplementedError

    def lines(self, l: Tensor, u: Tensor, slopes: tuple[Tensor, Tensor] | None = None):
        """Sound lines `kl v + bl <= f(v) <= ku v + bu` on [l, u]; returns (kl, bl, ku, bu).

        `slopes` fixes (kl, ku) instead of choosing them (alpha-CROWN); offsets stay exact.
        """
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<relaxation {self.name}>"


class PointSlope(Relaxation):
    """A relaxation from `f`, a derivative `df` and the critical points of `f(v) - k v`.

    Args:
        name: registry name.
        f: the real function (torch).
        df: a derivative of `f`; any subgradient at kinks.
        critical: `(k, l, u) -> list of tensors`, points where `f'(v) = k` or kinks of `f`
            (points outside [l, u] are allowed; they are clamped onto an endpoint).
        fmin, fmax: the global range of `f` when it is bounded (images are clipped to it).
        domain: `(l, u) -> None`, raises ValueError when [l, u] is outside the domain.
    """

    def __init__(self, name, f, df, critical, fmin=-math.inf, fmax=math.inf, domain=None):
        self.name = name
        self._f, self.df, self.critical = f, df, critical
        self.fmin, self.fmax, self.domain = fmin, fmax, domain

    def f(self, v: Tensor) -> Tensor:
        return self._f(v)

    def check(self, l: Tensor, u: Tensor) -> None:
        if self.domain is not None:
            self.domain(l, u)

    def _extremes(self, k: Tensor, l: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Sound min and max of h(v) = f(v) - k v over [l, u]: the exact extremes over the
        endpoints and critical points, each padded for its own float64 rounding (of f, of k v
        and of their difference) and for its location: a critical point computed to within
        delta = 4 eps |v| of the true one changes h by at most delta^2 |h''| / 2 <= 16 eps^2 v^2
        (|f''| <= 2 for every smooth entry; kinks are exact constants)."""
        shape = torch.broadcast_shapes(k.shape, l.shape, u.shape)
        cands = [l, u] + [_clamp_into(p, l, u) for p in self.critical(k, l, u)]
        stacked = len(cands) * math.prod(shape) <= _STACK_MAX
        if stacked:
            cands = [torch.stack([c.expand(shape) for c in cands])]  # all points at once
        lo = hi = None
        for p in cands:
            fv = self._f(p)
            kp = k * p
            h = fv - kp
            pad = 8.0 * _EPS * (fv.abs() + kp.abs()) + 16.0 * _EPS**2 * p * p + 1e-300
            if stacked:
                return (h - pad).amin(0), (h + pad).amax(0)
            if lo is None:
                lo, hi = h - pad, h + pad
            else:
                lo, hi = torch.minimum(lo, h - pad), torch.maximum(hi, h + pad)
        return lo, hi

    def image(self, l: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        self.check(l, u)
        lo, hi = self._extremes(torch.zeros_like(l), l, u)
        return lo.clamp(min=self.fmin), hi.clamp(max=self.fmax)

    def candidate_slopes(self, l: Tensor, u: Tensor) -> list[Tensor]:
        """Chord, tangents at both ends and the middle, and zero."""
        mid = 0.5 * (l + u)
        w = u - l
        narrow = w <= 1e-9 * (1.0 + torch.maximum(l.abs(), u.abs()))
        chord = (self._f(u) - self._f(l)) / torch.where(narrow, torch.ones_like(w), w)
        chord = torch.where(narrow, self.df(mid), chord)
        return [chord, self.df(mid), self.df(l), self.df(u), torch.zeros_like(l)]

    def lines(self, l: Tensor, u: Tensor, slopes=None):
        self.check(l, u)
        if slopes is not None:
            kl, ku = slopes
            bl, _ = self._extremes(kl, l, u)
            _, bu = self._extremes(ku, l, u)
            return kl, bl, ku, bu
        # each side keeps the candidate slope whose line is best at the midpoint (the first of
        # equals)
        ks = torch.broadcast_tensors(*self.candidate_slopes(l, u))
        mid = 0.5 * (l + u)
        if len(ks) * ks[0].numel() <= _STACK_MAX:  # every slope at once: (n_slopes, *shape)
            ks = torch.stack(ks)
            bl, bu = self._extremes(ks, l, u)
            vl = torch.nan_to_num(ks * mid + bl, nan=-math.inf)
            vu = torch.nan_to_num(ks * mid + bu, nan=math.inf)
            il, iu = vl.argmax(0, keepdim=True), vu.argmin(0, keepdim=True)
            kl, bbl = ks.gather(0, il)[0], bl.gather(0, il)[0]
            ku, bbu = ks.gather(0, iu)[0], bu.gather(0, iu)[0]
            return kl, bbl, ku, bbu
        best = None
        for k in ks:
            bl, bu = self._extremes(k, l, u)
            vl, vu = k * mid + bl, k * mid + bu
            if best is None:
                kl, ku, bbl, bbu, best = k, k, bl, bu, (vl, vu)
                continue
            take_l, take_u = vl > best[0], vu < best[1]
            kl, bbl = torch.where(take_l, k, kl), torch.where(take_l, bl, bbl)
            ku, bbu = torch.where(take_u, k, ku), torch.where(take_u, bu, bbu)
            best = (torch.maximum(best[0], vl), torch.minimum(best[1], vu))
        return kl, bbl, ku, bbu


class Float32Rounding(Relaxation):
    """`v -> float32(v)`: round to the nearest float32, as NumPy does in Gymnasium's `step`.

    |fl32(v) - v| <= 2^-24 |v| + 2^-149 for every finite v in float32 range, so the lines have
    slope 1 and offsets of that size at the interval's largest magnitude.
    """

    name = "f32"

    def f(self, v: Tensor) -> Tensor:
        return v.to(torch.float32).to(v.dtype)

    def _pad(self, l, u):
        return _F32_UNIT * torch.maximum(l.abs(), u.abs()) + _F32_TINY

    def image(self, l, u):
        pad = self._pad(l, u)
        return l - pad, u + pad

    def lines(self, l, u, slopes=None):
        pad = self._pad(l, u)
        one = torch.ones_like(l)
        return one, -pad, one, pad


def mccormick(lx: Tensor, ux: Tensor, ly: Tensor, uy: Tensor):
    """The McCormick envelope of x*y on [lx, ux] x [ly, uy], as two lower and two upper planes.

    Each plane is (a, b, c), meaning a x + b y + c:
        x y >= ly x + lx y - lx ly,    x y >= uy x + ux y - ux uy,
        x y <= uy x + lx y - lx uy,    x y <= ly x + ux y - ux ly.
    (Each follows from a product of two signed factors, e.g. (x - lx)(y - ly) >= 0.) The max of
    the lower planes and the min of the upper ones equal x*y at the four corners.
    """
    lower = ((ly, lx, -lx * ly), (uy, ux, -ux * uy))
    upper = ((uy, lx, -lx * uy), (ly, ux, -ux * ly))
    return lower, upper


# --------------------------------------------------------------------------------------------
# The entries. Each gives f, a derivative, and the critical points of f(v) - k v.


def _sin_critical(k, l, u):
    a = torch.acos(k.clamp(-1.0, 1.0))  # cos(v) = k
    return _family(a, l, u) + _family(-a, l, u)


def _cos_critical(k, l, u):
    a = torch.asin((-k).clamp(-1.0, 1.0))  # -sin(v) = k
    return _family(a, l, u) + _family(math.pi - a, l, u)


def _tanh_critical(k, l, u):
    # 1 - tanh(v)^2 = k  <=>  cosh(v)^2 = 1 / k  <=>  v = ±acosh(1 / sqrt(k)), for 0 < k <= 1.
    # (The form atanh(sqrt(1 - k)) loses the point once k < 1e-16: sqrt(1 - k) rounds to 1.)
    v = torch.acosh(1.0 / torch.sqrt(k.clamp(1e-300, 1.0)))
    return [v, -v]


def _sigmoid_critical(k, l, u):
    # s (1 - s) = k  <=>  s = (1 - sqrt(1 - 4k)) / 2 = 2k / (1 + sqrt(1 - 4k)) (the small root,
    # written without cancellation), for 0 < k <= 1/4; v = logit(s) and, by symmetry, -v.
    kk = k.clamp(1e-300, 0.25)
    s = 2.0 * kk / (1.0 + torch.sqrt(1.0 - 4.0 * kk))
    v = torch.log(s) - torch.log1p(-s)
    return [v, -v]


def _reciprocal_domain(l, u):
    bad = (l <= 0) & (u >= 0)
    if bool(bad.any()):
        i = bad.nonzero()[0].tolist()
        raise ValueError(
            f"division by an interval containing 0: [{float(l[tuple(i)])}, {float(u[tuple(i)])}]"
            f" at index {tuple(i)}"
        )


def _reciprocal_critical(k, l, u):
    # -1/v^2 = k  <=>  v = ±sqrt(-1/k), only for k < 0
    v = torch.sqrt(-1.0 / k.clamp(max=-1e-300))
    return [v, -v]


def _kinks(*points):
    return lambda k, l, u: [torch.full_like(k, float(p)) for p in points]


def _sigmoid(v):
    return torch.sigmoid(v)


SIN = PointSlope("sin", torch.sin, torch.cos, _sin_critical, -1.0, 1.0)
COS = PointSlope("cos", torch.cos, lambda v: -torch.sin(v), _cos_critical, -1.0, 1.0)
TANH = PointSlope("tanh", torch.tanh, lambda v: 1.0 - torch.tanh(v) ** 2, _tanh_critical, -1.0, 1.0)
SIGMOID = PointSlope(
    "sigmoid", _sigmoid, lambda v: _sigmoid(v) * (1.0 - _sigmoid(v)), _sigmoid_critical, 0.0, 1.0
)
RELU = PointSlope("relu", torch.relu, lambda v: (v > 0).to(v.dtype), _kinks(0.0), 0.0)
ABS = PointSlope("abs", torch.abs, torch.sign, _kinks(0.0), 0.0)
SQUARE = PointSlope("square", torch.square, lambda v: 2.0 * v, lambda k, l, u: [0.5 * k], 0.0)
RECIPROCAL = PointSlope(
    "reciprocal",
    torch.reciprocal,
    lambda v: -1.0 / v**2,
    _reciprocal_critical,
    domain=_reciprocal_domain,
)
F32 = Float32Rounding()


def leaky_relu(negative_slope: float = 0.01) -> PointSlope:
    """`v if v >= 0 else negative_slope * v`."""
    a = float(negative_slope)
    return PointSlope(
        f"leaky_relu({a})",
        lambda v: torch.where(v >= 0, v, a * v),
        lambda v: torch.where(v > 0, torch.ones_like(v), torch.full_like(v, a)),
        _kinks(0.0),
    )


def clamp(min: float | None = None, max: float | None = None) -> PointSlope:  # noqa: A002
    """`min(max(v, lo), hi)` with constant limits (either may be None)."""
    lo = -math.inf if min is None else float(min)
    hi = math.inf if max is None else float(max)
    if lo > hi:
        raise ValueError(f"clamp: min={lo} is larger than max={hi}")
    kinks = [p for p in (lo, hi) if math.isfinite(p)]
    return PointSlope(
        f"clamp({lo}, {hi})",
        lambda v: v.clamp(lo, hi),
        lambda v: ((v > lo) & (v < hi)).to(v.dtype),
        _kinks(*kinks),
        lo,
        hi,
    )


def minimum(c: float) -> PointSlope:
    """`min(v, c)` with a constant c."""
    return clamp(max=c)


def maximum(c: float) -> PointSlope:
    """`max(v, c)` with a constant c."""
    return clamp(min=c)


# name -> factory; factories without parameters are called with none.
RELAXATIONS: dict[str, Callable[..., Relaxation]] = {
    "sin": lambda: SIN,
    "cos": lambda: COS,
    "tanh": lambda: TANH,
    "sigmoid": lambda: SIGMOID,
    "relu": lambda: RELU,
    "abs": lambda: ABS,
    "square": lambda: SQUARE,
    "reciprocal": lambda: RECIPROCAL,
    "f32": lambda: F32,
    "leaky_relu": leaky_relu,
    "clamp": clamp,
    "minimum": minimum,
    "maximum": maximum,
}


def register_relaxation(name: str, factory: Callable[..., Relaxation]) -> None:
    """Add (or replace) an entry of the relaxation table."""
    RELAXATIONS[name] = factory


def get_relaxation(name: str, **params) -> Relaxation:
    """The relaxation registered under `name`, built with `params`."""
    try:
        factory = RELAXATIONS[name]
    except KeyError:
        raise ValueError(
            f"Unsupported op: {name!r}; known ops are {sorted(RELAXATIONS)}. "
            "Add one with certgym.bounds.register_relaxation."
        ) from None
    return factory(**params)
