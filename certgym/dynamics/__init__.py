"""Dynamics: the classic-control step functions, written once for tensors and bounds."""

from certgym.dynamics.classic import (
    SYSTEMS,
    System,
    acrobot_step,
    cartpole_step,
    get_system,
    pendulum_step,
)

__all__ = ["SYSTEMS", "System", "acrobot_step", "cartpole_step", "get_system", "pendulum_step"]
