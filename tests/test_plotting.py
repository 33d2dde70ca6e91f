"""certgym.plotting: a wrapped angle's arc that passes pi is drawn as its two parts inside
[-180, 180] degrees, where Gymnasium's (wrapped) samples are; other intervals as they are."""

from __future__ import annotations

from types import SimpleNamespace

import matplotlib
import numpy as np

from certgym.plotting import reach_panel

matplotlib.use("Agg")


def _rects(ax):
    return [
        (p.get_x(), p.get_x() + p.get_width(), p.get_y(), p.get_y() + p.get_height())
        for p in ax.patches
    ]


def test_an_arc_that_passes_pi_is_drawn_as_its_two_parts():
    import matplotlib.pyplot as plt

    pi = np.pi
    # theta1 (wrapped): step 0 an ordinary arc, step 1 [160, 505] degrees, step 2 the whole
    # circle; x (not wrapped) passes pi without being cut
    boxes = np.array(
        [
            [[-0.1, 0.1], [3.0, 3.5]],
            [[np.radians(160), np.radians(505)], [3.0, 3.5]],
            [[-pi, pi + 1e-15 + 2 * pi], [3.0, 3.5]],
        ]
    )
    cells = [boxes[t][None] for t in range(3)]
    samples = np.array([[[0.0, 3.2]], [[0.0, 3.2]], [[3.0, 3.2]]])
    result = SimpleNamespace(
        state_names=("theta1", "x"),
        wrapped=("theta1",),
        boxes=boxes,
        samples=samples,
        cell_boxes=cells,
        properties=[],
    )
    fig, ax = plt.subplots()
    reach_panel(ax, result, 0, 1, angles=("theta1",), cells=True)
    rects = _rects(ax)
    plt.close(fig)
    # per step: the cell (filled) and the union box (outline), each cut the same way
    assert len(rects) == 2 * (1 + 2 + 1)
    for x0, x1, y0, y1 in rects:
        assert -180.0 - 1e-9 <= x0 <= x1 <= 180.0 + 1e-9
        assert (y0, y1) == (3.0, 3.5)  # x is not wrapped: as it is, past pi
    xs = sorted({(round(x0, 6), round(x1, 6)) for x0, x1, _, _ in rects})
    # step 0 as it is; step 1 as [160, 180] and [-180, 145]; step 2 the whole circle
    assert xs == [(-180.0, 145.0), (-180.0, 180.0), (-5.729578, 5.729578), (160.0, 180.0)]
