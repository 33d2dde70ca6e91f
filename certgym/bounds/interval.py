"""Interval: elementwise `[lo, hi]` bounds with interval arithmetic (IBP).

Holds `Interval`, the plain-interval counterpart of `LinearBounds`. It is what the pixel-bound
stage evaluates pose maps and inverse transforms on, per grid cell, and what CROWN compares
against. Arithmetic is inclusion-isotone: a narrower input never gives a wider output.
"""

from __future__ import annotations

import numbers

import numpy as np
import torch
from torch import Tensor

from certgym.bounds.relax import Relaxation, get_relaxation
from certgym.bounds.rounding import down_, up_

_CONSTANTS = (Tensor, numbers.Real, np.ndarray, np.generic)


def _tensor(v, like: Tensor) -> Tensor:
    return torch.as_tensor(v, dtype=like.dtype, device=like.device)


class Interval:
    """Elementwise bounds `lo <= v <= hi` (float64 tensors of one shape).

    Example:
        >>> import torch
        >>> x = Interval(torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
        >>> y = x * x - x  # each end rounded one ulp outward
        >>> y.lo.item(), y.hi.item()
        (-1.0000000000000002, 1.0000000000000004)
    """

    __slots__ = ("lo", "hi")

    def __init__(self, lo: Tensor, hi: Tensor):
        if lo.shape != hi.shape:
            raise ValueError(f"Interval: lo has shape {tuple(lo.shape)}, hi {tuple(hi.shape)}")
        self.lo, self.hi = lo, hi

    def _checked(self, what: str) -> Interval:
        """self, refused if an end is NaN: an infinite end (an overflow, which is sound)
        times 0 or plus the other infinity has no value, and no bound holds with it."""
        bad = torch.isnan(self.lo) | torch.isnan(self.hi)
        if bool(bad.any()):
            i = tuple(bad.nonzero()[0].tolist())
            raise ValueError(
                f"Interval: {what} at index {i} is not a number (an end of an operand is "
                "infinite: an earlier operation overflowed float64, or was given NaN)"
            )
        return self

    @classmethod
    def point(cls, v: Tensor) -> Interval:
        return cls(v, v)

    @property
    def shape(self):
        return self.lo.shape

    @property
    def mid(self) -> Tensor:
        return 0.5 * (self.lo + self.hi)

    @property
    def width(self) -> Tensor:
        return self.hi - self.lo

    def __getitem__(self, key) -> Interval:
        return Interval(self.lo[key], self.hi[key])

    def reshape(self, *shape) -> Interval:
        return Interval(self.lo.reshape(*shape), self.hi.reshape(*shape))

    def unsqueeze(self, dim: int) -> Interval:
        return Interval(self.lo.unsqueeze(dim), self.hi.unsqueeze(dim))

    def expand(self, *shape) -> Interval:
        return Interval(self.lo.expand(*shape), self.hi.expand(*shape))

    def __neg__(self) -> Interval:
        return Interval(-self.hi, -self.lo)

    def __add__(self, other) -> Interval:
        if isinstance(other, Interval):
            return Interval(down_(self.lo + other.lo), up_(self.hi + other.hi))._checked("a sum")
        if not isinstance(other, _CONSTANTS):
            return NotImplemented
        c = _tensor(other, self.lo)
        return Interval(down_(self.lo + c), up_(self.hi + c))._checked("a sum")

    __radd__ = __add__

    def __sub__(self, other) -> Interval:
        if not isinstance(other, (Interval,) + _CONSTANTS):
            return NotImplemented
        return self + (-other)

    def __rsub__(self, other) -> Interval:
        if not isinstance(other, _CONSTANTS):
            return NotImplemented
        return (-self) + other

    def __mul__(self, other) -> Interval:
        if isinstance(other, Interval):
            a, b = self.lo * other.lo, self.lo * other.hi
            c, d = self.hi * other.lo, self.hi * other.hi
            lo = torch.minimum(torch.minimum(a, b), torch.minimum(c, d))
            hi = torch.maximum(torch.maximum(a, b), torch.maximum(c, d))
            return Interval(down_(lo), up_(hi))._checked("a product")
        if not isinstance(other, _CONSTANTS):
            return NotImplemented
        c = _tensor(other, self.lo)
        a, b = self.lo * c, self.hi * c
        return Interval(down_(torch.minimum(a, b)), up_(torch.maximum(a, b)))._checked("a product")

    __rmul__ = __mul__

    def __truediv__(self, other) -> Interval:
        if isinstance(other, Interval):
            return self * other.apply(get_relaxation("reciprocal"))
        if not isinstance(other, _CONSTANTS):
            return NotImplemented
        c = _tensor(other, self.lo)
        if bool((c == 0).any()):
            raise ValueError("Interval: division by the constant 0")
        a, b = self.lo / c, self.hi / c  # true quotients (not products with fl(1 / c))
        return Interval(down_(torch.minimum(a, b)), up_(torch.maximum(a, b)))

    def __rtruediv__(self, other) -> Interval:
        if not isinstance(other, _CONSTANTS):
            return NotImplemented
        return self.apply(get_relaxation("reciprocal")) * other

    def __pow__(self, n) -> Interval:
        if n != 2:
            raise ValueError(f"Interval: only the power 2 is supported, got {n!r}")
        return self.apply(get_relaxation("square"))

    def apply(self, op: Relaxation) -> Interval:
        lo, hi = op.image(self.lo, self.hi)
        return Interval(lo, hi)._checked(f"{op.name}'s image")

    def contains(self, v: Tensor, tol: float = 0.0) -> Tensor:
        return (v >= self.lo - tol) & (v <= self.hi + tol)

    @staticmethod
    def stack(items, dim: int = 0) -> Interval:
        return Interval(
            torch.stack([i.lo for i in items], dim), torch.stack([i.hi for i in items], dim)
        )

    def __repr__(self) -> str:
        return f"Interval(shape={tuple(self.shape)})"
