"""The scene model and renderer: transforms, chains, compositing, windows and bad input."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from certgym.bounds import DTYPE, Box, Interval, LinearBounds, ops
from certgym.scene import Canvas, Entity, Pose, Scene, bilinear, make_scene, render
from certgym.scene.transforms import apply, inverse_map


def reference_render(scene: Scene, state, nuisance=None) -> torch.Tensor:
    """Every pixel of every entity, no windows: the definition the renderer must match."""
    vals = scene.values(state, nuisance)
    B = state.shape[0]
    N = scene.size
    jj, ii = torch.meshgrid(torch.arange(N), torch.arange(N), indexing="xy")
    px = (jj.reshape(-1).to(DTYPE) + 0.5)[None]
    py = (ii.reshape(-1).to(DTYPE) + 0.5)[None]
    Y = scene.background.view(1, 3, 1).expand(B, 3, N * N).clone()
    for i, e in enumerate(scene.entities):
        p = scene.world_pose(i, vals)
        p = Pose(
            *(
                torch.as_tensor(getattr(p, f), dtype=DTYPE).reshape(-1).expand(B)[:, None]
                for f in Pose.FIELDS
            )
        )
        qx, qy = inverse_map(p, e.pivot, (px, py))
        v = bilinear(e, qx, qy).permute(1, 0, 2)
        Y = Y * (1 - v[:, 3:4]) + v[:, :3]
    if "brightness" in vals:
        Y = (Y * vals["contrast"].view(B, 1, 1) + vals["brightness"].view(B, 1, 1)).clamp(0, 1)
    return Y.reshape(B, 3, N, N)


def dot_entity(name="dot", pose=None, inputs=("x", "y"), parent=None, colour=(1.0, 0.0, 0.0)):
    """A 1 x 1 opaque texel with its centre as pivot."""
    sprite = torch.zeros(4, 1, 1, dtype=DTYPE)
    sprite[:3, 0, 0] = torch.tensor(colour, dtype=DTYPE)
    sprite[3] = 1.0
    pose = pose or (lambda x, y: Pose(tx=x, ty=y))
    return Entity(name, sprite, (0.0, 0.0), pose, inputs=inputs, parent=parent)


@pytest.mark.parametrize("env", ["cartpole", "pendulum", "acrobot"])
@pytest.mark.parametrize("size", [8, 10, 25, 50])
def test_windowed_render_matches_full_frame(env, size):
    g = torch.Generator().manual_seed(size)
    scene = make_scene(
        env,
        size,
        nuisance={
            "camera_dx": (-2, 2),
            "camera_rot": (-0.2, 0.2),
            "brightness": (-0.1, 0.1),
            "contrast": (0.8, 1.2),
        },
    )
    n = len(scene.state_names)
    state = torch.randn(64, n, generator=g, dtype=DTYPE) * 2
    nu = torch.stack(
        [
            torch.rand(64, generator=g, dtype=DTYPE) * 4 - 2,
            torch.rand(64, generator=g, dtype=DTYPE) * 0.4 - 0.2,
            torch.rand(64, generator=g, dtype=DTYPE) * 0.2 - 0.1,
            torch.rand(64, generator=g, dtype=DTYPE) * 0.4 + 0.8,
        ],
        1,
    )
    got = render(scene, state, nu).image
    assert torch.allclose(got, reference_render(scene, state, nu), atol=1e-12)
    # the static-layer cache (rail) agrees with rendering it every time
    plain = make_scene(env, size)
    assert torch.allclose(render(plain, state).image, reference_render(plain, state), atol=1e-12)


def test_float32_render_is_the_float64_one_rounded_per_layer():
    scene = make_scene("acrobot", 50)
    state = torch.randn(32, 4, dtype=DTYPE)
    a = render(scene, state).image
    b = render(scene, state, dtype=torch.float32).image
    assert b.dtype == torch.float32
    # at most one float32 rounding per entity, each <= 2^-24 of a value in [0, 1]
    assert (a - b.double()).abs().max() <= (len(scene.entities) + 1) * 2.0**-24


def test_translation_and_rotation_land_where_the_geometry_says():
    scene = Scene(8, ("x", "y"), [dot_entity()], background=(0.0, 0.0, 0.0))
    img = render(scene, torch.tensor([[2.5, 5.5]], dtype=DTYPE)).image[0]
    # the pixel at x = 2, y = 5 exactly (images are indexed [channel, y, x])
    assert img[0, 5, 2] == 1.0 and img[0].sum() == 1.0
    # a quarter turn counterclockwise on screen takes "below the pivot" to "right of it"
    x, y = apply(Pose(angle=math.pi / 2, tx=4.0, ty=4.0), (0.0, 0.0), (0.0, 1.0))
    assert abs(float(x) - 5.0) < 1e-12 and abs(float(y) - 4.0) < 1e-12
    qx, qy = inverse_map(
        Pose(angle=0.3, tx=1.0, ty=2.0, scale=2.0),
        (0.5, 0.5),
        apply(Pose(angle=0.3, tx=1.0, ty=2.0, scale=2.0), (0.5, 0.5), (3.0, -1.0)),
    )
    assert abs(float(qx) - 3.0) < 1e-12 and abs(float(qy) + 1.0) < 1e-12


def test_chain_rides_on_parent_tip():
    """A child posed in its parent's sprite frame lands on the rotated parent's tip."""
    arm = Canvas(3, 11).rect(0.5, 0.0, 1.5, 10.0, (1, 1, 1)).sprite()
    parent = Entity(
        "arm", arm, (1.0, 0.0), lambda a: Pose(angle=a, tx=20.0, ty=20.0), inputs=("a",)
    )
    child = dot_entity(
        "tip", pose=lambda b: Pose(angle=b, tx=1.0, ty=10.0), inputs=("b",), parent="arm"
    )
    scene = Scene(40, ("a", "b"), [parent, child])
    for a in (0.0, 0.7, -2.0):
        pose = scene.world_pose(
            1, {"a": torch.tensor(a, dtype=DTYPE), "b": torch.tensor(0.4, dtype=DTYPE)}
        )
        # the tip of the arm: 10 px from the pivot, pointing down at a = 0, turned by a
        assert abs(float(pose.tx) - (20.0 + 10.0 * math.sin(a))) < 1e-12
        assert abs(float(pose.ty) - (20.0 + 10.0 * math.cos(a))) < 1e-12
        assert abs(float(pose.angle) - (a + 0.4)) < 1e-12


def test_pose_maps_run_on_tensors_intervals_and_linear_bounds():
    scene = make_scene("acrobot", 25)
    box = Box([0.7, 0.1, 0.0, 0.0], [0.8, 0.2, 0.0, 0.0])
    z = LinearBounds.variables(box)
    iv = Interval(box.lo[0], box.hi[0])
    samples = box.sample(200)[0]
    for i in range(2):
        pl = scene.world_pose(i, {k: z[:, j] for j, k in enumerate(scene.state_names)})
        pi = scene.world_pose(i, {k: iv[j] for j, k in enumerate(scene.state_names)})
        pt = scene.world_pose(i, {k: samples[:, j] for j, k in enumerate(scene.state_names)})
        for f in ("tx", "ty", "angle"):
            v = getattr(pt, f)
            if isinstance(getattr(pl, f), float):  # a constant field stays a constant
                assert isinstance(getattr(pi, f), float) and v == getattr(pl, f)
                continue
            lo, hi = getattr(pl, f).evaluate(samples[None])
            assert bool((lo[0] <= v).all() and (v <= hi[0]).all())
            assert bool((getattr(pi, f).lo <= v).all() and (v <= getattr(pi, f).hi).all())


def test_premultiplied_compositing_is_the_papers_blend():
    """Y0 prod(1 - a_i) + sum a_i Y_i prod_{j>i} (1 - a_j) with straight colours Y_i equals the
    premultiplied recursion the renderer uses."""
    g = torch.Generator().manual_seed(0)
    y0 = torch.rand(3, generator=g, dtype=DTYPE)
    a = torch.rand(3, generator=g, dtype=DTYPE)
    col = torch.rand(3, 3, generator=g, dtype=DTYPE)
    paper = y0 * torch.prod(1 - a)
    for i in range(3):
        paper = paper + a[i] * col[i] * torch.prod(1 - a[i + 1 :])
    y = y0
    for i in range(3):
        y = y * (1 - a[i]) + a[i] * col[i]
    assert torch.allclose(paper, y, atol=1e-15)


def test_entity_outside_the_frame_is_transparent():
    scene = Scene(8, ("x", "y"), [dot_entity()])
    img = render(scene, torch.tensor([[-50.0, 3.0], [3.0, 1e6]], dtype=DTYPE)).image
    assert bool((img == 1.0).all())


@settings(max_examples=60, deadline=None)
@given(
    w=st.integers(1, 9),
    h=st.integers(1, 9),
    seed=st.integers(0, 2**31 - 1),
    empty=st.booleans(),
)
def test_support_is_where_bilinear_sampling_can_be_nonzero(w, h, seed, empty):
    """`Entity.support()` is a rectangle outside which every channel of the bilinear sample is
    exactly 0, at tolerance 0: random sprites with random transparent borders and holes,
    sampled at random points beyond each edge and corner, from 1e-9 texels to far away. It
    is also the smallest such rectangle: just inside each edge some channel is non-zero. An
    edit of the sprite in place is measured again (the rectangle is not cached), an edit of
    the array the entity was made from does not reach it, and an all-zero sprite keeps the
    grid's."""
    g = torch.Generator().manual_seed(seed)
    sprite = torch.zeros(4, h, w, dtype=DTYPE)
    c0, c1 = sorted(torch.randint(0, w, (2,), generator=g).tolist())
    r0, r1 = sorted(torch.randint(0, h, (2,), generator=g).tolist())
    if not empty:
        block = torch.rand(4, r1 - r0 + 1, c1 - c0 + 1, generator=g, dtype=DTYPE)
        block[:3] *= block[3:]  # premultiplied: colour at most alpha
        block[:, torch.rand(block.shape[1:], generator=g) < 0.3] = 0.0  # holes inside
        block[:, 0, 0] = block[:, -1, -1] = 0.5  # the corners' texels non-zero
        block[:, 0, -1] = block[:, -1, 0] = 0.5
        sprite[:, r0 : r1 + 1, c0 : c1 + 1] = block
    e = Entity("e", sprite, (0.0, 0.0), lambda: Pose())
    x0, y0, x1, y1 = e.support()
    if empty:
        assert (x0, y0, x1, y1) == (-1.0, -1.0, float(w), float(h))
    else:
        assert (x0, y0, x1, y1) == (c0 - 1.0, r0 - 1.0, c1 + 1.0, r1 + 1.0)
    # outside: random points beyond each edge, from just beyond (1e-9 texels: more than
    # grid_sample's rounding of the coordinate, 1e-16 here, and less than any caller's margin)
    # to far away, the corners among them
    n = 400

    def rand():
        return torch.rand(n, generator=g, dtype=DTYPE)

    far = torch.tensor([1e-9, 1e-6, 0.5, 3.0, 1e6], dtype=DTYPE)
    d = far[torch.randint(0, 5, (n,), generator=g)] * (1.0 + rand())
    along_x, along_y = x0 - 1 + (x1 - x0 + 2) * rand(), y0 - 1 + (y1 - y0 + 2) * rand()
    cx = torch.where(rand() < 0.5, x0 - d, x1 + d)
    cy = torch.where(rand() < 0.5, y0 - d, y1 + d)
    qx = torch.cat([x0 - d, x1 + d, along_x, along_x, cx])
    qy = torch.cat([along_y, along_y, y0 - d, y1 + d, cy])
    assert bool((bilinear(e, qx, qy) == 0).all())
    if not empty:  # just inside each edge, beside a corner texel: non-zero
        eps = 1e-3
        inside_x = torch.tensor([x0 + eps, x1 - eps, c0, c1], dtype=DTYPE)
        inside_y = torch.tensor([r0, r1, y0 + eps, y1 - eps], dtype=DTYPE)
        assert bool((bilinear(e, inside_x, inside_y)[3] > 0).all())
        e.sprite.numpy()[:] = 0.0  # an edit in place (that torch does not count): measured
        assert e.support() == (-1.0, -1.0, float(w), float(h))
    # the entity keeps its own copy: an edit of the array it was made from does not reach it
    mine = torch.zeros(4, h, w, dtype=DTYPE)
    e = Entity("e", mine, (0.0, 0.0), lambda: Pose())
    mine[:, 0, 0] = 1.0
    assert e.support() == (-1.0, -1.0, float(w), float(h)) and float(e.sprite.abs().sum()) == 0


# ------------------------------------------------------------------------------ bad input


def test_bad_image_sizes_are_named():
    with pytest.raises(ValueError, match="at least 8 pixels, got 7"):
        make_scene("pendulum", 7)
    with pytest.raises(ValueError, match="at most 4096 pixels, got 4097"):
        make_scene("acrobot", 4097)
    with pytest.raises(ValueError, match="at most 4096 pixels, got 100000 .* 112 GiB"):
        Scene(100000, ["x"], [])
    with pytest.raises(TypeError, match="must be an integer, got 10.5"):
        make_scene("pendulum", 10.5)
    with pytest.raises(TypeError, match="must be an integer, got '25'"):
        make_scene("cartpole", "25")
    with pytest.raises(TypeError, match="must be an integer, got True"):
        Scene(True, ("x",), [])


def test_bad_nuisance_boxes_are_named():
    scene = make_scene("cartpole", 10)
    with pytest.raises(TypeError, match=r"nuisance must be a dict .*got \[1, 2\]"):
        scene.with_nuisance([1, 2])
    for bad in (1.0, (0, "a"), (0, 1, 2)):
        with pytest.raises(ValueError, match=r"'camera_dx' needs \(lo, hi\), two numbers"):
            scene.with_nuisance({"camera_dx": bad})
    with pytest.raises(ValueError, match=r"'camera_dx' needs a finite lo <= hi, got \(1, 0\)"):
        scene.with_nuisance({"camera_dx": (1, 0)})


def test_unknown_env_is_named():
    with pytest.raises(ValueError, match="unknown environment 'MountainCar-v0'"):
        make_scene("MountainCar-v0", 25)


def test_sprite_without_alpha_is_rejected():
    with pytest.raises(
        ValueError, match=r"Entity 'rgb': sprite must be RGBA.*\(no alpha channel\)"
    ):
        Entity("rgb", torch.zeros(3, 4, 4), (0, 0), lambda: Pose())
    with pytest.raises(ValueError, match=r"values must lie in \[0, 1\], got 2\.0"):
        Entity("hot", torch.full((4, 2, 2), 2.0), (0, 0), lambda: Pose())


def test_pose_map_with_wrong_shape_is_named():
    bad = dot_entity(pose=lambda x, y: Pose(tx=torch.stack([x, x], -1), ty=y))
    scene = Scene(8, ("x", "y"), [bad])
    with pytest.raises(ValueError, match=r"Entity 'dot': pose map returned tx of shape \(3, 2\)"):
        render(scene, torch.zeros(3, 2, dtype=DTYPE))
    wrong_type = dot_entity(pose=lambda x, y: (x, y))
    with pytest.raises(TypeError, match="Entity 'dot': pose map must return a Pose, got tuple"):
        render(Scene(8, ("x", "y"), [wrong_type]), torch.zeros(1, 2, dtype=DTYPE))


def test_state_of_wrong_dimension_is_named():
    scene = make_scene("pendulum", 10)
    with pytest.raises(
        ValueError,
        match=r"state must have 2 components \('theta', 'theta_dot'\), got shape \(4, 3\)",
    ):
        render(scene, torch.zeros(4, 3))


def test_scene_validation():
    with pytest.raises(ValueError, match="reads unknown variables \\['z'\\]"):
        Scene(8, ("x", "y"), [dot_entity(pose=lambda z: Pose(tx=z), inputs=("z",))])
    with pytest.raises(ValueError, match="parent 'ghost', which is not an earlier entity"):
        Scene(8, ("x", "y"), [dot_entity(parent="ghost")])
    with pytest.raises(ValueError, match="unknown nuisance parameter 'blur'"):
        make_scene("pendulum", 10, nuisance={"blur": (0, 1)})
    with pytest.raises(ValueError, match="needs a finite lo <= hi"):
        make_scene("pendulum", 10, nuisance={"camera_dx": (1, -1)})


def test_ops_namespace_in_pose_maps():
    # a pose map using ops runs on plain floats too
    e = Entity(
        "e",
        torch.ones(4, 1, 1),
        (0, 0),
        lambda t: Pose(tx=ops.cos(t) * 3.0 + 3.5, ty=3.5),
        inputs=("t",),
    )
    scene = Scene(8, ("t",), [e], background=(0.0, 0.0, 0.0))
    img = render(scene, torch.tensor([[0.0]], dtype=DTYPE)).image[0]
    assert img[0, 3, 6] == 1.0


@pytest.mark.parametrize("threads", [2, 3])
def test_sampling_spread_over_threads_gives_the_same_floats(threads, monkeypatch):
    """`sample_normalised` spreads a long list of points over torch's threads (one row each,
    padded to equal rows): the same floats as one row of all points, for a count the
    threads do not divide, points outside the sprite and a broadcast grid."""
    import certgym.scene.scene as sc

    e = make_scene("cartpole", 25).entities[2]
    g = torch.Generator().manual_seed(threads)
    gx = torch.rand(7, 1, 1001, generator=g, dtype=DTYPE) * 2.6 - 1.3
    gy = torch.rand(1, 5, 1001, generator=g, dtype=DTYPE) * 2.6 - 1.3
    before = torch.get_num_threads()
    monkeypatch.setattr(sc, "_ROWS_FROM", 10**9)
    one = sc.sample_normalised(e, gx, gy)  # one row
    monkeypatch.setattr(sc, "_ROWS_FROM", 1000)
    torch.set_num_threads(threads)
    try:
        spread = sc.sample_normalised(e, gx, gy)
    finally:
        torch.set_num_threads(before)
    assert spread.shape == one.shape == (4, 7, 5, 1001)
    assert torch.equal(spread, one) and bool((one > 0).any())
