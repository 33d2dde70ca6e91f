"""The piecewise and two-argument ops (issue 12 part 2): `where` with conditions, `clip`,
`minimum` and `maximum` between bounded values.

On tensors they must equal NumPy exactly; on Intervals and LinearBounds they must contain
every value the function takes over the box, at tolerance 0, sampled at the corners, inside,
and on both sides of (and exactly at) every switch.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import (
    assert_within,
    exact_evaluate,
    random_affine,
    random_box,
    sample_box,
    sample_inside,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from certgym.bounds import DTYPE, Box, Interval, LinearBounds, ops

N_POINTS = 600

case = st.fixed_dictionaries(
    {
        "d": st.integers(1, 4),
        "width": st.one_of(st.just(0.0), st.floats(0.0, 1e-6), st.floats(0.0, 6.0)),
        "shift": st.floats(-1.5, 1.5),
        "seed": st.integers(0, 2**31 - 1),
    }
)


def _values(x, z, g):
    return sample_inside(x, z, g)


def _check(bounds: LinearBounds, z, value, what):
    lo, hi = bounds.evaluate(z)
    assert_within(value, lo, hi, what=f"{what} (linear bounds)")
    assert_within(
        value,
        bounds.lower()[:, None].expand_as(value),
        bounds.upper()[:, None].expand_as(value),
        what=f"{what} (interval)",
    )


def _inputs(c, n=8):
    g = torch.Generator().manual_seed(c["seed"])
    box = random_box(c["d"], g, c["width"])
    x = random_affine(box, n, g)
    y = random_affine(box, n, g, offset=c["shift"])
    a = random_affine(box, n, g, offset=2.0)
    b = random_affine(box, n, g, offset=-2.0)
    z = sample_box(box, N_POINTS, g)
    vals = [_values(t, z, g) for t in (x, y, a, b)]
    # samples exactly at the switch x = y, wherever x's value is also a value of y there
    ylo, yhi = exact_evaluate(y, z)
    tie = (vals[0] >= ylo) & (vals[0] <= yhi)
    tie[:, 1::2] = False
    vals[1] = torch.where(tie, vals[0], vals[1])
    return box, (x, y, a, b), z, vals, g


COMPARE = {
    "less": (ops.less, torch.lt),
    "less_equal": (ops.less_equal, torch.le),
    "greater": (ops.greater, torch.gt),
    "greater_equal": (ops.greater_equal, torch.ge),
}


@pytest.mark.parametrize("name", sorted(COMPARE))
@settings(max_examples=25, deadline=None)
@given(c=case)
def test_where_sound_on_linear_bounds(name, c):
    box, (x, y, a, b), z, (vx, vy, va, vb), _ = _inputs(c)
    cmp, tcmp = COMPARE[name]
    out = ops.where(cmp(x, y), a, b)
    _check(out, z, torch.where(tcmp(vx, vy), va, vb), f"where({name})")
    # a constant threshold, constant branches, and combined conditions
    t = float(x.lo.mean()) if c["width"] else 0.0
    out = ops.where(cmp(x, t) & ops.less(y, 0.5), 0.0, a)
    _check(out, z, torch.where(tcmp(vx, t) & (vy < 0.5), 0.0, va), f"where({name}) &")
    out = ops.where(~cmp(x, t) | ops.greater(y, a), b, 1.5)
    _check(out, z, torch.where(~tcmp(vx, t) | (vy > va), vb, 1.5), f"where({name}) |~")


@settings(max_examples=25, deadline=None)
@given(c=case)
def test_minimum_maximum_clip_sound_on_linear_bounds(c):
    box, (x, y, a, b), z, (vx, vy, va, vb), _ = _inputs(c)
    _check(ops.minimum(x, y), z, torch.minimum(vx, vy), "minimum")
    _check(ops.maximum(x, y), z, torch.maximum(vx, vy), "maximum")
    _check(ops.minimum(x, 0.3), z, torch.clamp(vx, max=0.3), "minimum with a constant")
    _check(ops.maximum(0.3, y), z, torch.clamp(vy, min=0.3), "maximum, constant first")
    lo_, hi_ = b, a  # b is around -2, a around +2; they may cross
    _check(ops.clip(x, lo_, hi_), z, torch.minimum(torch.maximum(vx, vb), va), "clip")
    _check(ops.clip(x, -0.2, hi_), z, torch.minimum(torch.clamp(vx, min=-0.2), va), "clip")
    _check(ops.clip(y, lo_, None), z, torch.maximum(vy, vb), "clip, lower only")


@settings(max_examples=25, deadline=None)
@given(c=case)
def test_ops_sound_on_intervals(c):
    box, (x, y, a, b), z, (vx, vy, va, vb), _ = _inputs(c)
    ix, iy, ia, ib = (t.interval() for t in (x, y, a, b))

    def within(iv, value, what):
        assert_within(
            value, iv.lo[:, None].expand_as(value), iv.hi[:, None].expand_as(value), what=what
        )

    within(ops.where(ops.less(ix, iy), ia, ib), torch.where(vx < vy, va, vb), "where")
    within(ops.where(ops.less_equal(ix, 0.0), 0.0, ia), torch.where(vx <= 0, 0.0, va), "where 0")
    within(ops.minimum(ix, iy), torch.minimum(vx, vy), "minimum")
    within(ops.maximum(ix, iy), torch.maximum(vx, vy), "maximum")
    within(ops.clip(ix, ib, ia), torch.minimum(torch.maximum(vx, vb), va), "clip")


def test_decided_conditions_give_the_branch_exactly():
    box = Box([0.0, 5.0], [1.0, 6.0])
    z = LinearBounds.variables(box)
    x, y = z[:, 0], z[:, 1]
    out = ops.where(ops.less(x, y), x * 2.0, y)  # always true: x <= 1 < 5 <= y
    ref = x * 2.0
    assert torch.equal(out.lb, ref.lb) and torch.equal(out.ub, ref.ub)
    out = ops.where(ops.greater(x, y), x * 2.0, y)  # never
    assert torch.equal(out.lA, y.lA) and torch.equal(out.lo, y.lo)
    # correlated operands: x - (x + 1) < 0 is decided through the linear part
    c = ops.less(x, x + 1.0)
    assert bool(c.always.all())


# ------------------------------------------------------------------------------ tensors


@pytest.mark.parametrize("seed", range(3))
def test_tensor_results_equal_numpy_exactly(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=200)
    y = rng.normal(size=200)
    y[::5] = x[::5]  # ties at the switch
    lo, hi = -np.abs(rng.normal(size=200)), np.abs(rng.normal(size=200))
    hi[::9] = lo[::9] - 0.1  # lo > hi: NumPy gives hi
    tx, ty, tlo, thi = (torch.as_tensor(v) for v in (x, y, lo, hi))
    assert np.array_equal(ops.minimum(tx, ty).numpy(), np.minimum(x, y))
    assert np.array_equal(ops.maximum(tx, ty).numpy(), np.maximum(x, y))
    assert np.array_equal(ops.clip(tx, tlo, thi).numpy(), np.clip(x, lo, hi))
    assert np.array_equal(ops.clip(tx, -0.5, 0.5).numpy(), np.clip(x, -0.5, 0.5))
    assert np.array_equal(ops.clip(tx, 0.5, -0.5).numpy(), np.clip(x, 0.5, -0.5))
    assert np.array_equal(ops.minimum(tx, 0.2).numpy(), np.minimum(x, 0.2))
    w = ops.where(ops.less(tx, ty) | ops.greater_equal(tx, 1.0), tx, 0.0)
    assert np.array_equal(w.numpy(), np.where((x < y) | (x >= 1.0), x, 0.0))
    w = ops.where(ops.less_equal(tx, ty) & ~ops.greater(ty, 0.0), ty, tx)
    assert np.array_equal(w.numpy(), np.where((x <= y) & ~(y > 0.0), y, x))


def _mountain_car(position, velocity, action):
    """Gymnasium's MountainCar-v0 `step`, line by line, with the ops namespace."""
    force, gravity = 0.001, 0.0025
    velocity = velocity + ((action - 1) * force + ops.cos(3 * position) * (-gravity))
    velocity = ops.clip(velocity, -0.07, 0.07)
    position = position + velocity
    position = ops.clip(position, -1.2, 0.6)
    # `if position == min_position and velocity < 0: velocity = 0` (position >= -1.2 here)
    hit = ops.less_equal(position, -1.2) & ops.less(velocity, 0.0)
    velocity = ops.where(hit, 0.0, velocity)
    return position, velocity


def test_mountain_car_wall_matches_gymnasium_and_is_bounded():
    env = gym.make("MountainCar-v0").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    states = np.stack([rng.uniform(-1.25, 0.6, 300), rng.uniform(-0.07, 0.07, 300)], 1)
    states[:50, 0] = -1.2  # at the wall
    states[:25, 1] = -rng.uniform(0, 0.07, 25)
    for s in states:
        for action in (0, 1, 2):
            env.state = s.copy()
            obs, *_ = env.step(action)
            p, v = _mountain_car(torch.tensor(s[0]), torch.tensor(s[1]), action)
            assert abs(float(p) - obs[0]) <= 1e-6 and abs(float(v) - obs[1]) <= 1e-6
            if obs[1] == 0.0 and obs[0] == -1.2:
                assert float(v) == 0.0
    # bounds over boxes at the wall, both sides of it and across it
    for lo, hi in [
        ([-1.21, -0.02], [-1.19, 0.01]),
        ([-1.2, -0.07], [-1.2, -0.06]),
        ([-0.5, 0.01], [-0.4, 0.02]),
        ([-1.3, -0.07], [0.6, 0.07]),
    ]:
        box = Box(lo, hi)
        z = LinearBounds.variables(box)
        pts = box.sample(500, generator=torch.Generator().manual_seed(1))
        for action in (0, 1, 2):
            pb, vb = _mountain_car(z[:, 0], z[:, 1], float(action))
            pv, vv = _mountain_car(pts[..., 0], pts[..., 1], float(action))
            for bounds, val in ((pb, pv), (vb, vv)):
                l, u = bounds.evaluate(pts)
                assert bool((l <= val).all()) and bool((val <= u).all())


# ------------------------------------------------------------------------------ errors


def test_error_messages():
    box = Box([0.0], [1.0])
    x = LinearBounds.variables(box)[:, 0]
    with pytest.raises(TypeError, match="ops.where: cond must be a bool tensor or a Condition"):
        ops.where(x, 1.0, 0.0)
    with pytest.raises(TypeError, match="ops.where: cond must be a bool tensor"):
        ops.where(torch.tensor([1.0]), 1.0, 0.0)
    with pytest.raises(TypeError, match="no single truth value; use ops.where"):
        if ops.less(x, 0.5):
            pass
    with pytest.raises(TypeError, match="ops.less: operands must be tensors, numbers"):
        ops.less(x, "0.5")
    with pytest.raises(TypeError, match="ops.minimum: operands must be"):
        ops.minimum(x, [1.0])
    with pytest.raises(TypeError, match="Condition: cannot combine with float"):
        ops.less(x, 0.5) & 1.0
    with pytest.raises(ValueError, match="ops.clip: give at least one of lo and hi"):
        ops.clip(x)
    other = LinearBounds.variables(Box([0.0], [2.0]))[:, 0]
    with pytest.raises(ValueError, match="different boxes"):
        ops.minimum(x, other)
    wide = LinearBounds.constant(torch.zeros(1, 3, dtype=DTYPE), box)
    with pytest.raises(ValueError, match="do not broadcast"):
        ops.where(
            ops.less(x, 0.5), wide, LinearBounds.constant(torch.zeros(1, 2, dtype=DTYPE), box)
        )
    iv = Interval(torch.tensor([0.0]), torch.tensor([1.0]))
    with pytest.raises(TypeError, match="ops.where: operands must be"):
        ops.where(ops.less(iv, 0.5), "a", 0.0)
