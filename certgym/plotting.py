"""Figures: scenes and their entity layers, observation bounds, and reachable sets.

Holds `scene_figure` (the composed scene beside each entity's layer and alpha),
`observation_bounds_figure` (the paper's observation-set figure: upper and lower bound images
of every entity layer and of the blended scene at a point, beside the true render and the
bound width), `reach_figure` (the paper's reachable-set figure: the box of every step over
sampled closed-loop states, by pairs of state variables, with the property limits, optionally
each step's cells, angles in degrees, and the slackness per step), `reach_panel` (one such
panel), `reach_grid_figure` (panels of several runs side by side: the reachable sets of the
three environments, or of three image sizes, per verifier setting), `slackness_figure` (the
paper's slackness figure: slackness against the step, per image size and setting) and
`save_figure` (write a figure, creating its folder, and close it). Everything draws with
matplotlib's non-interactive Agg backend, so it works on machines without a screen.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from certgym.scene.scene import Scene, render  # noqa: E402


def _checker(n: int) -> np.ndarray:
    """A light checkerboard that shows transparency behind a layer."""
    k = max(n // 10, 1)
    i = (np.arange(n)[:, None] // k + np.arange(n)[None] // k) % 2
    return np.where(i[..., None] == 1, 0.85, 1.0) * np.ones((n, n, 3))


def _over(layer: np.ndarray, n: int) -> np.ndarray:
    """A premultiplied RGBA layer (4, N, N) composited over the checkerboard, (N, N, 3)."""
    rgb, a = layer[:3].transpose(1, 2, 0), layer[3][..., None]
    return np.clip(rgb + _checker(n) * (1.0 - a), 0.0, 1.0)


def scene_figure(scene: Scene, state, nuisance=None, title: str | None = None):
    """The composed image, then each entity's layer (over a checkerboard) and its alpha."""
    out = render(scene, torch.as_tensor(state, dtype=torch.float64)[None], nuisance, layers=True)
    img = out.image[0].numpy().transpose(1, 2, 0)
    layers = out.layers[0].numpy()
    E = len(scene.entities)
    fig, axes = plt.subplots(2, E + 1, figsize=(2.6 * (E + 1), 5.4), squeeze=False)
    axes[0, 0].imshow(np.clip(img, 0, 1), interpolation="nearest")
    axes[0, 0].set_title("composed")
    axes[1, 0].axis("off")
    names = ", ".join(f"{k}={float(v):.3g}" for k, v in zip(scene.state_names, state, strict=True))
    axes[1, 0].text(0.0, 0.5, names.replace(", ", "\n"), fontsize=9, va="center")
    for i, e in enumerate(scene.entities):
        axes[0, i + 1].imshow(_over(layers[i], scene.size), interpolation="nearest")
        axes[0, i + 1].set_title(f"{e.name} (RGB)")
        axes[1, i + 1].imshow(layers[i][3], cmap="gray_r", vmin=0, vmax=1, interpolation="nearest")
        axes[1, i + 1].set_title(f"{e.name} (alpha)")
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title or f"{scene.name} at {scene.size} px")
    fig.tight_layout()
    return fig


def save_figure(fig, path) -> Path:
    """Write `fig` to `path` (a PNG where the name has no suffix, as matplotlib does), creating
    its folder, close it, and return the path written."""
    path = Path(path)
    if not path.suffix:
        path = path.with_name(path.name + ".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _ink(alpha: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """An alpha map drawn in the entity's colour on white, (N, N, 3)."""
    return np.clip(1.0 - alpha[..., None] * (1.0 - colour[None, None]), 0.0, 1.0)


def observation_bounds_figure(bounds, z, title: str | None = None):
    """The paper's observation-set figure: for each entity and for the blended scene, the upper
    (top row) and lower (bottom row) bound images evaluated at the box variables z (d,), beside
    the true render at z. Entity layers are drawn as their alpha bounds in the entity's colour.
    """
    scene = bounds.scene
    zz = torch.as_tensor(z, dtype=torch.float64).reshape(1, 1, -1).expand(bounds.box.batch, 1, -1)
    lo, hi = bounds.evaluate(zz)
    ns = len(scene.state_names)
    nu = zz[0, :, ns:] if scene.nuisance_names else None
    true = render(scene, zz[0, :, :ns], nu).image[0].numpy().transpose(1, 2, 0)
    names = list(bounds.entities)
    cols = len(names) + 2
    fig, axes = plt.subplots(2, cols, figsize=(2.5 * cols, 5.3), squeeze=False)
    for c, name in enumerate(names):
        e = scene.entity(name)
        s = e.sprite.numpy()
        colour = (s[:3].sum((1, 2)) / max(s[3].sum(), 1e-12)).clip(0, 1)
        elo, ehi = bounds.entity_evaluate(name, zz)
        axes[0, c].imshow(_ink(ehi[0, 0, 3].clamp(0, 1).numpy(), colour), interpolation="nearest")
        axes[1, c].imshow(_ink(elo[0, 0, 3].clamp(0, 1).numpy(), colour), interpolation="nearest")
        axes[0, c].set_title(f"{name}: upper")
        axes[1, c].set_title(f"{name}: lower")
    b = len(names)
    axes[0, b].imshow(hi[0, 0].clamp(0, 1).numpy().transpose(1, 2, 0), interpolation="nearest")
    axes[1, b].imshow(lo[0, 0].clamp(0, 1).numpy().transpose(1, 2, 0), interpolation="nearest")
    axes[0, b].set_title("blended: upper")
    axes[1, b].set_title("blended: lower")
    axes[0, b + 1].imshow(np.clip(true, 0, 1), interpolation="nearest")
    axes[0, b + 1].set_title("render at z")
    width = (hi - lo)[0, 0].numpy().max(0)
    im = axes[1, b + 1].imshow(width, cmap="magma", vmin=0, vmax=max(float(width.max()), 1e-6))
    axes[1, b + 1].set_title("upper - lower (max over RGB)")
    fig.colorbar(im, ax=axes[1, b + 1], fraction=0.046)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title or f"{scene.name} at {scene.size} px, mode {bounds.mode}")
    fig.tight_layout()
    return fig


def _pairs(n: int) -> list[tuple[int, int]]:
    """State dimensions shown together: (0, 1), (2, 3), ... (a lone last one pairs with 0)."""
    pairs = [(k, k + 1) for k in range(0, n - 1, 2)]
    if n % 2:
        pairs.append((n - 1, 0) if n > 1 else (0, 0))
    return pairs


def _props_of(result, properties) -> dict:
    """{variable: (lo, hi)} from `properties` (a dict or property records), else the
    result's own property records."""
    props = result.properties if properties is None else properties
    if isinstance(props, dict):
        return {k: (float(v[0]), float(v[1])) for k, v in props.items()}
    return {p["variable"]: (float(p["bounds"][0]), float(p["bounds"][1])) for p in props or []}


def _status_of(result) -> dict:
    return {p["variable"]: p for p in (getattr(result, "properties", None) or [])}


def _label(name: str, angle: bool) -> str:
    return f"{name} [deg]" if angle else name


def _pieces(lo: float, hi: float, wrapped: bool) -> list[tuple[float, float]]:
    """An interval as drawn: a wrapped angle's arc [lo, hi] that passes pi (lo in [-pi, pi),
    hi up to lo + 2 pi) is drawn as its two parts in Gymnasium's [-pi, pi], [lo, pi] and
    [-pi, hi - 2 pi], where the sampled angles are; the whole circle as [-pi, pi]."""
    if not wrapped or hi <= np.pi:
        return [(lo, hi)]
    if hi - lo >= 2 * np.pi:
        return [(-np.pi, np.pi)]
    return [(lo, np.pi), (-np.pi, hi - 2 * np.pi)]


# drawn coordinates are cut to this magnitude, so that a huge box's width (and its angles in
# degrees) stay finite: matplotlib leaves out a patch of infinite width altogether
_FAR = np.finfo(float).max / 8


def _rectangles(ax, box, i, j, wrap, scale, **style) -> None:
    """Variables i, j of a box (n_x, 2) as rectangles (two or four for arcs that pass pi)."""
    for x0, x1 in _pieces(*box[i], wrap[0]):
        for y0, y1 in _pieces(*box[j], wrap[1]):
            x0, x1 = np.clip(np.multiply((x0, x1), scale[0]), -_FAR, _FAR)
            y0, y1 = np.clip(np.multiply((y0, y1), scale[1]), -_FAR, _FAR)
            ax.add_patch(matplotlib.patches.Rectangle((x0, y0), x1 - x0, y1 - y0, **style))


def reach_panel(ax, result, i: int, j: int, angles=(), properties=None, cells=False, cmap=None):
    """Draw variables i (x axis) and j (y axis) of a reach result on `ax`: the union box of
    every step (coloured by step) over the sampled closed-loop states, optionally each step's
    cells, and the property limits (dashed red; those far outside the view are named in the
    corner instead). Angles are drawn in degrees; a wrapped angle's arc that passes pi is
    drawn as its two parts within [-180, 180] degrees, where the samples are."""
    names = result.state_names
    boxes, samples = np.asarray(result.boxes), np.asarray(result.samples)
    T = boxes.shape[0] - 1
    cmap = cmap or plt.get_cmap("viridis")
    sx = 180.0 / np.pi if names[i] in angles else 1.0
    sy = 180.0 / np.pi if names[j] in angles else 1.0
    wrapped = tuple(getattr(result, "wrapped", ()))
    wrap = (names[i] in wrapped, names[j] in wrapped)
    for t in range(T + 1):
        c = cmap(t / max(T, 1))
        if t < samples.shape[0]:
            ax.scatter(
                samples[t, :, i] * sx, samples[t, :, j] * sy, s=2, color=c, alpha=0.35, linewidths=0
            )
        if cells and t < len(result.cell_boxes):
            for cb in np.asarray(result.cell_boxes[t]).reshape(-1, len(names), 2):
                style = dict(fill=True, facecolor=c, alpha=0.08, edgecolor=c, lw=0.4)
                _rectangles(ax, cb, i, j, wrap, (sx, sy), **style)
        _rectangles(ax, boxes[t], i, j, wrap, (sx, sy), fill=False, edgecolor=c, lw=1.2)
    ax.autoscale()
    (xl0, xl1), (yl0, yl1) = ax.get_xlim(), ax.get_ylim()
    props = _props_of(result, properties)
    off = []
    for k, scale, axis in ((i, sx, "x"), (j, sy, "y")):
        if names[k] not in props or (axis == "y" and i == j):
            continue
        lo, hi = props[names[k]]
        v0, v1 = (xl0, xl1) if axis == "x" else (yl0, yl1)
        span = v1 - v0
        for lim in (lo, hi):
            if not np.isfinite(lim):
                continue
            v = lim * scale
            if v0 - 0.5 * span <= v <= v1 + 0.5 * span:  # near the view: draw it
                (ax.axvline if axis == "x" else ax.axhline)(v, color="red", ls="--", lw=1.0)
            else:
                unit = "°" if scale != 1.0 else ""  # the axis' unit: degrees for angles
                off.append(f"{names[k]} {'>=' if lim == lo else '<='} {v:.3g}{unit}")
    if off:
        ax.text(
            0.02,
            0.98,
            "limits off view: " + ", ".join(off),
            transform=ax.transAxes,
            fontsize=7,
            va="top",
            color="red",
        )
    ax.set_xlabel(_label(names[i], names[i] in angles))
    ax.set_ylabel(_label(names[j], names[j] in angles))


def _verdicts(result, angles) -> str:
    parts = []
    for name, p in _status_of(result).items():
        s = p["status"]
        if s == "unknown" and p.get("lost_at") is not None:
            s = f"unknown (box out at step {p['lost_at']})"
        elif s == "violated":
            s = f"violated at step {p['counterexample']['step']}"
        parts.append(f"{name}: {s}")
    return "; ".join(parts)


def reach_figure(
    result, title: str | None = None, angles=None, properties=None, cells: bool = False
):
    """The paper's reachable-set figure: for pairs of state variables, the box of every step
    (coloured by step) over the sampled closed-loop states, with the property limits (dashed
    red) and, when `cells`, each step's cells (`result.cell_boxes`); then the slackness per
    step. Angles (`angles`, by default the names that say so) are drawn in degrees."""
    from certgym.utils import guess_angles

    names = result.state_names
    angles = set(guess_angles(names) if angles is None else angles)
    boxes = np.asarray(result.boxes)
    T = boxes.shape[0] - 1
    pairs = _pairs(len(names))
    fig, axes = plt.subplots(
        1, len(pairs) + 1, figsize=(4.6 * (len(pairs) + 1), 4.4), squeeze=False
    )
    cmap = plt.get_cmap("viridis")
    for ax, (i, j) in zip(axes[0], pairs, strict=False):
        reach_panel(ax, result, i, j, angles, properties, cells, cmap)
    sm = matplotlib.cm.ScalarMappable(cmap=cmap, norm=matplotlib.colors.Normalize(0, T))
    bar = fig.colorbar(sm, ax=axes[0, len(pairs) - 1], label="step")
    bar.set_ticks(matplotlib.ticker.MaxNLocator(integer=True))  # steps are whole numbers
    ax = axes[0, -1]
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    steps = np.arange(T + 1)
    ax.plot(steps, result.slackness_upper[: T + 1], "o-", label="upper slackness")
    ax.plot(steps, result.slackness_lower[: T + 1], "s-", label="lower slackness")
    ax.set_xlabel("step")
    ax.set_ylabel("slackness (sum over state variables)")
    ax.legend()
    ax.grid(alpha=0.3)
    verdicts = _verdicts(result, angles)
    fig.suptitle(
        (
            title
            or f"{result.env} at {result.image_size} px: {T}-step reachable sets "
            f"({result.escapes} of {result.n_samples} sampled trajectories escape)"
        )
        + (f"\nproperties: {verdicts}" if verdicts else ""),
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def reach_grid_figure(
    panels: dict,
    rows: list,
    cols: list,
    pair_of,
    angles_of=None,
    title: str = "",
    cells: bool = False,
):
    """A grid of reach panels: `panels[(row, col)]` is a reach result (missing ones stay
    blank), `pair_of(col)` the two state variable names drawn in that column and
    `angles_of(col)` its angles (default: guessed). For the paper's reachable-set and
    varying-image-size figures, with settings (paper, tight, split) as rows."""
    from certgym.utils import guess_angles

    fig, axes = plt.subplots(
        len(rows), len(cols), figsize=(4.4 * len(cols), 3.9 * len(rows)), squeeze=False
    )
    for r, row in enumerate(rows):
        for c, col in enumerate(cols):
            ax = axes[r, c]
            res = panels.get((row, col))
            if res is None:
                ax.axis("off")
                ax.set_title(f"{col}, {row}: no run")
                continue
            names = list(res.state_names)
            a, b = pair_of(col)
            angles = set(angles_of(col) if angles_of else guess_angles(names))
            reach_panel(ax, res, names.index(a), names.index(b), angles, None, cells)
            T = np.asarray(res.boxes).shape[0] - 1
            ax.set_title(f"{col}, {row}: T={T}, escapes {res.escapes}", fontsize=9)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return fig


def slackness_figure(series: dict, title: str = ""):
    """The paper's slackness figure: one panel per group (an env), a curve per label (an
    image size and verifier setting): upper slackness (solid) and lower (dashed) against the
    step. `series[group][label]` is a reach result (or anything with slackness_upper/_lower)."""
    groups = list(series)
    fig, axes = plt.subplots(1, len(groups), figsize=(5.2 * len(groups), 4.2), squeeze=False)
    colours = plt.get_cmap("tab10")
    for ax, g in zip(axes[0], groups, strict=True):
        for k, (label, res) in enumerate(series[g].items()):
            up, lo = np.asarray(res.slackness_upper), np.asarray(res.slackness_lower)
            steps = np.arange(len(up))
            c = colours(k % 10)
            ax.plot(steps, up, "-o", color=c, ms=3, label=f"{label} upper")
            ax.plot(steps, lo, "--s", color=c, ms=3, label=f"{label} lower")
        ax.set_title(g)
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax.set_xlabel("step (horizon)")
        ax.set_ylabel("slackness, Eq. (slack)")
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return fig
