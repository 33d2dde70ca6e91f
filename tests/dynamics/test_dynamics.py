"""The step functions match Gymnasium's `step`, and their bounds are sound."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from certgym.bounds import DTYPE, Box, LinearBounds
from certgym.dynamics import SYSTEMS

RANGES = {  # states Gymnasium visits, and beyond
    "cartpole": ([-2.4, -3.0, -0.4, -3.5], [2.4, 3.0, 0.4, 3.5]),
    "pendulum": ([-4.0, -8.0], [4.0, 8.0]),
    "acrobot": (
        [-math.pi, -math.pi, -4 * math.pi, -9 * math.pi],
        [math.pi, math.pi, 4 * math.pi, 9 * math.pi],
    ),
}


def _action(name, rng):
    s = SYSTEMS[name]
    if s.action == "box":
        a = rng.uniform(-2.5, 2.5, 1).astype(np.float32)  # outside the limits too: the clip
        return a, float(a[0])
    a = int(rng.integers(len(s.inputs)))
    return a, s.inputs[a]


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_step_matches_gymnasium(name):
    """1000 random states and actions per environment: max abs difference <= 1e-9 (angles
    compared after unwrapping Gymnasium's)."""
    system = SYSTEMS[name]
    env = gym.make(system.gym_id).unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    lo, hi = RANGES[name]
    worst = 0.0
    for _ in range(1000):
        s = rng.uniform(lo, hi)
        a, u = _action(name, rng)
        env.state = s.copy()
        if hasattr(env, "steps_beyond_terminated"):
            env.steps_beyond_terminated = None
        env.step(a)
        ref = np.asarray(env.state, dtype=np.float64)
        ours = system.step(torch.tensor(s[None], dtype=DTYPE), torch.tensor([u], dtype=DTYPE))[
            0
        ].numpy()
        for k in system.wrapped_index:
            ref[k] += 2 * math.pi * round((ours[k] - ref[k]) / (2 * math.pi))
        worst = max(worst, float(np.abs(ours - ref).max()))
    assert worst <= 1e-9, worst


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_step_matches_gymnasium_along_trajectories(name):
    """Chained steps from Gymnasium's reset distribution stay within 1e-9 for 50 steps."""
    system = SYSTEMS[name]
    env = gym.make(system.gym_id).unwrapped
    rng = np.random.default_rng(2)
    for episode in range(5):
        env.reset(seed=episode)
        ours = torch.tensor(np.asarray(env.state, dtype=np.float64)[None])
        for _ in range(50):
            a, u = _action(name, rng)
            if hasattr(env, "steps_beyond_terminated"):
                env.steps_beyond_terminated = None
            env.step(a)
            ours = system.step(ours, torch.tensor([u], dtype=DTYPE))
            ref = np.asarray(env.state, dtype=np.float64)
            got = ours[0].numpy().copy()
            for k in system.wrapped_index:
                ref[k] += 2 * math.pi * round((got[k] - ref[k]) / (2 * math.pi))
            assert np.abs(got - ref).max() <= 1e-9


case = st.fixed_dictionaries(
    {
        "name": st.sampled_from(sorted(SYSTEMS)),
        "width": st.one_of(st.just(0.0), st.floats(0.0, 0.05), st.floats(0.0, 0.6)),
        "seed": st.integers(0, 2**31 - 1),
        "action": st.integers(0, 2),
    }
)


@settings(max_examples=60, deadline=None)
@given(c=case)
def test_step_bounds_sound(c):
    """Bounds of one step over a box of states (and an action interval for Pendulum), checked
    on 1000 samples with every corner."""
    system = SYSTEMS[c["name"]]
    g = torch.Generator().manual_seed(c["seed"])
    lo, hi = (torch.tensor(v, dtype=DTYPE) for v in RANGES[c["name"]])
    n = lo.shape[0]
    centre = lo + torch.rand(n, generator=g, dtype=DTYPE) * (hi - lo)
    half = c["width"] * (hi - lo) * torch.rand(n, generator=g, dtype=DTYPE) / 2
    if system.action == "box":  # the action is a box variable too
        ulo = -2.5 + 5.0 * float(torch.rand(1, generator=g))
        uw = c["width"] * 4.0 * float(torch.rand(1, generator=g))
        box = Box(
            torch.cat([centre - half, torch.tensor([ulo], dtype=DTYPE)]),
            torch.cat([centre + half, torch.tensor([ulo + uw], dtype=DTYPE)]),
        )
    else:
        box = Box(centre - half, centre + half)
    z = box.sample(1000 + 2**box.dim, generator=g)
    x = LinearBounds.variables(box)
    if system.action == "box":
        bounds = system.step(x[:, :n], x[:, n])
        value = system.step(z[0, :, :n], z[0, :, n])
    else:
        u = system.inputs[c["action"] % len(system.inputs)]
        bounds = system.step(x, u)
        value = system.step(z[0], torch.full((z.shape[1],), u, dtype=DTYPE))
    L, U = bounds.evaluate(z)
    assert (L[0] - value).max() <= 0 and (value - U[0]).max() <= 0
    assert (bounds.lower() <= value.amin(0)).all() and (value.amax(0) <= bounds.upper()).all()


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_step_bounds_tight_on_small_boxes(name):
    """On a small box the bound's width is within 10% of the sampled range (plus rounding)."""
    system = SYSTEMS[name]
    lo, hi = (torch.tensor(v, dtype=DTYPE) for v in RANGES[name])
    c = 0.5 * (lo + hi) + 0.1 * (hi - lo)
    box = Box(c - 0.01, c + 0.01)
    u = 0.5 if system.action == "box" else system.inputs[-1]
    b = system.step(LinearBounds.variables(box), u)
    z = box.sample(4000, generator=torch.Generator().manual_seed(0))
    v = system.step(z[0], torch.full((4000,), u, dtype=DTYPE))
    width = (b.upper() - b.lower())[0]
    sampled = v.amax(0) - v.amin(0)
    assert (width <= 1.1 * sampled + 1e-6).all(), (width, sampled)


def test_cartpole_batch_step_is_gymnasiums_step():
    """The sampled check steps CartPole through Gymnasium's vectorised env: the same states as
    CartPoleEnv.step, one by one, on random states and actions (terminal ones included), also
    with constants of the user's env (here a heavier pole and stronger gravity)."""
    from certgym.dynamics.classic import cartpole_step_batch

    system = SYSTEMS["cartpole"]
    assert system.step_batch is cartpole_step_batch
    rng = np.random.default_rng(3)
    lo, hi = RANGES["cartpole"]
    x = rng.uniform(np.array(lo) * 1.5, np.array(hi) * 1.5, (2000, 4))
    a = rng.integers(0, 2, 2000)
    for changed in ({}, {"gravity": 11.0, "masspole": 0.3}):
        env = gym.make("CartPole-v1").unwrapped
        env.reset(seed=0)
        for k, v in changed.items():
            setattr(env, k, v)
        env.total_mass = env.masspole + env.masscart
        env.polemass_length = env.masspole * env.length
        batch = cartpole_step_batch(env, x, a)
        for i in range(2000):
            system.set_state(env, x[i])
            env.step(int(a[i]))
            assert np.abs(np.asarray(env.state) - batch[i]).max() <= 1e-12, (changed, i)


def test_pendulum_batch_step_is_gymnasiums_step():
    """The sampled check steps Pendulum through Gymnasium's own `PendulumEnv.step` on all
    states at once: bit for bit what one call per state gives, on random states (past the
    velocity clip and beyond one turn) and float32 actions (past the torque clip), also for
    an env made with another gravity."""
    from certgym.dynamics.classic import pendulum_step_batch

    system = SYSTEMS["pendulum"]
    assert system.step_batch is pendulum_step_batch
    rng = np.random.default_rng(4)
    x = np.column_stack([rng.uniform(-12.0, 12.0, 2000), rng.uniform(-9.0, 9.0, 2000)])
    u = rng.uniform(-3.0, 3.0, (2000, 1)).astype(np.float32)
    for kwargs in ({}, {"g": 9.81}):
        batch = pendulum_step_batch(gym.make("Pendulum-v1", **kwargs).unwrapped, x, u)
        env = gym.make("Pendulum-v1", **kwargs).unwrapped
        env.reset(seed=0)
        for i in range(2000):
            system.set_state(env, x[i])
            env.step(u[i])
            assert (np.asarray(env.state) == batch[i]).all(), (kwargs, i)


def test_batch_steps_decline_envs_they_do_not_reproduce():
    """A subclass may step otherwise: the batch steps return None for it, and the sampled
    check then steps it one state at a time."""
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv
    from gymnasium.envs.classic_control.pendulum import PendulumEnv

    class Cart(CartPoleEnv):
        pass

    class Pend(PendulumEnv):
        pass

    assert SYSTEMS["cartpole"].step_batch(Cart(), np.zeros((3, 4)), np.zeros(3, int)) is None
    assert SYSTEMS["pendulum"].step_batch(Pend(), np.zeros((3, 2)), np.zeros((3, 1))) is None
