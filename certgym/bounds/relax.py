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

Rounding. Offsets and images are rounded outward so that they hold for the exact real `f` and
for torch's float64 evaluation of it (which the renderer and the simulation use): see
`PointSlope._extremes` for the pad and its proof. Inputs whose results would overflow float64
are refused with a ValueError that names the value (`square` beyond 2^510, `reciprocal` within
2^-1015 of 0, `f32` beyond float32's largest finite value); `sin` and `cos` beyond 2^50, where
float64 cannot place a period any more, get the sound constant lines -1 and 1.

All functions are pure and vectorised; CROWN, interval arithmetic and the forward
`LinearBounds` mode all read this one table.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from certgym.bounds.rounding import EPS, TINY, widen

TWO_PI = 2.0 * math.pi
_EPS = EPS  # float64 machine epsilon (kept for importers)
_F32_UNIT = 2.0**-24  # unit roundoff of float32
_F32_TINY = 2.0**-149  # smallest float32 subnormal: the absolute error floor
# Values at or beyond this round to float32 infinity (2^128 (1 - 2^-25), half an ulp above the
# largest finite float32).
F32_OVERFLOW = 2.0**128 * (1.0 - 2.0**-25)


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
        curvature: an upper bound of |f''| near the computed critical points (0 when they
            are exact: kinks, or `square`'s k / 2), for the location term of the pad.
        crit_max: an upper bound of |critical point| (the location term uses
            min(max|v|, crit_max)).
        limit: beyond this |v| the lines are the constants fmin and fmax (for sin and cos,
            where float64 cannot place a period any more); needs a bounded f.
    """

    def __init__(
        self,
        name,
        f,
        df,
        critical,
        fmin=-math.inf,
        fmax=math.inf,
        domain=None,
        curvature: float = 2.0,
        crit_max: float = math.inf,
        limit: float = math.inf,
    ):
        self.name = name
        self._f, self.df, self.critical = f, df, critical
        self.fmin, self.fmax, self.domain = fmin, fmax, domain
        self.curvature, self.crit_max, self.limit = float(curvature), float(crit_max), limit

    def f(self, v: Tensor) -> Tensor:
        return self._f(v)

    def check(self, l: Tensor, u: Tensor) -> None:
        if self.domain is not None:
            self.domain(l, u)

    def _extremes(
        self, k: Tensor, l: Tensor, u: Tensor, vmax: Tensor | None = None, zero: bool = False
    ) -> tuple[Tensor, Tensor]:
        """Sound min and max of h(v) = f(v) - k v over [l, u], for the exact real f and for
        torch's float64 f alike.

        The extremes of h lie at the endpoints and at its critical points; `hmin`, `hmax` are
        the float values there, and one pad, applied after the reduction, covers
        - the float64 error of f at any point v of [l, u]: at most 2 ulps of |f(v)| for the
          torch functions used (measured against 300-bit mpmath: below 1 ulp), and
          |f(v)| <= |h(v)| + |k| |v| <= M_h + |k| max|v|;
        - the rounding of k v and of the difference: one ulp each of the same magnitudes;
        - the location: a critical point computed within delta = 8 UNIT (1 + |v|) of the true
          one v* (acos/atanh/acosh/logit evaluated where they are well conditioned, plus the
          period sum `base + 2 pi n`) changes h by at most delta^2 |f''| / 2
          <= 16 EPS^2 |f''| (1 + v^2), since h'(v*) = 0 (Taylor at v*). Where acos is badly
          conditioned (slopes within 1e-16 of ±1) delta is larger but |f''| = |sin v*| is
          small in proportion, and the term 8 EPS |k| max|v| covers it.
        So pad = 8 EPS (M_h + |k| max|v|) + 16 EPS^2 curvature (min(max|v|, crit_max)^2 + 1)
        + TINY, which is 4 times the sum of the first two items. (`vmax` = max|v| may be
        passed in; `zero` says that k is 0.)"""
        shape = torch.broadcast_shapes(k.shape, l.shape, u.shape)
        cands = [l, u] + [_clamp_into(p, l, u) for p in self.critical(k, l, u)]
        if len(cands) * math.prod(shape) <= _STACK_MAX:
            p = torch.stack([c.expand(shape) for c in cands])  # all points at once
            h = self._f(p) - k * p
            lo, hi = h.amin(0), h.amax(0)
        else:
            lo = hi = None
            for p in cands:
                h = self._f(p) - k * p
                lo = h if lo is None else torch.minimum(lo, h)
                hi = h if hi is None else torch.maximum(hi, h)
        if vmax is None:
            vmax = torch.maximum(l.abs(), u.abs())
        pad = torch.maximum(hi, -lo)  # = max(|lo|, |hi|), as lo <= hi
        if not zero:
            pad = pad + k.abs() * vmax
        pad = pad.mul_(8.0 * EPS).add_(TINY)
        if self.curvature > 0:
            w = vmax.clamp(max=self.crit_max)
            pad = pad.add_((w * w + 1.0).mul_(16.0 * EPS * EPS * self.curvature))
        return lo - pad, hi + pad  # (not in place: alpha-CROWN differentiates through amax)

    def _wide(self, l: Tensor, u: Tensor):
        """Where |v| exceeds `limit` (None when nowhere)."""
        if math.isinf(self.limit):
            return None
        wide = torch.maximum(l.abs(), u.abs()) > self.limit
        return wide if bool(wide.any()) else None

    def image(self, l: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        self.check(l, u)
        lo, hi = self._extremes(torch.zeros_like(l), l, u, zero=True)
        lo, hi = lo.clamp(min=self.fmin), hi.clamp(max=self.fmax)
        wide = self._wide(l, u)
        if wide is not None:
            lo, hi = torch.where(wide, self.fmin, lo), torch.where(wide, self.fmax, hi)
        return lo, hi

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
        out = self._lines(l, u, slopes)
        wide = self._wide(l, u)
        if wide is None:
            return out
        kl, bl, ku, bu = out
        zero = torch.zeros_like(kl)
        return (
            torch.where(wide, zero, kl),
            torch.where(wide, self.fmin, bl),
            torch.where(wide, zero, ku),
            torch.where(wide, self.fmax, bu),
        )

    def _lines(self, l: Tensor, u: Tensor, slopes=None):
        vmax = torch.maximum(l.abs(), u.abs())
        if slopes is not None:
            kl, ku = slopes
            bl, _ = self._extremes(kl, l, u, vmax)
            _, bu = self._extremes(ku, l, u, vmax)
            return kl, bl, ku, bu
        # each side keeps the candidate slope whose line is best at the midpoint (the first of
        # equals); a NaN or infinite candidate (an overflowing tangent) is never kept
        ks = torch.broadcast_tensors(*self.candidate_slopes(l, u))
        mid = 0.5 * (l + u)
        if len(ks) * ks[0].numel() <= _STACK_MAX:  # every slope at once: (n_slopes, *shape)
            ks = torch.stack(ks)
            bl, bu = self._extremes(ks, l, u, vmax)
            vl = torch.nan_to_num(ks * mid + bl, nan=-math.inf)
            vu = torch.nan_to_num(ks * mid + bu, nan=math.inf)
            il, iu = vl.argmax(0, keepdim=True), vu.argmin(0, keepdim=True)
            kl, bbl = ks.gather(0, il)[0], bl.gather(0, il)[0]
            ku, bbu = ks.gather(0, iu)[0], bu.gather(0, iu)[0]
            return kl, bbl, ku, bbu
        best = None
        for k in ks:
            bl, bu = self._extremes(k, l, u, vmax)
            vl, vu = k * mid + bl, k * mid + bu
            if best is None:
                # a NaN here would never be replaced (NaN > x is false); later NaNs are never
                # taken for the same reason
                vl, vu = torch.nan_to_num(vl, nan=-math.inf), torch.nan_to_num(vu, nan=math.inf)
                kl, ku, bbl, bbu, best = k, k, bl, bu, (vl, vu)
                continue
            take_l, take_u = vl > best[0], vu < best[1]
            kl, bbl = torch.where(take_l, k, kl), torch.where(take_l, bl, bbl)
            ku, bbu = torch.where(take_u, k, ku), torch.where(take_u, bu, bbu)
            best = (torch.where(take_l, vl, best[0]), torch.where(take_u, vu, best[1]))
        return kl, bbl, ku, bbu


class Float32Rounding(Relaxation):
    """`v -> float32(v)`: round to the nearest float32, as NumPy does in Gymnasium's `step`.

    |fl32(v) - v| <= 2^-24 |v| (normal range) or 2^-150 (subnormal range), so the lines have
    slope 1 and offsets `2^-24 max|v| + 2^-149` (2^-24 max|v| is exact in float64, a power of
    two times a float; adding 2^-149 only rounds once the first term is far larger). Beyond
    float32's range the value is infinite: such intervals are refused.
    """

    name = "f32"

    def f(self, v: Tensor) -> Tensor:
        return v.to(torch.float32).to(v.dtype)

    def check(self, l, u):
        vmax = torch.maximum(l.abs(), u.abs())
        bad = ~(vmax < F32_OVERFLOW)  # also NaN
        if bool(bad.any()):
            i = tuple(bad.nonzero()[0].tolist())
            raise ValueError(
                f"f32: the interval [{float(l[i])}, {float(u[i])}] at index {i} reaches "
                f"{float(vmax[i])}, which rounds to float32 infinity (float32's largest finite "
                f"value is {float(torch.finfo(torch.float32).max)})"
            )

    def _pad(self, l, u):
        return _F32_UNIT * torch.maximum(l.abs(), u.abs()) + _F32_TINY

    def image(self, l, u):
        self.check(l, u)
        return widen(l, u, self._pad(l, u))

    def lines(self, l, u, slopes=None):
        self.check(l, u)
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
    # 1 - tanh(v)^2 = k  <=>  v = ±atanh(sqrt(1 - k)) = ±acosh(1 / sqrt(k)), for 0 < k <= 1.
    # Each form where it is well conditioned (relative error a few ulps of v): atanh for
    # k >= 1/2 (1 - k is exact there; acosh near 1 is not), acosh below (atanh(sqrt(1 - k))
    # loses the point once k < 1e-16: sqrt(1 - k) rounds to 1).
    kk = k.clamp(1e-300, 1.0)
    v = torch.where(kk >= 0.5, torch.atanh(torch.sqrt(1.0 - kk)), torch.acosh(1.0 / torch.sqrt(kk)))
    return [v, -v]


def _sigmoid_critical(k, l, u):
    # s (1 - s) = k  <=>  s = (1 - sqrt(1 - 4k)) / 2 = 2k / (1 + sqrt(1 - 4k)) (the small root,
    # written without cancellation), for 0 < k <= 1/4; v = logit(s) and, by symmetry, -v.
    kk = k.clamp(1e-300, 0.25)
    s = 2.0 * kk / (1.0 + torch.sqrt(1.0 - 4.0 * kk))
    v = torch.log(s) - torch.log1p(-s)
    return [v, -v]


RECIPROCAL_MIN = 2.0**-1015  # |v| below this: 1/v comes within 2^9 of float64's overflow


def _reciprocal_domain(l, u):
    bad = (l <= 0) & (u >= 0)
    if bool(bad.any()):
        i = bad.nonzero()[0].tolist()
        raise ValueError(
            f"division by an interval containing 0: [{float(l[tuple(i)])}, {float(u[tuple(i)])}]"
            f" at index {tuple(i)}"
        )
    near = torch.minimum(l.abs(), u.abs())
    bad = ~(near >= RECIPROCAL_MIN)  # also NaN
    if bool(bad.any()):
        i = tuple(bad.nonzero()[0].tolist())
        raise ValueError(
            f"reciprocal: the interval [{float(l[i])}, {float(u[i])}] at index {i} reaches "
            f"{float(near[i])}, whose reciprocal overflows float64 (|v| must be at least "
            f"2^-1015 = {RECIPROCAL_MIN:.3g})"
        )


SQUARE_MAX = 2.0**510  # |v| beyond this: v^2 (and k v) come within 2^4 of float64's overflow


def _square_domain(l, u):
    vmax = torch.maximum(l.abs(), u.abs())
    bad = ~(vmax <= SQUARE_MAX)  # also NaN
    if bool(bad.any()):
        i = tuple(bad.nonzero()[0].tolist())
        raise ValueError(
            f"square: the interval [{float(l[i])}, {float(u[i])}] at index {i} reaches "
            f"{float(vmax[i])}, whose square overflows float64 (|v| must be at most "
            f"2^510 = {SQUARE_MAX:.3g})"
        )


def _reciprocal_critical(k, l, u):
    # -1/v^2 = k  <=>  v = ±sqrt(-1/k) = ±1/sqrt(-k), only for k < 0. Beyond |v| = 1e150 the
    # slopes fall below 1e-300 in magnitude and -1/k overflows (clamping k there put the point
    # at 1e150, off the interval, and a convex side's line became its chord): 1/sqrt(-k) then,
    # which stays finite down to the least subnormal (k >= 0 gives a point far out, clamped
    # onto an end: one more candidate, harmless)
    neg = k.clamp(max=-(2.0**-1074))
    v = torch.where(neg < -1e-300, torch.sqrt(-1.0 / neg), 1.0 / torch.sqrt(-neg))
    return [v, -v]


def _kinks(*points):
    return lambda k, l, u: [torch.full_like(k, float(p)) for p in points]


def _sigmoid(v):
    return torch.sigmoid(v)


_TRIG_LIMIT = 2.0**50  # beyond this, one float64 ulp is 1/4 and a period is a few ulps

SIN = PointSlope(
    "sin", torch.sin, torch.cos, _sin_critical, -1.0, 1.0, curvature=1.0, limit=_TRIG_LIMIT
)
COS = PointSlope(
    "cos",
    torch.cos,
    lambda v: -torch.sin(v),
    _cos_critical,
    -1.0,
    1.0,
    curvature=1.0,
    limit=_TRIG_LIMIT,
)
# |tanh''| <= 0.77, |sigmoid''| <= 0.1; critical points for slopes >= 1e-300 lie within
# acosh(1e150) = 346.1 and logit(1e-300) = 690.8
TANH = PointSlope(
    "tanh",
    torch.tanh,
    lambda v: 1.0 - torch.tanh(v) ** 2,
    _tanh_critical,
    -1.0,
    1.0,
    curvature=1.0,
    crit_max=400.0,
)
SIGMOID = PointSlope(
    "sigmoid",
    _sigmoid,
    lambda v: _sigmoid(v) * (1.0 - _sigmoid(v)),
    _sigmoid_critical,
    0.0,
    1.0,
    curvature=1.0,
    crit_max=700.0,
)
RELU = PointSlope(
    "relu", torch.relu, lambda v: (v > 0).to(v.dtype), _kinks(0.0), 0.0, curvature=0.0
)
ABS = PointSlope("abs", torch.abs, torch.sign, _kinks(0.0), 0.0, curvature=0.0)
# the critical point k / 2 is exact
SQUARE = PointSlope(
    "square",
    torch.square,
    lambda v: 2.0 * v,
    lambda k, l, u: [0.5 * k],
    0.0,
    domain=_square_domain,
    curvature=0.0,
)
# The critical points ±sqrt(-1/k) are computed to a few ulps; there |f''| = 2/|v|^3, so the
# location term 16 EPS^2 / |v| is below EPS |h| (|h| = 2/|v| there): curvature 0.
RECIPROCAL = PointSlope(
    "reciprocal",
    torch.reciprocal,
    lambda v: -1.0 / v**2,
    _reciprocal_critical,
    domain=_reciprocal_domain,
    curvature=0.0,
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
        curvature=0.0,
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
        curvature=0.0,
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
