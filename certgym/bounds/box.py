"""Boxes, the sets that every bound is over, and concretisation (DESIGN §2).

Holds `Box` (a batch of axis-aligned boxes Z = [z_lo, z_hi], one per cell, with the centre,
radius and magnitude terms every concretisation over it needs) and `concrete` (the min and max
of affine functions over a box, rounded outward); `LinearBounds` (`certgym.bounds.linear`) is
built on them.
"""

from __future__ import annotations

import torch
from torch import Tensor

from certgym.bounds.rounding import EPS, TINY

DTYPE = torch.float64


class Box:
    """A batch of boxes `lo <= z <= hi`, shape (B, d), in float64.

    Args:
        lo, hi: array-likes of shape (d,) or (B, d).
        names: optional names of the d variables (used in error messages and reports).

    Example:
        >>> Box([0.0, -1.0], [1.0, 1.0]).radius.tolist()
        [[0.5, 1.0]]
    """

    __slots__ = ("lo", "hi", "names", "centre", "radius", "floor", "_spread")

    def __init__(self, lo, hi, names: tuple[str, ...] | None = None, device=None):
        lo = torch.as_tensor(lo, dtype=DTYPE, device=device)
        hi = torch.as_tensor(hi, dtype=DTYPE, device=lo.device)
        if lo.ndim == 1:
            lo, hi = lo[None], hi[None]
        if lo.ndim != 2 or lo.shape != hi.shape:
            raise ValueError(
                f"Box: lo and hi must both have shape (d,) or (B, d); got {tuple(lo.shape)} "
                f"and {tuple(hi.shape)}"
            )
        if names is not None and len(names) != lo.shape[1]:
            raise ValueError(f"Box: {len(names)} names {names} for {lo.shape[1]} dimensions")
        for t, which in ((lo, "lower"), (hi, "upper")):
            bad = ~torch.isfinite(t)
            if bool(bad.any()):
                b, j = bad.nonzero()[0].tolist()
                raise ValueError(
                    f"Box: {which} bound of {self._name(names, j)} (cell {b}) is {float(t[b, j])}"
                    "; boxes must be finite"
                )
        inv = lo > hi
        if bool(inv.any()):
            b, j = inv.nonzero()[0].tolist()
            raise ValueError(
                f"Box: inverted interval for {self._name(names, j)} (cell {b}): "
                f"lo={float(lo[b, j])} > hi={float(hi[b, j])}"
            )
        # own copies: centre, radius and spread below are computed once (every bound over this
        # box is concretised with them), so a caller changing its tensors must not reach lo/hi
        self.lo, self.hi, self.names = lo.clone(), hi.clone(), names
        lo, hi = self.lo, self.hi
        # 0.5 lo + 0.5 hi cannot overflow; both are exact halvings unless subnormal, so the
        # centre and radius carry one rounding each, which `concrete`'s pad covers. Where a
        # halving can underflow (|lo| or |hi| below 2^-1020), the concretisation uses
        # radius + 2^-1021 (a normal float: subnormal operands are slow), which covers it.
        self.centre = 0.5 * lo + 0.5 * hi
        # (hi - lo overflows beyond 1.8e308 in width: the two halvings' difference then,
        # which equals the halved difference wherever no halving underflows)
        width = hi - lo
        self.radius = torch.where(torch.isfinite(width), 0.5 * width, 0.5 * hi - 0.5 * lo)
        spread = self.radius
        tiny = ((lo != 0) & (lo.abs() < 2.0**-1020)) | ((hi != 0) & (hi.abs() < 2.0**-1020))
        if bool(tiny.any()):
            spread = spread + 2.0**-1021
        self._spread = torch.stack([spread, self.centre.abs()], -1)  # (B, d, 2)
        # The absolute floor of every offset pad, per cell: a coefficient that underflows
        # (error up to 2^-1075) moves A z by up to 2^-1075 sum_j max|z_j|.
        self.floor = TINY * (1.0 + (self.centre.abs() + self.radius).sum(1))

    @staticmethod
    def _name(names, j):
        return f"dimension {j} ({names[j]!r})" if names else f"dimension {j}"

    @property
    def batch(self) -> int:
        return self.lo.shape[0]

    @property
    def dim(self) -> int:
        return self.lo.shape[1]

    @property
    def device(self):
        return self.lo.device

    def corners(self) -> Tensor:
        """All 2^d corners, shape (B, 2^d, d)."""
        d = self.dim
        bits = torch.arange(2**d, device=self.device)[:, None] >> torch.arange(
            d, device=self.device
        )
        pick = (bits & 1).to(torch.bool)  # (2^d, d)
        return torch.where(pick[None], self.hi[:, None], self.lo[:, None])

    def sample(
        self, n: int, generator: torch.Generator | None = None, corners: bool = True
    ) -> Tensor:
        """n points per box, shape (B, n, d): the corners first (if asked and n allows), then
        uniform samples."""
        pts = []
        if corners:
            pts.append(self.corners()[:, :n])
        rest = n - (pts[0].shape[1] if pts else 0)
        if rest > 0:
            u = torch.rand(self.batch, rest, self.dim, generator=generator, dtype=DTYPE)
            p = self.lo[:, None] + u.to(self.device) * (self.hi - self.lo)[:, None]
            pts.append(torch.minimum(torch.maximum(p, self.lo[:, None]), self.hi[:, None]))
        return torch.cat(pts, 1)

    def contains(self, z: Tensor, tol: float = 0.0) -> Tensor:
        """Whether points z of shape (B, n, d) lie in their boxes: (B, n) booleans."""
        return ((z >= self.lo[:, None] - tol) & (z <= self.hi[:, None] + tol)).all(-1)

    def __getitem__(self, key) -> Box:
        lo, hi = self.lo[key], self.hi[key]
        if lo.ndim == 1:
            lo, hi = lo[None], hi[None]
        return Box(lo, hi, self.names)

    def __repr__(self) -> str:
        return f"Box(batch={self.batch}, dim={self.dim})"


def _dot(A: Tensor, v: Tensor) -> Tensor:
    """`A @ v` per cell: A (B, ..., d), v (B, d) -> (B, ...). (A batched matmul: reducing a
    tiny last axis with `sum` is an order of magnitude slower.)"""
    B, d = v.shape
    return torch.bmm(A.reshape(B, -1, d), v.view(B, d, 1)).view(A.shape[:-1])


def _concrete(A: Tensor, b: Tensor, box: Box, scratch: bool = False):
    """`concrete` and the magnitude `M = |A| @ (|centre| + radius) + |b|` (>= max |A z| + |b|
    over the box, up to a relative (d + 3) UNIT). With `scratch`, A is a temporary that may be
    overwritten (by |A|)."""
    c = _dot(A, box.centre).add_(b)
    B, d = box.centre.shape
    # |A| @ radius (the half-range) and |A| @ |centre| in one product
    absA = A.abs_() if scratch else A.abs()
    sm = torch.bmm(absA.reshape(B, -1, d), box._spread)
    s, m = sm[..., 0].view(c.shape), sm[..., 1].view(c.shape)
    # M + 1e-300 / k (still an upper bound of the magnitude), so that k M covers the 1e-300
    M = (s + m).add_(b.abs_() if scratch else b.abs()).add_(1e-300 / ((d + 4.0) * EPS))
    # s + pad in one operation: its rounding (UNIT (s + pad)) is within the pad's slack
    s.add_(M, alpha=(d + 4.0) * EPS)
    # (in-place updates of fresh temporaries: on 10^6 elements a fresh tensor costs about as
    # much as the arithmetic, in page faults, and this runs for every LinearBounds)
    return c - s, c.add_(s), M


def concrete(A: Tensor, b: Tensor, box: Box) -> tuple[Tensor, Tensor]:
    """min and max over the box of `A @ z + b` (A: (B, ..., d)), rounded outward.

    The pad `(d + 4) EPS M + 1e-300` with `M = |A| @ (|centre| + radius) + |b|` covers, in
    units of UNIT = EPS / 2: the (d + 1)-term dot product `A @ centre + b` and the d-term
    `|A| @ radius` (gamma_{d+1} M, gamma_d M), the rounding of the box's centre and radius
    (one UNIT of m and s each), the sum `s + pad` (UNIT (s + pad)) and the final
    subtraction or addition (UNIT (M + pad)); together (2d + 5) UNIT M plus 2 UNIT pad, below
    the pad's (2d + 8) UNIT M. 1e-300 (added to M as 1e-300 / ((d + 4) EPS), so M stays an
    upper bound) covers underflowing products.
    """
    lo, hi, _ = _concrete(A, b, box)
    return lo, hi


def _at_centre(A: Tensor, b: Tensor, box: Box) -> Tensor:
    return _dot(A, box.centre) + b
