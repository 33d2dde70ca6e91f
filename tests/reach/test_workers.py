"""The cells of a step bounded on worker processes give the boxes of one process."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from test_reach import BOXES, SIZE, tiny_policy

from certgym.reach import ReachConfig, reach
from certgym.scene import make_scene


def _run(workers):
    name = "cartpole"
    cfg = ReachConfig(
        mode="symbolic",
        max_cells=12,
        split_depth=3,
        batch_cells=4,
        n_samples=200,
        progress=False,
        workers=workers,
        n_workers=2,
    )
    return reach(tiny_policy(name, seed=1), make_scene(name, SIZE), 3, BOXES[name], config=cfg)


@pytest.mark.parametrize(
    "workers",
    [
        pytest.param(
            "joblib",
            marks=pytest.mark.skipif(
                importlib.util.find_spec("joblib") is None, reason="needs certgym[joblib]"
            ),
        ),
        pytest.param(
            "ray",
            marks=[
                pytest.mark.slow,
                pytest.mark.skipif(
                    importlib.util.find_spec("ray") is None, reason="needs certgym[ray]"
                ),
            ],
        ),
    ],
)
def test_workers_give_the_same_boxes(workers):
    one = _run("none")
    many = _run(workers)
    assert many.escapes == 0 and one.cells_per_step == many.cells_per_step
    assert np.abs(many.boxes - one.boxes).max() <= 1e-12
    for a, b in zip(one.cell_boxes, many.cell_boxes, strict=True):
        assert np.abs(a - b).max() <= 1e-12
