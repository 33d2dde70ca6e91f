"""Bounds on a whole rendered observation: per-entity bounds blended by alpha compositing.

Holds `observation_bounds` (the entry point; its modes are `OBSERVATION_MODES`), `ImageBounds`
(sparse bounds on an image: the pixels that can change, bounded; the rest exact, with each
entity's `Layer` from `certgym.perception.composite`, where the per-entity bounds and the
compositing of every mode live) and `flat_observation`, which turns
`ImageBounds` into `ObservationBounds` on the flat vector the policy reads (image, then
velocities). `ObservationBounds` lives in `certgym.bounds.sparse` so that CROWN does not
depend on this stage; it is re-exported here.

Modes, selectable so that benchmarks compare them on the same inputs:
- `state` (default): each entity's pixels are bounded directly in the state (and nuisance)
  variables it depends on, then blended with McCormick products (DESIGN §3.2-3.3).
- `paper`: each entity's pixels are bounded in its transformation parameters mu (angle,
  translation, scale) over the interval hull of mu(box), then composed with linear bounds on
  mu(z), as the paper does.
- `joint`: the composited pixel is bounded directly on cells over all the scene's variables,
  so blending adds no product slack; it pays when the scene depends on few variables.
- `ibp`: plain interval bounds (one cell, the whole box); the baseline the others must beat.

Compositing (premultiplied): `Y <- Y (1 - alpha_i) + C_i` back to front from the background
and the leading static layers; brightness and contrast then give
`Y <- clamp(contrast * Y + brightness, 0, 1)`. With `deployed=True` the bounds also cover the
float32 observation the wrapper returns: the exact pixels are the float32 values and every
bounded pixel is widened by one float32 rounding per compositing step.

The bounds hold for the float64 renderer's own arithmetic (issue 10): the pixel ranges pad for
grid_sample (`texels.bilinear_range`), and every compositing step `Y (1 - a) + C` (values in
[0, 1]: three roundings of at most UNIT each) is widened by `_COMPOSITE_PAD`, brightness and
contrast by two roundings of their magnitude.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from certgym.bounds import (
    DTYPE,
    Box,
    LinearBounds,
    ObservationBounds,
    get_relaxation,
)
from certgym.bounds.relax import F32_OVERFLOW
from certgym.perception.composite import (
    Layer,
    _brightness_contrast,
    _composite,
    _composite_state,
    _entity_paper,
    _entity_state,
    _joint,
    _widen,
)
from certgym.scene.scene import Scene

OBSERVATION_MODES = ("state", "paper", "joint", "ibp")
_F32 = 2.0**-24


@dataclass
class ImageBounds:
    """Bounds on a batch of rendered images, sparse over pixels.

    `index` (B, P): flat pixel indices (N*N marks padding); `bounds`: LinearBounds (B, P, 3) of
    those pixels' RGB; every other pixel equals `base` (B, 3, N*N) exactly. `entities` keeps
    each entity's own `Layer` (RGBA bounds on its pixels).
    """

    scene: Scene
    box: Box
    base: Tensor
    index: Tensor
    bounds: LinearBounds
    mode: str
    entities: dict[str, Layer] = field(default_factory=dict)
    deployed: bool = False

    def evaluate(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """Lower and upper images at points z (B, n, d): two (B, n, 3, N, N) tensors."""
        return _dense_eval(self.base, self.index, self.bounds, z, self.scene.size, 3)

    def entity_evaluate(self, name: str, z: Tensor) -> tuple[Tensor, Tensor]:
        """Lower and upper RGBA layers of one entity at points z: (B, n, 4, N, N) each."""
        layer = self.entities[name]
        idx, lb = layer.index, layer.bounds
        base = torch.zeros(self.box.batch, 4, self.scene.size**2, dtype=DTYPE, device=z.device)
        return _dense_eval(base, idx, lb, z, self.scene.size, 4)

    def interval(self) -> tuple[Tensor, Tensor]:
        """Concrete lower and upper images over each box: (B, 3, N, N) each."""
        B, N = self.box.batch, self.scene.size
        lo, hi = self.base.clone(), self.base.clone()
        _scatter_pixels(lo, self.index, self.bounds.lower())
        _scatter_pixels(hi, self.index, self.bounds.upper())
        return lo.view(B, 3, N, N), hi.view(B, 3, N, N)


def _scatter_pixels(img: Tensor, index: Tensor, vals: Tensor) -> None:
    """img (B, C, NN) <- vals (B, P, C) at pixel indices (B, P); padding (index N*N) lands in
    a sink column that is dropped, so it can never overwrite a real pixel."""
    B, C, NN = img.shape
    full = torch.cat([img, torch.zeros_like(img[:, :, :1])], 2)
    full.scatter_(2, index[:, None].expand(B, C, -1), vals.transpose(1, 2))
    img.copy_(full[:, :, :NN])


def _dense_eval(base, index, lb: LinearBounds, z, N, C):
    B, n = z.shape[:2]
    NN = N * N
    lo_p, hi_p = lb.evaluate(z)  # (B, n, P, C)
    idx = index[:, None, None].expand(B, n, C, -1)
    out = []
    for v in (lo_p, hi_p):
        full = (
            torch.cat([base, torch.zeros_like(base[:, :, :1])], 2)[:, None]
            .expand(B, n, C, NN + 1)
            .clone()
        )
        full.scatter_(3, idx, v.transpose(2, 3))  # padding goes to the sink column NN
        out.append(full[..., :NN].reshape(B, n, C, N, N))
    return out[0], out[1]


# ------------------------------------------------------------------------------------ checks


def _check_box(scene: Scene, box: Box) -> None:
    if not isinstance(box, Box):
        raise TypeError(
            f"observation_bounds: box must be a certgym.bounds.Box, got {type(box).__name__}"
        )
    if box.batch == 0:
        raise ValueError("observation_bounds: the box is empty (no cells)")
    names = scene.variables
    if box.names is not None and tuple(box.names) != names:
        unknown = [n for n in box.names if n not in names]
        raise ValueError(
            f"observation_bounds: box over {tuple(box.names)} but scene {scene.name!r} has "
            f"variables {names}" + (f"; unknown: {unknown}" if unknown else "")
        )
    if box.dim != len(names):
        raise ValueError(
            f"observation_bounds: box has {box.dim} dimensions but scene {scene.name!r} has "
            f"{len(names)} variables {names}"
        )


# ------------------------------------------------------------------------------------ entities


def observation_bounds(
    scene: Scene, box: Box, mode: str = "state", cells: int = 32, deployed: bool = False
) -> ImageBounds:
    """Sound bounds on the rendered image of every z in each box.

    Args:
        scene: the scene (its nuisance box, if any, is part of the variables).
        box: a `Box` over `scene.variables` (the state, then the active nuisance), batch B.
        mode: "state" (default), "paper", "joint" or "ibp" (see the module docstring).
        cells: about how many grid cells each entity (or the joint scene) is cut into.
        deployed: also cover the float32 rounding of the wrapper's observation.

    Returns:
        ImageBounds whose `evaluate(z)` gives lower and upper images at points of the box.

    Example:
        >>> from certgym.scene import make_scene
        >>> import math
        >>> scene = make_scene("pendulum", 10)
        >>> b = observation_bounds(scene, Box([math.radians(40), 0.0], [math.radians(45), 0.0]))
        >>> tuple(b.bounds.shape[2:])
        (3,)
    """
    if mode not in OBSERVATION_MODES:
        raise ValueError(
            f"observation_bounds: unknown mode {mode!r}; choose one of {OBSERVATION_MODES}"
        )
    if isinstance(cells, bool) or not isinstance(cells, int) or cells < 1:
        raise ValueError(f"observation_bounds: cells must be a positive integer, got {cells!r}")
    _check_box(scene, box)
    B = box.batch
    NN = scene.size**2
    first = scene._static_count()
    base = (scene._static_image() if first else scene.background.view(3, 1).expand(3, NN)).to(
        box.device
    )
    base = base[None].expand(B, 3, NN).clone()
    entities: dict = {}
    if mode == "joint":
        index, Y, entities = _joint(scene, box, base, first, cells)
    elif mode == "state":
        index, Y, entities = _composite_state(scene, box, base, first, cells)
    else:
        results = []
        for i in range(first, len(scene.entities)):
            if mode == "paper":
                r = _entity_paper(scene, i, box, cells)
            else:
                r = _entity_state(scene, i, box, cells if mode == "state" else 1)
            entities[scene.entities[i].name] = Layer(r[0], r[1])
            results.append(r)
        index, Y = _composite(scene, box, base, first, results)
    if "brightness" in scene.nuisance or "contrast" in scene.nuisance:
        index, Y = _brightness_contrast(scene, box, base, index, Y)
    if Y is None:
        Y = LinearBounds.constant(torch.zeros(B, 0, 3, dtype=DTYPE, device=box.device), box)
    if deployed:
        # The wrapper stores the image in float32: exact pixels are rounded once; each
        # compositing step rounds a value in [0, 1] by <= 2^-24, and those errors shrink
        # through (1 - alpha); brightness/contrast multiplies them by the contrast and rounds
        # once more.
        base = base.to(torch.float32).to(DTYPE)
        gain = 1.0
        if "contrast" in scene.nuisance:
            gain = max(1.0, abs(scene.nuisance["contrast"][0]), abs(scene.nuisance["contrast"][1]))
        pad = ((len(scene.entities) + 1) * gain + 1) * _F32
        Y = _widen(Y, pad)
    return ImageBounds(scene, box, base, index, Y, mode, entities, deployed)


def flat_observation(
    img: ImageBounds, velocities: tuple[str, ...] = (), deployed: bool | None = None
) -> ObservationBounds:
    """The flat observation vector `[image (3 N N), velocities]` that the wrapper returns, as
    ObservationBounds: image pixel (p, channel c) is feature c N^2 + p; each velocity is the
    identity map of its state variable, widened by its float32 rounding when `deployed` (by
    default: when the image bounds are)."""
    if deployed is None:
        deployed = img.deployed
    scene, box = img.scene, img.box
    B, NN = box.batch, scene.size**2
    F = 3 * NN + len(velocities)
    base = torch.zeros(B, F, dtype=DTYPE, device=box.device)
    base[:, : 3 * NN] = img.base.reshape(B, 3 * NN)
    ch = torch.arange(3, device=box.device) * NN
    pix = img.index[:, :, None] + ch  # (B, P, 3)
    pix = torch.where(img.index[:, :, None] < NN, pix, F)
    parts = [img.bounds.reshape(B, -1)]
    idx = [pix.reshape(B, -1)]
    if velocities:
        z = LinearBounds.variables(box)
        cols = [scene.variables.index(v) for v in velocities]
        v = z[:, cols]
        if deployed:
            _check_float32(v, velocities)
            v = _widen(v, get_relaxation("f32")._pad(v.lo, v.hi))  # 2^-24 |v| + the floor
        parts.append(v)
        idx.append(torch.arange(3 * NN, F, device=box.device).expand(B, len(velocities)))
    return ObservationBounds(base, torch.cat(idx, 1), LinearBounds.cat(parts, 1))


def _check_float32(v: LinearBounds, velocities: tuple[str, ...]) -> None:
    """Refuse velocities that the wrapper's float32 observation holds as infinite: no finite
    bound contains them."""
    vmax = torch.maximum(v.lo.abs(), v.hi.abs())
    bad = ~(vmax < F32_OVERFLOW)  # also NaN
    if bool(bad.any()):
        b, k = bad.nonzero()[0].tolist()
        raise ValueError(
            f"flat_observation: velocity {velocities[k]!r} reaches {float(vmax[b, k])} in cell "
            f"{b}, which the wrapper's float32 observation rounds to infinity (float32's "
            f"largest finite value is {float(torch.finfo(torch.float32).max)})"
        )
