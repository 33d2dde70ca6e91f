"""Sprite rasterisation: premultiplied RGBA texel grids painted from simple shapes.

Holds `Canvas` (a sprite under construction), its shapes (`rect`, `disc`, `capsule`) and
`as_sprite`, which validates and converts a user's array into the (4, H, W) float64
premultiplied layout every other part reads.

Coordinates are (x, y), x to the right and y down, and sizes (width, height), as everywhere in
`certgym.scene`: the texel in column x and row y has its centre at sprite point (x, y), and the
array is stored (4, height, width). A shape's coverage of a texel is the fraction of the unit
square around that centre inside the shape, estimated with an 8 x 8 supersampling grid
(anti-aliasing). Shapes are painted back to front with the premultiplied "over" operator, so
a sprite is exactly what a renderer would have drawn.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from certgym.bounds import DTYPE

_SS = 8  # supersamples per texel side


class Canvas:
    """A transparent sprite of `width` x `height` texels to paint shapes on.

    Args:
        width: texels along x (columns).
        height: texels along y (rows).

    Shapes take sprite points (x, y); the texel in column x and row y has its centre at (x, y).

    Example:
        >>> c = Canvas(width=4, height=3).rect(0.0, 0.0, 3.0, 2.0, (1.0, 0.0, 0.0))
        >>> c.size, tuple(c.sprite().shape)  # (width, height); stored (4, height, width)
        ((4, 3), (4, 3, 4))
    """

    def __init__(self, width: int, height: int):
        if not all(isinstance(n, (int, np.integer)) and n >= 1 for n in (width, height)):
            raise ValueError(f"Canvas: size must be positive integers, got {width!r} x {height!r}")
        self.width, self.height = int(width), int(height)
        self.rgba = np.zeros((4, self.height, self.width))
        o = (np.arange(_SS) + 0.5) / _SS - 0.5
        xs = np.arange(self.width)[:, None] + o[None, :]  # (W, SS)
        ys = np.arange(self.height)[:, None] + o[None, :]  # (H, SS)
        # (H, SS, W, SS) sample positions around each texel centre
        shape = (self.height, _SS, self.width, _SS)
        self._x = np.broadcast_to(xs[None, None], shape)
        self._y = np.broadcast_to(ys[:, :, None, None], shape)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in texels."""
        return self.width, self.height

    def _paint(self, inside: np.ndarray, colour) -> Canvas:
        cov = inside.mean(axis=(1, 3))  # (H, W) coverage in [0, 1]
        col = np.asarray(colour, dtype=float)
        if col.shape != (3,) or (col < 0).any() or (col > 1).any():
            raise ValueError(f"Canvas: colour must be 3 numbers in [0, 1], got {colour!r}")
        src = np.concatenate([col[:, None, None] * cov, cov[None]], 0)
        self.rgba = src + self.rgba * (1.0 - cov[None])
        return self

    def rect(self, x0: float, y0: float, x1: float, y1: float, colour) -> Canvas:
        """Axis-aligned rectangle [x0, x1] x [y0, y1] in sprite points (x, y), RGB colour."""
        return self._paint(
            (self._x >= x0) & (self._x <= x1) & (self._y >= y0) & (self._y <= y1), colour
        )

    def disc(self, cx: float, cy: float, r: float, colour) -> Canvas:
        """Disc of radius r around sprite point (cx, cy)."""
        return self._paint((self._x - cx) ** 2 + (self._y - cy) ** 2 <= r * r, colour)

    def capsule(self, x0, y0, x1, y1, r: float, colour) -> Canvas:
        """All points within r of the segment from sprite point (x0, y0) to (x1, y1)."""
        dx, dy = x1 - x0, y1 - y0
        n = dx * dx + dy * dy
        t = np.clip(((self._x - x0) * dx + (self._y - y0) * dy) / max(n, 1e-12), 0.0, 1.0)
        d2 = (self._x - x0 - t * dx) ** 2 + (self._y - y0 - t * dy) ** 2
        return self._paint(d2 <= r * r, colour)

    def sprite(self) -> Tensor:
        """The premultiplied RGBA texels, a (4, height, width) float64 tensor."""
        return torch.as_tensor(self.rgba, dtype=DTYPE)


def as_sprite(sprite, name: str = "entity", premultiplied: bool = True) -> Tensor:
    """Validate a sprite and return it as a (4, height, width) float64 premultiplied tensor.

    Accepts (4, height, width) or (height, width, 4) arrays with values in [0, 1]. A
    straight-alpha sprite (`premultiplied=False`) has its colour multiplied by alpha.
    """
    s = torch.as_tensor(
        np.asarray(sprite, dtype=np.float64) if not isinstance(sprite, Tensor) else sprite
    )
    s = s.to(DTYPE)
    shape = tuple(s.shape)
    if s.ndim == 3 and shape[0] == 4:
        pass
    elif s.ndim == 3 and shape[0] != 3 and shape[-1] == 4:
        s = s.permute(2, 0, 1)
    else:
        rgb = s.ndim == 3 and 3 in (shape[0], shape[-1])
        raise ValueError(
            f"Entity {name!r}: sprite must be RGBA with shape (4, H, W) or (H, W, 4), got "
            f"shape {shape}" + (" (no alpha channel)" if rgb else "")
        )
    s = s.clone(
        memory_format=torch.contiguous_format
    )  # the entity's own (the caller may edit theirs)
    if not bool(torch.isfinite(s).all()) or float(s.min()) < 0 or float(s.max()) > 1:
        bad = s[~(torch.isfinite(s) & (s >= 0) & (s <= 1))].reshape(-1)[0]
        raise ValueError(f"Entity {name!r}: sprite values must lie in [0, 1], got {float(bad)!r}")
    if not premultiplied:
        s = torch.cat([s[:3] * s[3:], s[3:]])
    elif bool((s[:3] > s[3:] + 1e-12).any()):
        raise ValueError(
            f"Entity {name!r}: premultiplied sprite has colour above alpha; pass "
            "premultiplied=False for straight alpha"
        )
    return s
