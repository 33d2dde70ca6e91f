"""Policy bounds: CROWN through actors from linear observation bounds, and SB3 extraction.

`extract_actor(model)` gives the plain torch module `model.predict(deterministic=True)`
computes; `Network(module, input_shape)` prepares it; `crown(net, obs_bounds, C)` bounds its
outputs as LinearBounds in the box variables.
"""

from certgym.policy.crown import CrownConfig, crown, ibp
from certgym.policy.layers import LAYERS, Affine, Clamp, Network, Op, register_layer
from certgym.policy.sb3 import (
    NET_ARCH,
    CenteredExtractor,
    action_kind,
    centering,
    extract_actor,
    policy_kwargs,
    ship_model,
)

__all__ = [
    "LAYERS",
    "NET_ARCH",
    "Affine",
    "CenteredExtractor",
    "Clamp",
    "CrownConfig",
    "Network",
    "Op",
    "action_kind",
    "centering",
    "crown",
    "extract_actor",
    "ibp",
    "policy_kwargs",
    "register_layer",
    "ship_model",
]
