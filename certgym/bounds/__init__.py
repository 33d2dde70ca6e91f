"""The bound engine: boxes, LinearBounds, Intervals, sparse ObservationBounds, the relaxation
table and the ops namespace.

Everything above this package (pixel bounds, blending, CROWN, dynamics, reach) is built from
these pieces; see DESIGN §2 for the representation and `relax.py` for the relaxation recipe.
"""

from certgym.bounds import ops
from certgym.bounds.box import DTYPE, Box, concrete
from certgym.bounds.interval import Interval
from certgym.bounds.linear import LinearBounds
from certgym.bounds.relax import (
    RELAXATIONS,
    PointSlope,
    Relaxation,
    get_relaxation,
    register_relaxation,
)
from certgym.bounds.rounding import split_edges, widen
from certgym.bounds.sparse import ObservationBounds

__all__ = [
    "DTYPE",
    "RELAXATIONS",
    "Box",
    "Interval",
    "LinearBounds",
    "ObservationBounds",
    "PointSlope",
    "Relaxation",
    "concrete",
    "get_relaxation",
    "ops",
    "register_relaxation",
    "split_edges",
    "widen",
]
