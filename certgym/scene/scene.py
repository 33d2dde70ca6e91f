"""Entity-layer scenes and their batched renderer (the observation process `o`, DESIGN §3.1).

Holds `Entity` (an RGBA sprite, a pivot and a pose map), `Scene` (a background plus entities
back to front at a square image size, with an optional perception-nuisance box; its
`variables` are the state names, then the active nuisance names), `NUISANCE` (the nuisance
parameters a scene may switch on, with their identity values), `render` (batched torch
rendering: inverse mapping, bilinear interpolation with zero padding, and premultiplied alpha
compositing) with its result `Rendered` (the image, and optionally each entity's layer),
`bilinear`, the interpolation that the pixel-bound stage bounds, and `check_size` (the image
size check the built-in scenes share). The Gymnasium wrapper and the verifier both call
`render`; nothing else draws.

Compositing (the paper's Eq. alpha_blend, in premultiplied form): starting from the
background, each entity i updates `Y <- Y (1 - alpha_i) + C_i`, where C_i is the entity's
premultiplied colour. Brightness and contrast (the paper's P_{psi,phi}) act last:
`Y <- clamp(contrast * Y + brightness, 0, 1)`.

Pose maps take the entity's `inputs` as keyword arguments (state variables and camera
nuisance variables are supplied by the scene) and return a `Pose` in the parent's sprite frame
(or the image for root entities). Written with `certgym.bounds.ops`, one pose map serves
rendering and verification alike.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from certgym.bounds import DTYPE
from certgym.options import IMAGE_SIZE_MAX, IMAGE_SIZE_MIN
from certgym.scene.sprites import as_sprite
from certgym.scene.transforms import Pose, apply, camera_pose, compose, inverse_map

# Perception nuisance parameters a scene may switch on, with their identity values.
NUISANCE = {
    "camera_dx": 0.0,  # camera shift right, pixels
    "camera_dy": 0.0,  # camera shift down, pixels
    "camera_rot": 0.0,  # camera rotation about the image centre, radians (counterclockwise)
    "brightness": 0.0,  # phi: added to every channel
    "contrast": 1.0,  # psi: multiplies every channel
}
_CAMERA = ("camera_dx", "camera_dy", "camera_rot")


@dataclass
class Entity:
    """One layer of a scene: a sprite moved by a pose map.

    Args:
        name: unique name within the scene.
        sprite: RGBA texels, (4, height, width) or (height, width, 4), values in [0, 1].
        pivot: the sprite point (x, y) that the pose places and rotates about (the texel in
            column x and row y has its centre at (x, y)).
        pose: `pose(**inputs) -> Pose`, written with `certgym.bounds.ops`.
        inputs: names of the scene variables the pose map reads.
        parent: name of an earlier entity whose sprite frame this pose is expressed in.
        premultiplied: whether the sprite's colour is already multiplied by its alpha.

    Example:
        >>> from certgym.scene.sprites import Canvas
        >>> rod = Entity("rod", Canvas(3, 10).rect(0, 0, 2, 9, (1, 0, 0)).sprite(), (1.0, 9.0),
        ...              lambda theta: Pose(angle=theta, tx=12.0, ty=12.0), inputs=("theta",))
        >>> rod.size, tuple(rod.sprite.shape)  # (width, height); stored (4, height, width)
        ((3, 10), (4, 10, 3))
    """

    name: str
    sprite: Tensor
    pivot: tuple[float, float]
    pose: Callable[..., Pose]
    inputs: tuple[str, ...] = ()
    parent: str | None = None
    premultiplied: bool = True

    def __post_init__(self):
        self.sprite = as_sprite(self.sprite, self.name, self.premultiplied)
        self.premultiplied = True
        if np.shape(self.pivot) != (2,):
            raise ValueError(f"Entity {self.name!r}: pivot must be (x, y), got {self.pivot!r}")
        self.pivot = (float(self.pivot[0]), float(self.pivot[1]))
        if not callable(self.pose):
            raise TypeError(f"Entity {self.name!r}: pose must be callable, got {self.pose!r}")
        self.inputs = tuple(self.inputs)

    def __getstate__(self):
        # copies and pickles leave out caches derived from the sprite (`texels._block_table`'s,
        # up to megabytes): a copy builds its own on first use
        state = self.__dict__.copy()
        state.pop("_block_cache", None)
        return state

    @property
    def height(self) -> int:
        """Texel rows (along y)."""
        return self.sprite.shape[1]

    @property
    def width(self) -> int:
        """Texel columns (along x)."""
        return self.sprite.shape[2]

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in texels."""
        return self.width, self.height

    def support(self) -> tuple[float, float, float, float]:
        """Sprite-coordinate rectangle (x0, y0, x1, y1) outside which bilinear sampling is 0.

        The texel in column x and row y is interpolated on the open square (x - 1, x + 1) x
        (y - 1, y + 1) only (its weight is 0 from one texel centre away), so the rectangle is
        that of the texels with any non-zero channel, one texel wider on every side:
        transparent borders (most sprites have them) are left out. An all-zero sprite keeps
        the whole texel grid's rectangle (-1, -1, width, height). On the edges themselves,
        grid_sample's rounding of the coordinate may leave about 1e-16 of a texel's value;
        every user of the rectangle widens it by a margin (at least 1e-6 px) that covers it."""
        # measured on every call (about 50 us at 100 px): a cache could miss an edit of the
        # sprite in place, and a rectangle too small is unsound
        seen = (self.sprite != 0).any(0)  # (height, width)
        rows = torch.nonzero(seen.any(1)).flatten().tolist()
        cols = torch.nonzero(seen.any(0)).flatten().tolist()
        if not rows:
            return -1.0, -1.0, float(self.width), float(self.height)
        return cols[0] - 1.0, rows[0] - 1.0, cols[-1] + 1.0, rows[-1] + 1.0


def bilinear(entity: Entity, qx: Tensor, qy: Tensor) -> Tensor:
    """Bilinear interpolation of the sprite at sprite points (qx, qy), zero outside.

    Returns shape (4, *qx.shape). The texel in column x and row y sits at sprite point (x, y);
    between texel centres the value is the bilinear blend of the four surrounding texels, and
    texels beyond the sprite are 0.
    This is torch's `grid_sample` (align_corners=False, zero padding), whose pixel coordinate
    of a normalised g is ((g + 1) W - 1) / 2, so g = (2 q + 1) / W - 1.
    """
    gx, gy = normalised(qx, entity.width), normalised(qy, entity.height)
    return sample_normalised(entity, gx, gy)


def normalised(q: Tensor, n: int) -> Tensor:
    """grid_sample's normalised coordinate g = (2 q + 1) / n - 1 of sprite coordinates q along
    an axis of n texels (elementwise, so it may be taken before broadcasting)."""
    return (2.0 * q + 1.0) / n - 1.0


def sample_normalised(entity: Entity, gx: Tensor, gy: Tensor) -> Tensor:
    """`bilinear` at normalised coordinates gx, gy (broadcast together): shape (4, *shape)."""
    g = torch.stack(torch.broadcast_tensors(gx, gy), -1)
    sprite = entity.sprite[None].to(device=gx.device, dtype=gx.dtype)
    n = g.numel() // 2
    # grid_sample's CPU kernel runs its batch on the threads and each image of it on one; so
    # a long list of points goes as one row per thread (each point's value is a function of
    # that point alone: the same floats), padded to equal rows with copies of the first point
    k = torch.get_num_threads() if g.device.type == "cpu" and n >= _ROWS_FROM else 1
    if k > 1:
        m = -(-n // k)
        pts = g.reshape(n, 2)
        if m * k > n:
            pts = torch.cat([pts, pts[:1].expand(m * k - n, 2)])
        out = F.grid_sample(
            sprite.expand(k, -1, -1, -1),
            pts.view(k, 1, m, 2),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )  # (k, 4, 1, m)
        return out.permute(1, 0, 2, 3).reshape(4, m * k)[:, :n].reshape((4,) + g.shape[:-1])
    out = F.grid_sample(
        sprite,
        g.view(1, 1, -1, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    )
    return out.view((4,) + g.shape[:-1])


# from this many points on, `sample_normalised` spreads them over torch's threads
_ROWS_FROM = 1 << 15


def check_size(size, where: str = "Scene") -> int:
    if isinstance(size, bool) or not isinstance(size, int):
        if isinstance(size, float) and size.is_integer():
            size = int(size)
        else:
            raise TypeError(f"{where}: image_size must be an integer, got {size!r}")
    if size < IMAGE_SIZE_MIN:
        raise ValueError(
            f"{where}: image_size must be at least {IMAGE_SIZE_MIN} pixels, got {size}"
        )
    if size > IMAGE_SIZE_MAX:
        gib = 12 * size * size / 2**30  # (three float32 channels: 12 bytes a pixel)
        need = f"{gib:.1f}" if gib < 100 else f"{gib:,.0f}"
        why = f" (one float32 RGB image of that side alone needs {need} GiB)" if gib >= 1 else ""
        raise ValueError(
            f"{where}: image_size must be at most {IMAGE_SIZE_MAX} pixels, got {size}{why}"
        )
    return size


class Scene:
    """A background and entities, back to front, rendered at `size` x `size` pixels.

    Args:
        size: image side in pixels (an integer from 8 to 4096).
        state_names: names of the state vector's components, in order.
        entities: the layers, back to front; a parent must precede its children.
        background: RGB colour in [0, 1].
        nuisance: perception nuisance box, `{name: (lo, hi)}` with names from `NUISANCE`;
            these become extra variables of every verified box and are what the wrapper
            samples when it randomises.
        name: a label for reports.
    """

    def __init__(
        self,
        size: int,
        state_names: Sequence[str],
        entities: Sequence[Entity],
        background=(1.0, 1.0, 1.0),
        nuisance: dict[str, tuple[float, float]] | None = None,
        name: str = "scene",
    ):
        self.size = check_size(size)
        self.name = name
        self.state_names = tuple(state_names)
        if len(set(self.state_names)) != len(self.state_names):
            raise ValueError(f"Scene: duplicate state names in {self.state_names}")
        self.background = torch.as_tensor(background, dtype=DTYPE)
        if self.background.shape != (3,):
            raise ValueError(f"Scene: background must be an RGB triple, got {background!r}")
        self.nuisance = {}
        if nuisance is not None and not isinstance(nuisance, Mapping):
            raise TypeError(f"Scene: nuisance must be a dict {{name: (lo, hi)}}, got {nuisance!r}")
        for k, v in (nuisance or {}).items():
            if k not in NUISANCE:
                raise ValueError(
                    f"Scene: unknown nuisance parameter {k!r}; known: {list(NUISANCE)}"
                )
            try:
                lo, hi = (float(t) for t in v)
            except (TypeError, ValueError):
                raise ValueError(
                    f"Scene: nuisance {k!r} needs (lo, hi), two numbers; got {v!r}"
                ) from None
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
                raise ValueError(f"Scene: nuisance {k!r} needs a finite lo <= hi, got {tuple(v)!r}")
            self.nuisance[k] = (lo, hi)
        self.nuisance_names = tuple(k for k in NUISANCE if k in self.nuisance)
        self.entities = list(entities)
        for i, e in enumerate(self.entities):
            if not isinstance(e, Entity):
                raise TypeError(f"Scene: entity {i} is {type(e).__name__}, not an Entity")
        names = [e.name for e in self.entities]
        if len(set(names)) != len(names):
            raise ValueError(f"Scene: duplicate entity names in {names}")
        known = set(self.state_names) | set(NUISANCE)
        for i, e in enumerate(self.entities):
            bad = [v for v in e.inputs if v not in known]
            if bad:
                raise ValueError(
                    f"Scene: entity {e.name!r} reads unknown variables {bad}; state variables "
                    f"are {self.state_names}"
                )
            if e.parent is not None and e.parent not in names[:i]:
                raise ValueError(
                    f"Scene: entity {e.name!r} has parent {e.parent!r}, which is not an earlier "
                    "entity"
                )
        self._index = {n: i for i, n in enumerate(names)}

    # ------------------------------------------------------------------ variables
    @property
    def variables(self) -> tuple[str, ...]:
        """Names of the analysed box's variables: the state, then the active nuisance."""
        return self.state_names + self.nuisance_names

    @property
    def centre(self) -> tuple[float, float]:
        """The image centre (x, y), about which the camera nuisance rotates."""
        return (self.size / 2.0, self.size / 2.0)

    def entity(self, name: str) -> Entity:
        return self.entities[self._index[name]]

    def entity_inputs(self, i: int) -> tuple[str, ...]:
        """Every scene variable entity i's image depends on (its chain and the camera)."""
        names, e = set(), self.entities[i]
        while True:
            names.update(e.inputs)
            if e.parent is None:
                break
            e = self.entity(e.parent)
        names.update(k for k in _CAMERA if k in self.nuisance)
        return tuple(v for v in self.variables if v in names)

    def _static_count(self) -> int:
        """How many leading entities never move (no inputs, no camera nuisance)."""
        k = 0
        while k < len(self.entities) and not self.entity_inputs(k):
            k += 1
        return k

    def _static_image(self) -> Tensor:
        """The background with the leading static entities composited on it, (3, N*N), cached:
        those layers are the same for every state."""
        if getattr(self, "_static_cache", None) is None:
            k = self._static_count()
            sub = Scene(self.size, self.state_names, self.entities[:k], self.background.tolist())
            state = torch.zeros(1, len(self.state_names), dtype=DTYPE)
            self._static_cache = render(sub, state, layers=True).image[0].reshape(3, -1)
        return self._static_cache

    def with_nuisance(self, nuisance: dict[str, tuple[float, float]] | None) -> Scene:
        """The same scene verified (and randomised) against another nuisance box."""
        return Scene(
            self.size, self.state_names, self.entities, self.background, nuisance, self.name
        )

    # ------------------------------------------------------------------ poses
    def world_pose(self, i: int, values: dict) -> Pose:
        """Pose of entity i in the image, from variable values (tensors, Intervals or
        LinearBounds): the parent chain, then the camera."""
        e = self.entities[i]
        pose = self._local_pose(e, values)
        while e.parent is not None:
            parent = self.entity(e.parent)
            pose = compose(self._local_pose(parent, values), parent.pivot, pose)
            e = parent
        if any(k in self.nuisance for k in _CAMERA):
            cam, centre = camera_pose(
                self.centre,
                values.get("camera_dx", 0.0),
                values.get("camera_dy", 0.0),
                values.get("camera_rot", 0.0),
            )
            pose = compose(cam, centre, pose)
        return pose

    def _local_pose(self, e: Entity, values: dict) -> Pose:
        try:
            pose = e.pose(**{k: values[k] for k in e.inputs})
        except TypeError as err:  # parameters other than `inputs`, or maps not run on bounds
            raise TypeError(
                f"Entity {e.name!r}: its pose map failed on its inputs {e.inputs} ({err}); a "
                "pose map takes exactly the parameters named in `inputs` and is written with "
                "certgym.bounds.ops and arithmetic (not numpy, torch or math functions), "
                "which run on tensors, Intervals and LinearBounds alike"
            ) from err
        if not isinstance(pose, Pose):
            raise TypeError(
                f"Entity {e.name!r}: pose map must return a Pose, got {type(pose).__name__}"
            )
        return pose

    # ------------------------------------------------------------------ inputs
    def values(self, state: Tensor, nuisance: Tensor | None = None) -> dict[str, Tensor]:
        """Variable values {name: (B,) tensor} from a state batch and a nuisance batch."""
        state = torch.as_tensor(state, dtype=DTYPE)
        if state.ndim == 1:
            state = state[None]
        n = len(self.state_names)
        if state.ndim != 2 or state.shape[1] != n:
            raise ValueError(
                f"Scene {self.name!r}: state must have {n} components {self.state_names}, got "
                f"shape {tuple(state.shape)}"
            )
        vals = {k: state[:, j] for j, k in enumerate(self.state_names)}
        if nuisance is None:  # no perturbation: the identity values
            vals.update(
                {
                    k: torch.full((state.shape[0],), NUISANCE[k], dtype=DTYPE)
                    for k in self.nuisance_names
                }
            )
        else:
            nuisance = torch.as_tensor(nuisance, dtype=DTYPE)
            if nuisance.ndim == 1:
                nuisance = nuisance[None].expand(state.shape[0], -1)
            m = len(self.nuisance_names)
            if nuisance.shape != (state.shape[0], m):
                raise ValueError(
                    f"Scene {self.name!r}: nuisance must have shape ({state.shape[0]}, {m}) for "
                    f"{self.nuisance_names}, got {tuple(nuisance.shape)}"
                )
            vals.update({k: nuisance[:, j] for j, k in enumerate(self.nuisance_names)})
        return vals


def _batch_field(v, B: int, entity: str, fname: str) -> Tensor:
    t = torch.as_tensor(v, dtype=DTYPE)
    if t.ndim == 0 or t.shape == (1,):
        return t.reshape(1).expand(B)
    if t.shape != (B,):
        raise ValueError(
            f"Entity {entity!r}: pose map returned {fname} of shape {tuple(t.shape)}; expected "
            f"a number or a tensor of shape ({B},)"
        )
    return t


@dataclass
class Rendered:
    """`image`: (B, 3, N, N); `layers`: (B, E, 4, N, N) premultiplied RGBA per entity or None."""

    image: Tensor
    layers: Tensor | None


def render(scene: Scene, state, nuisance=None, layers: bool = False, dtype=DTYPE) -> Rendered:
    """Render a batch of states (B, n_x) (and nuisance values (B, n_w)).

    Poses, inverse maps, interpolation and each compositing step are computed in float64.
    `dtype` is the storage of the image between compositing steps and of the result: float64
    gives the exact model that the pixel bounds bound; float32 (what the Gymnasium wrapper
    observes) rounds once per entity and once for brightness/contrast, at most
    2^-24 per rounding, which `observation_bounds` pads for.

    Each entity only touches the pixels whose centres can see its sprite: the window spanned by
    its support rectangle under the pose, so the cost follows the entities' sizes, not the
    image's.
    """
    vals = scene.values(state, nuisance)
    B = next(iter(vals.values())).shape[0]
    N = scene.size
    NN = N * N
    # One flat buffer whose last slot is a sink for window pixels off the image, so the image
    # itself stays a contiguous (B, 3, N, N) view.
    buf = torch.empty(B * 3 * NN + 1, dtype=dtype)
    img = buf[: B * 3 * NN].view(B, 3, NN)
    first = 0 if layers else scene._static_count()
    base = scene._static_image() if first else scene.background.view(3, 1).expand(3, NN)
    img.copy_(base.to(dtype)[None].expand(B, 3, NN))
    chan = (torch.arange(B)[:, None] * (3 * NN) + torch.arange(3)[None] * NN)[:, :, None]
    out_layers = torch.zeros(B, len(scene.entities), 4, NN + 1, dtype=DTYPE) if layers else None
    for i, e in enumerate(scene.entities):
        if i < first:
            continue
        pose = scene.world_pose(i, vals)
        pose = Pose(*(_batch_field(getattr(pose, f), B, e.name, f)[:, None] for f in Pose.FIELDS))
        idx, px, py = _window(pose, e, N)
        qx, qy = inverse_map(pose, e.pivot, (px, py))
        val = bilinear(e, qx, qy).permute(1, 0, 2)  # (B, 4, M)
        flat = torch.where(idx[:, None] < NN, chan + idx[:, None], B * 3 * NN)  # (B, 3, M)
        new = buf[flat].to(DTYPE) * (1.0 - val[:, 3:4]) + val[:, :3]
        buf[flat] = new.to(dtype)
        if layers:
            out_layers[:, i].scatter_(2, idx[:, None].expand(B, 4, idx.shape[1]), val)
    if "brightness" in vals or "contrast" in vals:
        c = vals.get("contrast", torch.ones(B, dtype=DTYPE)).view(B, 1, 1)
        b = vals.get("brightness", torch.zeros(B, dtype=DTYPE)).view(B, 1, 1)
        img = (img.to(DTYPE) * c + b).clamp(0.0, 1.0).to(dtype)
    img = img.reshape(B, 3, N, N)
    if layers:
        out_layers = out_layers[..., :NN].reshape(B, len(scene.entities), 4, N, N)
    return Rendered(img, out_layers)


def _window(pose: Pose, e: Entity, N: int):
    """Pixels that can see the sprite: flat indices (B, M) (NN for pixels off the image) and
    their centres px, py (B, M). Pose fields have shape (B, 1).

    The sprite's support maps to a parallelogram. Each pixel row in its vertical range keeps the
    columns whose centres fall between the row's two crossings of the parallelogram's edges
    (widened by 1e-6 px so no pixel whose centre lies on an edge is lost), so a thin rotated
    sprite costs its own area, not its bounding box's.
    """
    x0, y0, x1, y1 = e.support()
    cx = torch.tensor([x0, x1, x1, x0], dtype=DTYPE)  # corners in cyclic order
    cy = torch.tensor([y0, y0, y1, y1], dtype=DTYPE)
    B = pose.angle.shape[0]
    X, Y = apply(pose, e.pivot, (cx[None], cy[None]))  # (B, 4)
    m = 1e-6
    i0 = torch.ceil(Y.amin(1) - 0.5 - m).clamp(0, N).long()
    i1 = torch.floor(Y.amax(1) - 0.5 + m).clamp(-1, N - 1).long()
    H = int((i1 - i0 + 1).clamp(min=0).max()) if B else 0
    ii = i0[:, None] + torch.arange(H)[None]  # (B, H)
    yc = ii.to(DTYPE) + 0.5
    # crossings of row centre yc with the four edges (a -> b)
    xa, ya = X[:, None, :], Y[:, None, :]
    xb, yb = X.roll(-1, 1)[:, None, :], Y.roll(-1, 1)[:, None, :]
    y = yc[:, :, None]
    dy = yb - ya
    flat = dy.abs() < 1e-12
    t = ((y - ya) / torch.where(flat, torch.ones_like(dy), dy)).clamp(0.0, 1.0)
    hit = ((y - ya) * (y - yb) <= 0) | (flat & ((y - ya).abs() <= m))
    xs = xa + t * (xb - xa)
    inf = torch.full_like(xs, float("inf"))
    xl = torch.where(hit, xs, inf).amin(2)
    xl = torch.minimum(xl, torch.where(flat & hit, torch.minimum(xa, xb), inf).amin(2))
    xr = torch.where(hit, xs, -inf).amax(2)
    xr = torch.maximum(xr, torch.where(flat & hit, torch.maximum(xa, xb), -inf).amax(2))
    j0 = torch.ceil(xl - 0.5 - m).clamp(0, N)
    j1 = torch.floor(xr - 0.5 + m).clamp(-1, N - 1)
    ok_row = (ii <= i1[:, None]) & (j1 >= j0)
    j0 = torch.where(ok_row, j0, 0.0).long()
    j1 = torch.where(ok_row, j1, -1.0).long()
    # Pack each batch element's rows one after another: position m of element b lies in row r
    # with start[b, r] <= m < start[b, r + 1], at column j0[b, r] + m - start[b, r].
    count = (j1 - j0 + 1).clamp(min=0)  # (B, H)
    start = torch.cat([torch.zeros(B, 1, dtype=torch.long), count.cumsum(1)], 1)  # (B, H + 1)
    M = int(start[:, -1].max()) if B else 0
    m = torch.arange(M)[None].expand(B, M).contiguous()
    r = (torch.searchsorted(start, m, right=True) - 1).clamp(0, max(H - 1, 0))
    ok = m < start[:, -1:]
    jj = j0.gather(1, r) + m - start.gather(1, r)
    iy = ii.gather(1, r)
    idx = torch.where(ok, iy * N + jj, N * N)
    px = jj.to(DTYPE) + 0.5
    py = iy.to(DTYPE) + 0.5
    return idx, px, py
