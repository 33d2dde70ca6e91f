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


def _result(boxes, names=("x", "theta"), properties=()):
    boxes = np.asarray(boxes, dtype=float)
    return SimpleNamespace(
        state_names=names,
        wrapped=(),
        boxes=boxes,
        samples=np.zeros((len(boxes), 2, len(names))),
        cell_boxes=[b[None] for b in boxes],
        properties=list(properties),
    )


def test_a_huge_box_is_drawn_not_dropped():
    """A finite box whose width overflows float64 (x in [-1e308, 1e308]) is still drawn, and
    the view reaches out to it."""
    import matplotlib.pyplot as plt

    result = _result([[[0.0, 1.0], [0.0, 0.0]], [[-1e308, 1e308], [-1.0, 1.0]]])
    fig, ax = plt.subplots()
    reach_panel(ax, result, 0, 1, angles=("theta",), cells=True)
    rects = _rects(ax)
    (xl0, xl1) = ax.get_xlim()
    plt.close(fig)
    assert all(np.isfinite(r).all() for r in rects)
    assert max(x1 - x0 for x0, x1, _, _ in rects) > 1e307
    assert xl0 < -1e307 and xl1 > 1e307


def test_limits_off_view_are_named_in_the_axis_units():
    """An angle's limit is drawn, and named when off the view, in degrees, as its axis is."""
    import matplotlib.pyplot as plt

    props = [{"variable": "theta", "bounds": [-100.0, 0.15], "status": "verified"}]
    result = _result([[[0.0, 1.0], [0.0, 0.1]], [[0.0, 2.0], [0.0, 0.2]]], properties=props)
    fig, ax = plt.subplots()
    reach_panel(ax, result, 0, 1, angles=("theta",))
    text = " ".join(t.get_text() for t in ax.texts)
    lines = [ln.get_ydata()[0] for ln in ax.lines]
    plt.close(fig)
    assert f"theta >= {np.degrees(-100.0):.3g}°" in text
    assert np.isclose(lines, np.degrees(0.15)).any()


def test_steps_are_labelled_by_whole_numbers():
    """A 2-step run: the step colour bar and the slackness panel tick whole steps only."""
    import matplotlib.pyplot as plt

    from certgym.plotting import reach_figure

    result = _result([[[0.0, 1.0], [0.0, 0.1]], [[0.0, 2.0], [0.0, 0.2]], [[0.0, 3.0], [0, 1]]])
    result.samples = np.zeros((3, 2, 2))
    result.slackness_upper = result.slackness_lower = [0.0, 0.1, 0.2]
    result.env, result.image_size, result.escapes, result.n_samples = "toy", 8, 0, 2
    fig = reach_figure(result)
    fig.canvas.draw()
    panel, slack, bar = fig.axes
    ticks = [*bar.get_yticks(), *(t for t in slack.get_xticks() if 0 <= t <= 2)]
    plt.close(fig)
    assert ticks and all(float(t).is_integer() for t in ticks)
