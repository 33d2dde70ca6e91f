"""`Renderer`: the images of `render`, bit for bit, at a small fixed cost per call.

`certgym.scene.render` defines the observation (DESIGN §3.1) and is what the pixel bounds
bound, but it runs a few hundred small torch operations per call, so one image costs a
millisecond or more at any size. `Renderer` is that function compiled for one scene, for the
Gymnasium wrapper (one image per step) and the batched VecEnv (N images per step):

- leading static layers (no inputs, no camera nuisance) are composited once into a base
  image, and the samples of any later static layer are computed once;
- a moving entity's pixels are the rectangle of rows and columns around its footprint
  (widened by 1e-4 px), so pixel centres are slices of one precomputed table and compositing
  happens in place on a view of the output, with no index arrays; a batch shares one
  window shape per group of images, sorted by height (`_shape_groups`: a rotating rod's
  rectangles run from tall and narrow to short and wide);
- poses come from the scene's own pose maps, once per call for the whole batch and in torch
  (the float64 operations `render` uses); after that only NumPy arithmetic and one
  `grid_sample` per entity and image remain.

Why the images are identical. Per pixel, the inverse map, the normalised grid coordinate,
torch's `grid_sample` (a function of each grid point alone) and the compositing step
`Y <- Y (1 - alpha) + C` are the same IEEE operations as in `render`, in the same order, with
the same float32 rounding after each layer. Pixels inside the rectangle but outside
`render`'s window lie more than 1e-6 px outside the sprite's support, where the bilinear
sample is exactly 0 and compositing leaves the pixel unchanged. `tests/scene/test_renderer.py`
checks the equality bit for bit on random states and nuisance values.

`scale=k` draws the same scene on a k times finer grid: pixel (column j, row i) has its
centre at ((j + 0.5) / k, (i + 0.5) / k) in the scene's image coordinates (x right, y down).
That is a larger picture for videos, made by the same inverse maps, interpolation and
compositing; only `scale=1` is what the policy observes.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from certgym.bounds import DTYPE
from certgym.scene.scene import Scene

# Widening of an entity's pixel rectangle, in image pixels: more than `render`'s window margin
# (1e-6) plus rounding, so every pixel `render` touches lies inside the rectangle.
_MARGIN = 1e-4


def _field(v, B: int, entity: str, name: str):
    """A pose field as a float or a (B,) float64 array: `render`'s `_batch_field` (which
    converts it to a float64 tensor, exactly), with its shape check, without the copies."""
    if isinstance(v, (int, float)):
        out = float(v)
    else:
        t = v.detach() if isinstance(v, Tensor) else torch.as_tensor(v)
        t = t.to(DTYPE)
        if t.ndim == 0 or t.shape == (1,):
            out = float(t.reshape(()))
        elif t.shape != (B,):
            raise ValueError(
                f"Entity {entity!r}: pose map returned {name} of shape {tuple(t.shape)}; "
                f"expected a number or a tensor of shape ({B},)"
            )
        else:
            out = t.numpy()
    # (an infinite pose is off the image; a NaN one would silently draw nothing, and a scale
    # of 0 has no inverse map; a float is tested as one, 30 times faster than through NumPy)
    scalar = isinstance(out, float)
    if (out != out) if scalar else np.isnan(out).any():
        raise ValueError(f"Entity {entity!r}: pose map returned {name} = NaN")
    if name == "scale" and ((out == 0.0) if scalar else (out == 0).any()):
        raise ValueError(f"Entity {entity!r}: pose map returned scale = 0, which has no inverse")
    return out


class Renderer:
    """`certgym.scene.render` compiled for one scene: the same images, bit for bit.

    The scene is compiled as it is at construction (its static layers, each sprite's support):
    after an edit of a sprite or of the scene, build a new Renderer (the wrapper builds its
    own when it is made).

    Args:
        scene: the `Scene` to draw.
        dtype: storage of the image between compositing steps and of the result, as in
            `render`: `torch.float32` (what the Gymnasium wrapper observes) or
            `torch.float64`.
        scale: integer upscale, for pictures (1: the observation itself).

    Example:
        >>> import torch
        >>> from certgym.scene import make_scene, render
        >>> scene = make_scene("acrobot", 25)
        >>> states = torch.tensor([[0.3, -1.0, 0, 0], [2.0, 0.5, 0.1, 0]], dtype=torch.float64)
        >>> images = Renderer(scene).render(states.numpy())
        >>> images.shape, images.dtype
        ((2, 3, 25, 25), dtype('float32'))
        >>> same = render(scene, states, dtype=torch.float32).image.numpy() == images
        >>> bool(same.all())
        True
    """

    # Up to this many window pixels (images x rows x columns) an entity is drawn for many
    # images in one set of array operations (a larger batch in groups of that size); an image
    # whose window alone is larger is drawn on its own (a slice of the output).
    batch_points = 1 << 16

    def __init__(self, scene: Scene, dtype: torch.dtype = torch.float32, scale: int = 1):
        if not isinstance(scene, Scene):
            raise TypeError(f"Renderer: scene must be a Scene, got {scene!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"Renderer: dtype must be torch.float32 or torch.float64, got {dtype}")
        if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or scale < 1:
            raise ValueError(f"Renderer: scale must be an integer >= 1, got {scale!r}")
        self.scene, self.scale = scene, int(scale)
        self.dtype = np.float32 if dtype == torch.float32 else np.float64
        self.size = scene.size * self.scale
        # Pixel centres in the scene's image coordinates; (j + 0.5) / 1 is exact.
        self._centres = (np.arange(self.size, dtype=np.float64) + 0.5) / self.scale
        self._tonal = "brightness" in scene.nuisance or "contrast" in scene.nuisance
        self._sprites = [e.sprite[None].contiguous() for e in scene.entities]
        # Per entity: pivot, (width, height) divisors and support corners about the pivot.
        self._geometry = []
        for e in scene.entities:
            x0, y0, x1, y1 = e.support()
            px, py = e.pivot
            corners = [(x - px, y - py) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
            self._geometry.append((np.array(e.pivot), np.array([e.width, e.height]), corners))
        self._cos_cache: dict[tuple[float, float], tuple[float, float]] = {}
        first = scene._static_count()
        self._moving = [i for i in range(len(scene.entities)) if scene.entity_inputs(i)]
        self._layers = []  # per entity after the base: index, or (rectangle, samples) if static
        base = np.empty((3, self.size, self.size), dtype=np.float64)
        base[:] = scene.background.numpy()[:, None, None]
        for i in range(len(scene.entities)):
            if i in self._moving:
                self._layers.append(i)
                continue
            (coef,) = self._coefficients(i, {}, 1)
            rect = self._rectangle(i, coef)
            samples = self._sample(i, coef, rect) if rect else None
            if i < first:  # beneath every moving layer: into the base, stored in float64
                if samples is not None:
                    _composite(base, rect, samples)
            elif samples is not None:
                self._layers.append((rect, samples))
        # `render` stores the leading static layers' composite in float64 and rounds it once.
        self._base = base.astype(self.dtype)

    # ------------------------------------------------------------------ per entity
    def _coefficients(self, i: int, vals: dict, B: int):
        """Entity i's pose per batch element: [tx, ty, cos(-angle), sin(-angle), 1 / scale,
        scale], from the same float64 operations as `render` (`inverse_map` rotates by
        -angle with `ops.cos`/`ops.sin`, i.e. torch): a list of one list for B = 1, else a
        (B, 6) array."""
        scene, e = self.scene, self.scene.entities[i]
        pose = scene.world_pose(i, vals)
        tx = _field(pose.tx, B, e.name, "tx")
        ty = _field(pose.ty, B, e.name, "ty")
        scale = _field(pose.scale, B, e.name, "scale")
        angle = pose.angle
        if not isinstance(angle, (int, float)):  # a tensor (or array): torch, as render does
            _field(angle, B, e.name, "angle")  # the shape check
            t = angle.detach() if isinstance(angle, Tensor) else torch.as_tensor(angle)
            neg = -t.to(DTYPE).reshape(-1)  # (1,) or (B,)
            c, s = torch.cos(neg).numpy(), torch.sin(neg).numpy()
        else:  # a constant of the pose map: torch's cos and sin of it, computed once
            a = float(angle)
            key = (a, math.copysign(1.0, a))  # 0.0 and -0.0 have sines of opposite signs
            if key not in self._cos_cache:
                neg = -torch.tensor([a], dtype=DTYPE)
                self._cos_cache[key] = (float(torch.cos(neg)), float(torch.sin(neg)))
            c, s = self._cos_cache[key]
        rows = np.empty((B, 6))
        rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3] = tx, ty, c, s
        rows[:, 4], rows[:, 5] = 1.0 / scale, scale
        # one pose as Python floats (the single-image path's scalar arithmetic is fastest on
        # them); a batch as an array
        return rows.tolist() if B == 1 else rows

    def _rectangle(self, i: int, coef: list[float]):
        """(i0, i1, j0, j1), inclusive output rows and columns whose pixel centres may see
        entity i's support, or None when there are none."""
        tx, ty, c, s, _, sc = coef
        # p = t + scale R(angle) d, with R(angle)(dx, dy) = (dx c - dy s, dy c + dx s) for
        # c = cos(-angle), s = sin(-angle) (transforms.apply); d runs over the corners.
        (ax, ay), (bx, by), (cx, cy), (dx, dy) = self._geometry[i][2]
        x0, x1, x2, x3 = ax * c - ay * s, bx * c - by * s, cx * c - cy * s, dx * c - dy * s
        y0, y1, y2, y3 = ay * c + ax * s, by * c + bx * s, cy * c + cx * s, dy * c + dx * s
        if sc >= 0:
            lo_x, hi_x = min(x0, x1, x2, x3), max(x0, x1, x2, x3)
            lo_y, hi_y = min(y0, y1, y2, y3), max(y0, y1, y2, y3)
        else:
            lo_x, hi_x = max(x0, x1, x2, x3), min(x0, x1, x2, x3)
            lo_y, hi_y = max(y0, y1, y2, y3), min(y0, y1, y2, y3)
        k, n = self.scale, self.size
        lo_y = ((ty + sc * lo_y) - _MARGIN) * k - 0.5
        hi_y = ((ty + sc * hi_y) + _MARGIN) * k - 0.5
        lo_x = ((tx + sc * lo_x) - _MARGIN) * k - 0.5
        hi_x = ((tx + sc * hi_x) + _MARGIN) * k - 0.5
        if lo_y != lo_y or hi_y != hi_y or lo_x != lo_x or hi_x != hi_x:  # NaN
            return None
        # clamp to [-1, n] before rounding (an infinite pose is then simply off the image)
        i0 = max(math.ceil(min(max(lo_y, -1.0), n)), 0)
        i1 = min(math.floor(min(max(hi_y, -1.0), n)), n - 1)
        j0 = max(math.ceil(min(max(lo_x, -1.0), n)), 0)
        j1 = min(math.floor(min(max(hi_x, -1.0), n)), n - 1)
        if i1 < i0 or j1 < j0:
            return None
        return i0, i1, j0, j1

    def _rectangles(self, i: int, coefs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`_rectangle` for a batch of poses (B, 6), in array operations (the same float64
        operations elementwise, so the same rectangles): (B, 4) int rows (i0, i1, j0, j1) and
        (B,) whether each is there."""
        tx, ty, c, s, sc = coefs[:, 0], coefs[:, 1], coefs[:, 2], coefs[:, 3], coefs[:, 5]
        xs = [ax * c - ay * s for ax, ay in self._geometry[i][2]]  # 4 x (B,)
        ys = [ay * c + ax * s for ax, ay in self._geometry[i][2]]
        # min and max of the four corners (NaN-propagating, like a reduction, but on whole
        # arrays, which is faster than reducing rows of four)
        min_x, max_x = _least(xs), _most(xs)
        min_y, max_y = _least(ys), _most(ys)
        pos = sc >= 0
        lo_x = np.where(pos, min_x, max_x)
        hi_x = np.where(pos, max_x, min_x)
        lo_y = np.where(pos, min_y, max_y)
        hi_y = np.where(pos, max_y, min_y)
        k, n = self.scale, self.size
        lo_y = ((ty + sc * lo_y) - _MARGIN) * k - 0.5
        hi_y = ((ty + sc * hi_y) + _MARGIN) * k - 0.5
        lo_x = ((tx + sc * lo_x) - _MARGIN) * k - 0.5
        hi_x = ((tx + sc * hi_x) + _MARGIN) * k - 0.5
        nan = np.isnan(lo_y) | np.isnan(hi_y) | np.isnan(lo_x) | np.isnan(hi_x)
        with np.errstate(invalid="ignore"):
            i0 = np.maximum(np.ceil(np.minimum(np.maximum(lo_y, -1.0), n)), 0)
            i1 = np.minimum(np.floor(np.minimum(np.maximum(hi_y, -1.0), n)), n - 1)
            j0 = np.maximum(np.ceil(np.minimum(np.maximum(lo_x, -1.0), n)), 0)
            j1 = np.minimum(np.floor(np.minimum(np.maximum(hi_x, -1.0), n)), n - 1)
        ok = ~nan & (i1 >= i0) & (j1 >= j0)
        rect = np.where(ok[:, None], np.stack([i0, i1, j0, j1], 1), 0).astype(np.int64)
        return rect, ok

    def _sample(self, i: int, coef: list[float], rect) -> np.ndarray:
        """Premultiplied RGBA samples (4, h, w) of entity i on the pixel rectangle."""
        tx, ty, c, s, inv, _ = coef
        i0, i1, j0, j1 = rect
        pivot, size, _ = self._geometry[i]
        # inverse_map: d = p - t; q = (dx c + dy s, dy c - dx s) * (1 / scale) + pivot
        dx = self._centres[j0 : j1 + 1] - tx
        dy = self._centres[i0 : i1 + 1] - ty
        grid = np.empty((1, dy.shape[0], dx.shape[0], 2))
        np.add((dx * c)[None, :], (dy * s)[:, None], out=grid[0, :, :, 0])
        np.subtract((dy * c)[:, None], (dx * s)[None, :], out=grid[0, :, :, 1])
        if inv != 1.0:  # x * 1.0 == x: skipping it changes no bit
            grid *= inv
        grid += pivot
        # bilinear(): the normalised coordinate g = (2 q + 1) / W - 1, per axis
        grid *= 2.0
        grid += 1.0
        grid /= size
        grid -= 1.0
        out = F.grid_sample(
            self._sprites[i],
            torch.from_numpy(grid),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )
        return out[0].numpy()

    def _sample_together(self, i: int, coefs: np.ndarray, top: np.ndarray, H: int, W: int):
        """Samples (V, 4, H, W) of entity i for V images at once, on H x W pixel windows whose
        top-left pixels are `top` (V, 2) (rows, columns): `_sample`'s operations, broadcast."""
        tx, ty, c, s, inv = (coefs[:, k, None] for k in range(5))
        pivot, size, _ = self._geometry[i]
        dx = self._centres[top[:, 1, None] + np.arange(W)] - tx  # (V, W)
        dy = self._centres[top[:, 0, None] + np.arange(H)] - ty  # (V, H)
        V = coefs.shape[0]
        # the two coordinates as separate planes, so that each operation below runs over one
        # contiguous plane with a scalar (over interleaved pairs, NumPy loops two at a time)
        grid = np.empty((2, V, H, W))
        np.add((dx * c)[:, None, :], (dy * s)[:, :, None], out=grid[0])
        np.subtract((dy * c)[:, :, None], (dx * s)[:, None, :], out=grid[1])
        scaled = (inv != 1.0).any()
        for k in (0, 1):
            g = grid[k]
            if scaled:
                g *= inv[:, :, None]
            g += pivot[k]
            g *= 2.0
            g += 1.0
            g /= size[k]
            g -= 1.0
        # One image of V * H rows: grid_sample is a function of each grid point alone, and a
        # batch of one keeps it on one thread.
        out = F.grid_sample(
            self._sprites[i],
            torch.from_numpy(grid).permute(1, 2, 3, 0).reshape(1, V * H, W, 2),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )
        return out[0].numpy().reshape(4, V, H, W).transpose(1, 0, 2, 3)

    def _draw(self, i: int, coefs, out: np.ndarray) -> None:
        """Composite moving entity i onto every image of the batch `out` (`coefs`: one pose
        as a list, or a batch's as an array)."""
        if isinstance(coefs, list):  # one image
            rect = self._rectangle(i, coefs[0])
            if rect is not None:
                _composite(out[0], rect, self._sample(i, coefs[0], rect))
            return
        rect, ok = self._rectangles(i, coefs)
        live = np.nonzero(ok)[0]
        if not len(live):
            return
        r = rect[live]
        for part in _shape_groups(r[:, 1] - r[:, 0] + 1, r[:, 3] - r[:, 2] + 1):
            self._draw_windows(i, live[part], r[part], coefs, out)

    def _draw_windows(self, i: int, live: np.ndarray, r: np.ndarray, coefs, out) -> None:
        """Entity i on the images `live`, each in a window of one common shape holding its
        rectangle (rows of `r`)."""
        H = int((r[:, 1] - r[:, 0]).max()) + 1
        W = int((r[:, 3] - r[:, 2]).max()) + 1
        # windows of many images at once, up to `batch_points` points per group (a big batch
        # goes in several groups); an image whose window alone exceeds it, on its own
        group = max(self.batch_points // (H * W), 1)
        if group == 1:
            for b, rb in zip(live.tolist(), r.tolist(), strict=True):
                _composite(out[b], tuple(rb), self._sample(i, coefs[b].tolist(), tuple(rb)))
            return
        n = self.size
        top = np.stack([np.minimum(r[:, 0], n - H), np.minimum(r[:, 2], n - W)], 1)
        for s in range(0, len(live), group):
            self._draw_together(i, live[s : s + group], coefs, top[s : s + group], out, H, W)

    def _draw_together(self, i, live, coefs, top, out, H, W) -> None:
        """Every image of `live` gets an H x W window (top-left pixels `top`) holding its
        rectangle (moved inward at the image's edge). Its extra pixels lie outside the
        entity's footprint, where the samples are exactly 0 and compositing changes
        nothing."""
        samples = self._sample_together(i, coefs[live], top, H, W)
        # every H x W window of every image as a (strided, writable) view, so that the V
        # windows are one advanced index (image, top row, left column) with the channels and
        # the window's rows and columns copied as blocks; windows of different images never
        # share memory, so writing through the view is writing each window once
        n, st = self.size, out.strides
        windows = np.lib.stride_tricks.as_strided(
            out, (out.shape[0], 3, n - H + 1, n - W + 1, H, W), st + st[2:]
        )
        at = (live, slice(None), top[:, 0], top[:, 1])
        if i == self._layers[0]:  # every image is still the base: read it from the base
            bs = self._base.strides
            bw = np.lib.stride_tricks.as_strided(
                self._base, (3, n - H + 1, n - W + 1, H, W), bs + bs[1:]
            )
            new = bw[:, top[:, 0], top[:, 1]].transpose(1, 0, 2, 3).astype(np.float64)
        else:
            new = windows[at].astype(np.float64)  # (V, 3, H, W)
        new *= 1.0 - samples[:, 3:4]
        new += samples[:, :3]
        windows[at] = new

    # ------------------------------------------------------------------ images
    def render(self, states, nuisance=None, out: np.ndarray | None = None) -> np.ndarray:
        """Images of a batch of states (and nuisance values), as `render(...).image`.

        Args:
            states: state vectors, (B, n_x) or (n_x,).
            nuisance: the scene's nuisance values, (B, n_w), (n_w,) or None (identity values).
            out: optional (B, 3, S, S) array of this renderer's dtype to draw into.

        Returns:
            The (B, 3, S, S) images, S = scene.size * scale (`out` itself when given).
        """
        scene = self.scene
        st = torch.as_tensor(np.asarray(states, dtype=np.float64), dtype=DTYPE)
        if st.ndim == 1:
            st = st[None]
        nu = None
        if nuisance is not None:
            nu = torch.as_tensor(np.asarray(nuisance, dtype=np.float64), dtype=DTYPE)
        vals = scene.values(st, nu)
        B, S = st.shape[0], self.size
        if out is None:
            out = np.empty((B, 3, S, S), dtype=self.dtype)
        elif not (
            isinstance(out, np.ndarray) and out.shape == (B, 3, S, S) and out.dtype == self.dtype
        ):
            raise ValueError(
                f"Renderer: out must be a {np.dtype(self.dtype).name} array of shape "
                f"{(B, 3, S, S)}, got {getattr(out, 'dtype', type(out))} "
                f"{getattr(out, 'shape', '')}"
            )
        out[:] = self._base
        for layer in self._layers:  # back to front, each layer on every image of the batch
            if isinstance(layer, int):
                self._draw(layer, self._coefficients(layer, vals, B), out)
            else:
                _composite(out, *layer)  # a static layer: the same samples for every image
        if self._tonal:  # brightness and contrast, last: clamp(contrast Y + brightness, 0, 1)
            ones, zeros = torch.ones(B, dtype=DTYPE), torch.zeros(B, dtype=DTYPE)
            c = vals.get("contrast", ones).numpy().reshape(B, 1, 1, 1)
            br = vals.get("brightness", zeros).numpy().reshape(B, 1, 1, 1)
            tonal = out.astype(np.float64)
            tonal *= c
            tonal += br
            np.clip(tonal, 0.0, 1.0, out=tonal)
            out[:] = tonal
        return out


# The cost of one more group of windows in `_shape_groups`, in window pixels (a group's array
# operations cost about as much as this many pixels' sampling and compositing)
_GROUP_COST = 8192


def _shape_groups(h: np.ndarray, w: np.ndarray) -> list[np.ndarray]:
    """The images (indices into h, w: their rectangles' heights and widths) in groups that each
    share one window shape, the largest height by the largest width of the group. One group
    pays for the batch's tallest by its widest rectangle on every image; a rotating rod (tall
    and narrow, or short and wide) pays for a square. So the images are sorted by height and
    cut into 1, 2, 4 or 8 runs of equal length, whichever costs the fewest window pixels,
    counting `_GROUP_COST` per group."""
    n = len(h)
    one = float(n) * int(h.max()) * int(w.max())
    if one - float((h * w).sum()) < _GROUP_COST:  # (no grouping can save a group's cost)
        return [np.arange(n)]
    order = np.argsort(h, kind="stable")
    best, best_cost = [order], one + _GROUP_COST
    for k in (2, 4, 8):
        if n < 2 * k:
            break
        parts = np.array_split(order, k)
        cost = sum(len(p) * int(h[p].max()) * int(w[p].max()) + _GROUP_COST for p in parts)
        if cost < best_cost:
            best, best_cost = parts, cost
    return best


def _least(v: list) -> np.ndarray:
    return np.minimum(np.minimum(v[0], v[1]), np.minimum(v[2], v[3]))


def _most(v: list) -> np.ndarray:
    return np.maximum(np.maximum(v[0], v[1]), np.maximum(v[2], v[3]))


def _composite(img: np.ndarray, rect, samples: np.ndarray) -> None:
    """`Y <- Y (1 - alpha) + C` on the rectangle of one image (3, S, S) or a batch
    (B, 3, S, S), in float64, stored back in img's dtype: `render`'s premultiplied compositing
    step, operation for operation."""
    i0, i1, j0, j1 = rect
    window = img[..., i0 : i1 + 1, j0 : j1 + 1]
    new = window.astype(np.float64)
    new *= 1.0 - samples[3]
    new += samples[:3]
    window[...] = new
