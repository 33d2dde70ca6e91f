"""examples/: the user's-own-environment example matches Gymnasium and runs end to end."""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from certgym.bounds import DTYPE, Box, LinearBounds

warnings.filterwarnings("ignore", category=UserWarning)
ROOT = Path(__file__).resolve().parents[1]


def _example():
    spec = importlib.util.spec_from_file_location(
        "mountain_car", ROOT / "examples" / "mountain_car.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_mountain_car_step_is_gymnasiums():
    """MountainCar-v0's step, on random states (the wall included) and every action."""
    mc = _example()
    env = gym.make("MountainCar-v0").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-1.3, 0.7, 3000), rng.uniform(-0.09, 0.09, 3000)])
    x[:300, 0] = mc.MIN_POSITION  # at the wall, moving left or right
    a = rng.integers(0, 3, 3000)
    ours = mc.SYSTEM.step(torch.tensor(x, dtype=DTYPE), torch.tensor(a - 1.0, dtype=DTYPE))
    for i in range(3000):
        mc.SYSTEM.set_state(env, x[i])
        env.step(int(a[i]))
        assert np.abs(np.asarray(env.state, dtype=np.float64) - ours[i].numpy()).max() <= 1e-15


def test_mountain_car_step_bounds_sound():
    """The step's bounds hold on samples (corners, the wall, both sides of every clip)."""
    mc = _example()
    g = torch.Generator().manual_seed(0)
    for lo, hi in (
        ([-1.25, -0.08], [-1.1, 0.02]),
        ([-0.6, -0.01], [-0.4, 0.01]),
        ([0.5, 0.0], [0.65, 0.08]),
    ):
        box = Box(lo, hi)
        z = box.sample(600, generator=g)
        for u in (-1.0, 0.0, 1.0):
            nb = mc.SYSTEM.step(LinearBounds.variables(box), torch.full((1,), u, dtype=DTYPE))
            val = mc.SYSTEM.step(z[0], torch.full((600,), u, dtype=DTYPE))
            lo_v, hi_v = nb.evaluate(z)
            assert (lo_v[0] <= val).all() and (val <= hi_v[0]).all()
            assert (nb.lower() <= val).all() and (val <= nb.upper()).all()


def test_mountain_car_example_runs_quickly():
    out = _example().main(["--quick"])
    assert out["result"].escapes == 0 and out["result"].horizon_done == 2
    assert out["cert"] and all(r["escapes"] == 0 for r in out["cert"])
