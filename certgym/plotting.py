"""Figures: scenes and their entity layers, observation bounds, and reachable sets.

Holds `scene_figure` (the composed scene beside each entity's layer and alpha),
`observation_bounds_figure` (the paper's observation-set figure: upper and lower bound images
of every entity layer and of the blended scene at a point, beside the true render and the
bound width), `reach_figure` (the paper's reachable-set figure: the box of every step over
sampled closed-loop states, by pairs of state variables, and the slackness per step) and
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
    path = Path(path)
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


def reach_figure(result, title: str | None = None):
    """The paper's reachable-set figure: for pairs of state variables, the box of every step
    (coloured by step) over the sampled closed-loop states; then the slackness per step."""
    names = result.state_names
    boxes, samples = result.boxes, result.samples
    T = result.horizon
    pairs = _pairs(len(names))
    fig, axes = plt.subplots(
        1, len(pairs) + 1, figsize=(4.6 * (len(pairs) + 1), 4.2), squeeze=False
    )
    cmap = plt.get_cmap("viridis")
    for ax, (i, j) in zip(axes[0], pairs, strict=False):
        for t in range(T + 1):
            c = cmap(t / max(T, 1))
            ax.scatter(samples[t, :, i], samples[t, :, j], s=2, color=c, alpha=0.35, linewidths=0)
            (x0, x1), (y0, y1) = boxes[t, i], boxes[t, j]
            ax.add_patch(
                matplotlib.patches.Rectangle(
                    (x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor=c, lw=1.2
                )
            )
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        ax.autoscale()
    sm = matplotlib.cm.ScalarMappable(cmap=cmap, norm=matplotlib.colors.Normalize(0, T))
    fig.colorbar(sm, ax=axes[0, len(pairs) - 1], label="step")
    ax = axes[0, -1]
    steps = np.arange(T + 1)
    ax.plot(steps, result.slackness_upper, "o-", label="upper slackness")
    ax.plot(steps, result.slackness_lower, "s-", label="lower slackness")
    ax.set_xlabel("step")
    ax.set_ylabel("slackness (sum over state variables)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.suptitle(
        title
        or f"{result.env} at {result.image_size} px: {result.horizon}-step reachable boxes "
        f"({result.escapes} of {result.n_samples} sampled trajectories escape)"
    )
    fig.tight_layout()
    return fig
