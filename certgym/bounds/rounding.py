"""Directed rounding for the bound engine: what makes a float64 bound hold for the exact reals.

Holds the constants of IEEE binary64 arithmetic (`EPS`, `UNIT`, `TINY`), the one-ulp outward
steps `down` and `up` (`torch.nextafter`), `widen` (shift a lower and an upper bound outward by
a pad that covers an error bound, with the shift's own rounding included), `gamma` (the classic
bound on the rounding error of an n-term dot product) and `split_edges`, the one formula that
cuts an interval into n cells whose end points are exact and shared.

The model (every function below relies on it): float64 `+ - * /` and `sqrt` round to nearest,
so `fl(x op y) = (x op y)(1 + d)` with `|d| <= UNIT = 2^-53`, plus an absolute error below
2^-1074 for a product or quotient that underflows (sums are exact there). Rounding is monotone:
`a <= b` implies `fl(a) <= fl(b)`. Hence for ONE correctly rounded operation,
`down(fl(x op y)) <= x op y <= up(fl(x op y))`: the nearest float is within half an ulp, and
`nextafter` moves a whole ulp. (Overflow is safe too: `down(+inf)` is the largest float, which
lies below any real that rounds to +inf.) Longer expressions use a pad `P >= E + UNIT |x|`
where E bounds the expression's error, so that `fl(x - P) <= x - E` (see `widen`).

`torch.nextafter` costs about as much as one addition; a pad costs two or three operations but
covers a whole expression, so the engine uses nextafter for single operations (sums and
products of the interval part) and pads for the offsets of linear bounds, whose error depends
on the coefficients (see `LinearBounds`).
"""

from __future__ import annotations

import math
import threading
from contextlib import contextmanager

import torch
from torch import Tensor

EPS = 2.0**-52  # float64 machine epsilon: the gap between 1 and the next float
UNIT = 2.0**-53  # unit roundoff: |fl(x) - x| <= UNIT |x| in the normal range
# Absolute floor of every pad: covers 2^74 underflowing products (2^-1075 each). It is a
# NORMAL float on purpose: arithmetic with subnormal operands takes a slow microcode path on
# x86 (about 10 ns instead of 0.3 ns per element), so no pad may ever be subnormal.
TINY = 2.0**-1000

_INF: dict = {}


def _inf(like: Tensor, sign: float) -> Tensor:
    key = (like.dtype, like.device, sign)
    t = _INF.get(key)
    if t is None:
        t = _INF[key] = torch.tensor(sign * math.inf, dtype=like.dtype, device=like.device)
    return t


class _Switch(threading.local):
    on = False  # per thread: bounds computed on another thread meanwhile keep their rounding


_NEAREST = _Switch()


@contextmanager
def nearest():
    """Within this block `down` and `up` return their argument: Interval arithmetic rounds to
    nearest. Only for a computation whose whole rounding error is then covered by one proved
    pad (the per-pixel inverse map of `certgym.perception.pixels._source_rect`): a pad there
    costs two operations per end point, one ulp per operation costs two per operation."""
    prev = _NEAREST.on
    _NEAREST.on = True
    try:
        yield
    finally:
        _NEAREST.on = prev


def down(x: Tensor) -> Tensor:
    """A float below x by about one ulp: a lower bound of the exact result of the ONE correctly
    rounded operation that produced x (or of any real within half an ulp of x).

    It is `nextafter(fl(x - TINY))`, which is at most `nextafter(x)` (rounding is monotone) and
    never subnormal: `nextafter(0)` alone would be 5e-324, and subnormal operands take x86's
    slow path in every later operation. (TINY = 2^-1000 is absorbed unless |x| < 2^-947.)"""
    if _NEAREST.on:
        return x
    t = x - TINY
    return torch.nextafter(t, _inf(x, -1.0), out=t)  # in place: one temporary, not two


def up(x: Tensor) -> Tensor:
    """A float above x by about one ulp (see `down`)."""
    if _NEAREST.on:
        return x
    t = x + TINY
    return torch.nextafter(t, _inf(x, 1.0), out=t)


def down_(x: Tensor) -> Tensor:
    """`down`, computed in place in x: for a fresh temporary that nothing else holds (on 10^6
    elements a fresh tensor costs about as much as the arithmetic itself, in page faults)."""
    if _NEAREST.on:
        return x
    return torch.nextafter(x.sub_(TINY), _inf(x, -1.0), out=x)


def up_(x: Tensor) -> Tensor:
    """`up`, computed in place in x (see `down_`)."""
    if _NEAREST.on:
        return x
    return torch.nextafter(x.add_(TINY), _inf(x, 1.0), out=x)


def gamma(n: int) -> float:
    """`n u / (1 - n u)`: the relative error bound of an n-term sum or dot product evaluated in
    any order (Higham, Accuracy and Stability of Numerical Algorithms, §3.1), rounded up."""
    nu = n * UNIT
    return nu / (1.0 - nu) * (1.0 + 4.0 * UNIT)


def widen(lo: Tensor, hi: Tensor, err) -> tuple[Tensor, Tensor]:
    """`down(lo - err), up(hi + err)`: at most `lo - err` and at least `hi + err` in exact
    arithmetic, for any float (or float tensor) `err >= 0` that bounds an error from above
    (the subtraction is one correctly rounded operation, so one ulp covers it)."""
    return down_(lo - err), up_(hi + err)  # (fresh differences: rounded in place)


def split_edges(lo: Tensor, hi: Tensor, n: int) -> Tensor:
    """End points of n cells cutting `[lo, hi]`, shape `lo.shape + (n + 1,)`.

    One monotone formula, `e_k = lo + (k / n) (hi - lo)`, with `e_0 = lo` and `e_n = hi`
    exactly. Cell k is `[e_k, e_{k+1}]`: neighbours share their end points, so the cells cover
    every real of `[lo, hi]`. Every operation in the formula is monotone in k (float rounding
    is monotone), and the result is clamped into `[lo, hi]` and made non-decreasing with a
    running maximum, so no rounding can open a gap or reverse two cells. Where `hi - lo`
    overflows, `lo (1 - k/n) + hi k/n` is used instead. Cells narrower than an ulp collapse to
    points, which is harmless (they still cover).

    Example:
        >>> split_edges(torch.tensor([0.0]), torch.tensor([1.0]), 4).tolist()
        [[0.0, 0.25, 0.5, 0.75, 1.0]]
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"split_edges: n must be a positive integer, got {n!r}")
    lo = torch.as_tensor(lo, dtype=torch.float64)
    hi = torch.as_tensor(hi, dtype=lo.dtype, device=lo.device)
    if lo.shape != hi.shape:
        raise ValueError(f"split_edges: lo has shape {tuple(lo.shape)}, hi {tuple(hi.shape)}")
    bad = ~(lo <= hi)  # also NaN
    if bool(bad.any()):
        i = tuple(bad.nonzero()[0].tolist())
        raise ValueError(
            f"split_edges: needs lo <= hi, got lo={float(lo[i])} and hi={float(hi[i])} at {i}"
        )
    t = torch.arange(n + 1, dtype=lo.dtype, device=lo.device) / n  # (n + 1,), t_0 = 0, t_n = 1
    l, h = lo[..., None], hi[..., None]
    e = l + t * (h - l)
    wide = ~torch.isfinite(h - l)
    if bool(wide.any()):
        e = torch.where(wide, l * (1.0 - t) + h * t, e)
    e = torch.minimum(torch.maximum(e, l), h)
    e[..., 0], e[..., n] = lo, hi
    return torch.cummax(e, -1).values
