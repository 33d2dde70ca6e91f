"""Figures: scenes and their entity layers, observation bounds, and reachable sets.

Holds `scene_figure` (the composed scene beside each entity's layer and alpha),
`save_figure`, and the plots used by the benchmarks and the verify app. Everything draws with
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
