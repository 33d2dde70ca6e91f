"""Dynamics: the `System` type, and the classic-control step functions written once for
tensors and bounds."""

from certgym.dynamics.classic import (
    SYSTEMS,
    acrobot_step,
    cartpole_step,
    get_system,
    pendulum_step,
)
from certgym.dynamics.system import System

__all__ = ["SYSTEMS", "System", "acrobot_step", "cartpole_step", "get_system", "pendulum_step"]
