"""Step functions of CartPole-v1, Pendulum-v1 and Acrobot-v1, written once (DESIGN §3.5).

Holds `cartpole_step`, `pendulum_step`, `acrobot_step`, the first two's `*_step_batch`
(Gymnasium's own step code on many states at once, for the sampled check), the `System` of
each environment (`SYSTEMS`: state names, action kind, how a discrete action maps to the
dynamics' input, which angles Gymnasium wraps, the velocity limits) and `get_system`. Every
step function uses only `certgym.bounds.ops` and arithmetic, so the same code steps tensors
(simulation, the tests against Gymnasium) and LinearBounds (verification). States are
(B, n_x) and inputs (B,); angles are not wrapped (images and dynamics are 2 pi periodic in
them), so compare with Gymnasium after unwrapping.

Each function mirrors Gymnasium 1.x's `step` (constants, integrator, clips). Two places are
rearranged algebraically, exactly, for tighter bounds; the tests check the match to 1e-9:
- Acrobot: (m2 lc2^2 + I2 - d2^2 / d1) is det(M) / d1 with det(M) = P (R - P) - Q^2 cos^2(theta2)
  in the mass-matrix terms below, so theta2's acceleration needs no division by d1 at all.
- Pendulum: NumPy computes `3.0 / (m l^2) * u` in float32 (u is the float32 action), which
  `ops.f32` reproduces (and bounds, by one float32 rounding).
"""

from __future__ import annotations

import math
import threading

from certgym.bounds import ops
from certgym.dynamics.system import System

# ---------------------------------------------------------------------------- CartPole-v1
CP_GRAVITY = 9.8
CP_MASSCART = 1.0
CP_MASSPOLE = 0.1
CP_TOTAL_MASS = CP_MASSPOLE + CP_MASSCART
CP_LENGTH = 0.5  # half the pole's length
CP_POLEMASS_LENGTH = CP_MASSPOLE * CP_LENGTH
CP_FORCE_MAG = 10.0
CP_TAU = 0.02


def cartpole_step(x, force):
    """One Euler step of CartPole-v1 (`kinematics_integrator == "euler"`); force = ±10."""
    pos, vel, theta, theta_dot = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    costheta = ops.cos(theta)
    sintheta = ops.sin(theta)
    temp = (force + CP_POLEMASS_LENGTH * ops.square(theta_dot) * sintheta) / CP_TOTAL_MASS
    thetaacc = (CP_GRAVITY * sintheta - costheta * temp) / (
        CP_LENGTH * (4.0 / 3.0 - CP_MASSPOLE * ops.square(costheta) / CP_TOTAL_MASS)
    )
    xacc = temp - CP_POLEMASS_LENGTH * thetaacc * costheta / CP_TOTAL_MASS
    return ops.stack(
        [
            pos + CP_TAU * vel,
            vel + CP_TAU * xacc,
            theta + CP_TAU * theta_dot,
            theta_dot + CP_TAU * thetaacc,
        ],
        -1,
    )


# CartPoleEnv's physical constants, which CartPoleVectorEnv's step reads under the same names
_CARTPOLE_CONSTANTS = (
    "gravity", "masscart", "masspole", "total_mass", "length", "polemass_length",
    "force_mag", "tau", "kinematics_integrator", "theta_threshold_radians", "x_threshold",
)  # fmt: skip


def cartpole_step_batch(env, states, actions):
    """Gymnasium's own vectorised CartPole-v1 step (`CartPoleVectorEnv`, the same formulas as
    `CartPoleEnv.step`) for N states at once: (N, 4) states, (N,) actions -> (N, 4), with the
    physical constants of `env` (the sampled check's copy of the wrapper's inner env). None
    when `env` is not a `CartPoleEnv` itself (a subclass may step otherwise)."""
    import numpy as np
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv, CartPoleVectorEnv

    if type(env) is not CartPoleEnv:
        return None
    states = np.asarray(states, dtype=np.float64)
    n = states.shape[0]
    cache = _CARTPOLE_VEC.__dict__  # this thread's vectorised envs, by size
    vec = cache.get(n)
    if vec is None:
        vec = cache[n] = CartPoleVectorEnv(num_envs=n)
        vec.reset(seed=0)
    for name in _CARTPOLE_CONSTANTS:
        setattr(vec, name, getattr(env, name))
    vec.state = states.T.copy()
    vec.steps[:] = 0
    vec.prev_done[:] = False  # no autoreset: every state is stepped
    vec.step(np.asarray(actions, dtype=np.int64).reshape(n))
    return np.asarray(vec.state, dtype=np.float64).T.copy()


_CARTPOLE_VEC = threading.local()  # each thread steps its own (the sampled check's groups)


# ---------------------------------------------------------------------------- Pendulum-v1
PD_MAX_SPEED = 8.0
PD_MAX_TORQUE = 2.0
PD_DT = 0.05
PD_G = 10.0
PD_M = 1.0
PD_L = 1.0


def pendulum_step(x, u):
    """One semi-implicit step of Pendulum-v1: clip the torque, update the velocity (clipped to
    ±8), then the angle with the new velocity."""
    th, thdot = x[:, 0], x[:, 1]
    u = ops.clamp(u, -PD_MAX_TORQUE, PD_MAX_TORQUE)
    torque = ops.f32(3.0 / (PD_M * PD_L**2) * u)  # float32 in NumPy: u is a float32 action
    newthdot = thdot + (3 * PD_G / (2 * PD_L) * ops.sin(th) + torque) * PD_DT
    newthdot = ops.clamp(newthdot, -PD_MAX_SPEED, PD_MAX_SPEED)
    newth = th + newthdot * PD_DT
    return ops.stack([newth, newthdot], -1)


def pendulum_step_batch(env, states, actions):
    """Gymnasium's own `PendulumEnv.step`, of `env` (the sampled check's copy of the wrapper's
    inner env, with its own constants), for N states at once: (N, 2) states, (N, 1) actions
    -> (N, 2). Its code is elementwise NumPy (unpack the state, clip, `np.sin`, clip), so it
    runs unchanged on a (2, N) state and a (1, N) action, and gives every state what one call
    per state gives, bit for bit (tests/dynamics). None when `env` is not a `PendulumEnv`
    itself (a subclass may step otherwise)."""
    import numpy as np
    from gymnasium.envs.classic_control.pendulum import PendulumEnv

    if type(env) is not PendulumEnv:
        return None
    states = np.asarray(states, dtype=np.float64)
    n = states.shape[0]
    env.state = states.T.copy()
    # one row of N actions, in the policy's dtype (float32): `np.clip(u, ...)[0]` is then
    # the N torques, as it is the one torque of a (1,) action
    env.step(np.asarray(actions).reshape(n, -1).T)
    return np.asarray(env.state, dtype=np.float64).T.copy()


# ---------------------------------------------------------------------------- Acrobot-v1
AC_DT = 0.2
AC_L1 = 1.0
AC_M1 = 1.0
AC_M2 = 1.0
AC_LC1 = 0.5
AC_LC2 = 0.5
AC_I1 = 1.0
AC_I2 = 1.0
AC_G = 9.8
AC_MAX_VEL_1 = 4 * math.pi
AC_MAX_VEL_2 = 9 * math.pi
# mass-matrix terms: d1 = R + 2 Q cos(theta2), d2 = P + Q cos(theta2)
AC_P = AC_M2 * AC_LC2**2 + AC_I2
AC_Q = AC_M2 * AC_L1 * AC_LC2
AC_R = AC_M1 * AC_LC1**2 + AC_M2 * (AC_L1**2 + AC_LC2**2) + AC_I1 + AC_I2


def _acrobot_dsdt(theta1, theta2, dtheta1, dtheta2, a):
    """Gymnasium's `_dsdt` ("book" dynamics)."""
    c2, s2 = ops.cos(theta2), ops.sin(theta2)
    d1 = (
        AC_M1 * AC_LC1**2 + AC_M2 * (AC_L1**2 + AC_LC2**2 + 2 * AC_L1 * AC_LC2 * c2) + AC_I1 + AC_I2
    )
    d2 = AC_M2 * (AC_LC2**2 + AC_L1 * AC_LC2 * c2) + AC_I2
    phi2 = AC_M2 * AC_LC2 * AC_G * ops.cos(theta1 + theta2 - math.pi / 2.0)
    phi1 = (
        -AC_M2 * AC_L1 * AC_LC2 * ops.square(dtheta2) * s2
        - 2 * AC_M2 * AC_L1 * AC_LC2 * dtheta2 * dtheta1 * s2
        + (AC_M1 * AC_LC1 + AC_M2 * AC_L1) * AC_G * ops.cos(theta1 - math.pi / 2)
        + phi2
    )
    # ddtheta2 = (a + d2/d1 phi1 - m2 l1 lc2 dtheta1^2 s2 - phi2) / (m2 lc2^2 + I2 - d2^2/d1)
    #          = (d1 (a - Q dtheta1^2 s2 - phi2) + d2 phi1) / det,  det = d1 P - d2^2
    det = AC_P * (AC_R - AC_P) - AC_Q**2 * ops.square(c2)
    ddtheta2 = (d1 * (a - AC_Q * ops.square(dtheta1) * s2 - phi2) + d2 * phi1) / det
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return dtheta1, dtheta2, ddtheta1, ddtheta2


def acrobot_step(x, torque):
    """One RK4 step of Acrobot-v1 (dt = 0.2), then the velocity clips; torque in {-1, 0, 1}."""
    y0 = (x[:, 0], x[:, 1], x[:, 2], x[:, 3])
    dt = AC_DT
    dt2 = dt / 2.0
    k1 = _acrobot_dsdt(*y0, torque)
    k2 = _acrobot_dsdt(*(y + dt2 * k for y, k in zip(y0, k1, strict=True)), torque)
    k3 = _acrobot_dsdt(*(y + dt2 * k for y, k in zip(y0, k2, strict=True)), torque)
    k4 = _acrobot_dsdt(*(y + dt * k for y, k in zip(y0, k3, strict=True)), torque)
    y1 = [
        y + dt / 6.0 * (a + 2 * b + 2 * c + d)
        for y, a, b, c, d in zip(y0, k1, k2, k3, k4, strict=True)
    ]
    y1[2] = ops.clamp(y1[2], -AC_MAX_VEL_1, AC_MAX_VEL_1)
    y1[3] = ops.clamp(y1[3], -AC_MAX_VEL_2, AC_MAX_VEL_2)
    return ops.stack(y1, -1)


# ---------------------------------------------------------------------------- systems

SYSTEMS = {
    "cartpole": System(
        name="cartpole",
        gym_id="CartPole-v1",
        state_names=("x", "x_dot", "theta", "theta_dot"),
        step=cartpole_step,
        action="discrete",
        inputs=(-CP_FORCE_MAG, CP_FORCE_MAG),
        step_batch=cartpole_step_batch,
    ),
    "pendulum": System(
        name="pendulum",
        gym_id="Pendulum-v1",
        state_names=("theta", "theta_dot"),
        step=pendulum_step,
        action="box",
        limits={"theta_dot": (-PD_MAX_SPEED, PD_MAX_SPEED)},
        step_batch=pendulum_step_batch,
    ),
    "acrobot": System(
        name="acrobot",
        gym_id="Acrobot-v1",
        state_names=("theta1", "theta2", "dtheta1", "dtheta2"),
        step=acrobot_step,
        action="discrete",
        inputs=(-1.0, 0.0, 1.0),
        wrapped=("theta1", "theta2"),
        limits={"dtheta1": (-AC_MAX_VEL_1, AC_MAX_VEL_1), "dtheta2": (-AC_MAX_VEL_2, AC_MAX_VEL_2)},
    ),
}


def get_system(name: str) -> System:
    """The `System` of a built-in environment, by name or Gymnasium id."""
    from certgym.scene.builtin import canonical_name

    return SYSTEMS[canonical_name(name)]
