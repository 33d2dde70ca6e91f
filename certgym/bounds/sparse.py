"""ObservationBounds: bounds on a long feature vector of which only a few features vary.

Holds `ObservationBounds`, the interface between the perception stage (which produces it) and
CROWN (which consumes it): the features listed in `index` are bounded by LinearBounds, every
other feature is an exact constant; `dense()` expands it to LinearBounds over all features. It
lives in the bound engine so that `certgym.policy.crown` need not import the perception stage.
A 100 x 100 RGB observation has 30 000 features, of which the pixels that can change are a few
percent; when the first layer with weights is Linear, CROWN touches only their columns of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from certgym.bounds.linear import DTYPE, LinearBounds


@dataclass
class ObservationBounds:
    """Bounds on a flat observation of F features, sparse: features `index` (B, K) (F marks
    padding) are bounded by `bounds` (LinearBounds (B, K)); all others equal `base` (B, F)."""

    base: Tensor
    index: Tensor
    bounds: LinearBounds

    def __post_init__(self):
        B, F = self.base.shape
        idx = self.index
        if idx.ndim != 2 or idx.shape[0] != B or tuple(self.bounds.shape) != tuple(idx.shape):
            raise ValueError(
                f"ObservationBounds: index of shape {tuple(idx.shape)} and bounds of shape "
                f"{tuple(self.bounds.shape)} for a base of shape {(B, F)}; expected both (B, K)"
            )
        if not idx.numel():
            return
        if bool(((idx < 0) | (idx > F)).any()):
            raise ValueError(
                f"ObservationBounds: indices must lie in [0, {F}] ({F} marks padding), got "
                f"{int(idx.min())} to {int(idx.max())}"
            )
        # a feature bounded twice would enter CROWN's fused first layer twice
        srt = idx.sort(1).values
        dup = (srt[:, 1:] == srt[:, :-1]) & (srt[:, 1:] < F)
        if bool(dup.any()):
            b, k = dup.nonzero()[0].tolist()
            raise ValueError(
                f"ObservationBounds: feature {int(srt[b, k])} of cell {b} is listed twice; "
                "each feature may be bounded once"
            )

    @property
    def features(self) -> int:
        return self.base.shape[1]

    def dense(self) -> LinearBounds:
        """The same bounds over all F features, (B, F)."""
        B, F = self.base.shape
        d = self.bounds.box.dim
        b = self.bounds

        def put(vals, fill):  # fill (B, F, ...) <- vals (B, K, ...) at index; padding -> sink
            full = torch.cat([fill, torch.zeros_like(fill[:, :1])], 1)
            idx = self.index.reshape(self.index.shape + (1,) * (vals.ndim - 2)).expand_as(vals)
            return full.scatter(1, idx, vals)[:, :F]

        zA = torch.zeros(B, F, d, dtype=DTYPE, device=self.base.device)
        return LinearBounds(
            put(b.lA, zA),
            put(b.lb, self.base),
            put(b.uA, zA),
            put(b.ub, self.base),
            b.box,
            put(b.lo, self.base),
            put(b.hi, self.base),
        )
