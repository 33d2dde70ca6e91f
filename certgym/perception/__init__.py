"""Perception bounds: sound pixel-wise linear bounds per entity and on the blended observation.

`observation_bounds(scene, box, mode)` bounds the rendered image over a box of states (and
nuisance); `flat_observation` turns that into bounds on the wrapper's flat observation vector.
"""

from certgym.perception.observation import (
    OBSERVATION_MODES,
    ImageBounds,
    ObservationBounds,
    flat_observation,
    observation_bounds,
)

__all__ = [
    "OBSERVATION_MODES",
    "ImageBounds",
    "ObservationBounds",
    "flat_observation",
    "observation_bounds",
]
