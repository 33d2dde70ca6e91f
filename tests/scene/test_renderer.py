"""The compiled `Renderer`: bit for bit `render`'s images, upscaled pictures and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from certgym.bounds import DTYPE
from certgym.scene import Canvas, Entity, Pose, Renderer, Scene, make_scene, render

NUISANCE = {
    "camera_dx": (-2.0, 2.0),
    "camera_dy": (-1.5, 1.5),
    "camera_rot": (-0.3, 0.3),
    "brightness": (-0.1, 0.1),
    "contrast": (0.7, 1.3),
}
SPREAD = {"cartpole": [3.0, 1.0, 1.0, 1.0], "pendulum": [4.0, 4.0], "acrobot": [4.0, 4.0, 4.0, 8.0]}


def random_inputs(scene: Scene, n: int, rng: np.random.Generator):
    states = rng.uniform(-1, 1, (n, len(scene.state_names))) * SPREAD[scene_key(scene)]
    if not scene.nuisance:
        return states, None
    lo = np.array([scene.nuisance[k][0] for k in scene.nuisance_names])
    hi = np.array([scene.nuisance[k][1] for k in scene.nuisance_names])
    return states, lo + rng.random((n, len(lo))) * (hi - lo)


def scene_key(scene: Scene) -> str:
    return scene.name.split("-")[0].lower()


def reference(scene, states, nuisance, dtype=torch.float32) -> np.ndarray:
    nu = None if nuisance is None else torch.as_tensor(nuisance, dtype=DTYPE)
    return render(scene, torch.as_tensor(states, dtype=DTYPE), nu, dtype=dtype).image.numpy()


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


# Renderer.batch_points: the default, every entity image by image, every entity batched.
PATHS = {"auto": Renderer.batch_points, "image by image": 0, "batched": 10**9}


def check_against_render(scene: Scene, batch_points: int, n: int, seed: int) -> None:
    """A batch, a smaller batch and single states, float32 storage as the wrapper observes."""
    states, nu = random_inputs(scene, n, np.random.default_rng(seed))
    fast = Renderer(scene)
    fast.batch_points = batch_points
    want = reference(scene, states, nu)
    assert same_bits(fast.render(states, nu), want)
    assert same_bits(fast.render(states[:8], None if nu is None else nu[:8]), want[:8])
    one = [fast.render(states[k], None if nu is None else nu[k]) for k in range(4)]
    assert same_bits(np.concatenate(one), want[:4])


@pytest.mark.parametrize("env", ["cartpole", "pendulum", "acrobot"])
@pytest.mark.parametrize("size", [8, 25, 50, 100])
@pytest.mark.parametrize(
    "nuisance", [None, NUISANCE, {"contrast": (0.5, 1.5)}], ids=["plain", "nuisance", "contrast"]
)
def test_renderer_is_render_bit_for_bit(env, size, nuisance):
    check_against_render(make_scene(env, size, nuisance), Renderer.batch_points, 32, size)


@pytest.mark.parametrize("env", ["cartpole", "pendulum", "acrobot"])
@pytest.mark.parametrize("size, nuisance", [(25, NUISANCE), (100, None)], ids=["25", "100"])
@pytest.mark.parametrize("path", ["image by image", "batched"])
def test_both_ways_of_drawing_a_batch_are_render(env, size, nuisance, path):
    """`Renderer.batch_points` picks, per entity, image-by-image slices or one set of array
    operations for the whole batch; both give render's bits."""
    check_against_render(make_scene(env, size, nuisance), PATHS[path], 24, size + 1)


@pytest.mark.parametrize("env", ["cartpole", "acrobot"])
def test_renderer_float64_storage_is_render_bit_for_bit(env):
    rng = np.random.default_rng(1)
    scene = make_scene(env, 25, NUISANCE)
    states, nu = random_inputs(scene, 32, rng)
    got = Renderer(scene, dtype=torch.float64).render(states, nu)
    assert same_bits(got, reference(scene, states, nu, torch.float64))


def test_renderer_edge_states_match():
    """Entities half off the frame, far away, exactly on pixel centres, or at huge angles."""
    scene = make_scene("cartpole", 25)
    states = np.array(
        [
            [2.65, 0, 0.0, 0],  # the cart centred on the frame's edge
            [-3.0, 0, 1.5, 0],
            [1e6, 0, 0, 0],  # far out of view
            [0.0, 0, 1e5, 0],  # a huge angle
            [0.0, 0, 0.0, 0],
        ]
    )
    for points in PATHS.values():
        fast = Renderer(scene)
        fast.batch_points = points
        assert same_bits(fast.render(states), reference(scene, states, None))


def test_renderer_static_layers_scaled_entities_and_chains():
    """A static layer above a moving one (its samples are cached), a scaled entity, a chain."""
    bar = Canvas(9, 3).rect(0.0, 0.5, 8.0, 1.5, (0.1, 0.7, 0.2)).sprite()
    dot = Canvas(3, 3).disc(1.0, 1.0, 1.3, (0.9, 0.1, 0.1)).sprite()
    entities = [
        Entity("arm", bar, (0.0, 1.0), lambda a: Pose(angle=a, tx=10.0, ty=11.0), ("a",)),
        Entity(
            "tip",
            dot,
            (1.0, 1.0),
            lambda b: Pose(angle=b, tx=8.0, ty=1.0, scale=1.5 + 0.5 * b),
            ("b",),
            parent="arm",
        ),
        Entity("frame", bar * 0.5, (4.0, 1.0), lambda: Pose(tx=10.0, ty=3.0)),  # static, on top
    ]
    scene = Scene(20, ("a", "b"), entities, background=(0.2, 0.3, 0.4))
    rng = np.random.default_rng(3)
    states = rng.uniform(-3, 3, (40, 2)) * [1.0, 0.3]
    for points in PATHS.values():
        fast = Renderer(scene)
        fast.batch_points = points
        assert same_bits(fast.render(states), reference(scene, states, None))


def test_upscaled_picture_is_the_same_scene_on_a_finer_grid():
    """At scale k, pixel (j, i) is the scene at ((j + 0.5) / k, (i + 0.5) / k): averaging each
    k x k block of a picture of a wide, flat-coloured entity gives the observed image where
    the block lies inside or outside it."""
    scene = make_scene("pendulum", 16)
    state = np.array([[0.4, 0.0]])
    small = Renderer(scene).render(state)[0]
    big = Renderer(scene, scale=4).render(state)[0]
    assert big.shape == (3, 64, 64)
    assert same_bits(Renderer(scene, scale=1).render(state), small[None])
    blocks = big.reshape(3, 16, 4, 16, 4).mean(axis=(2, 4))
    white = (small == 1.0).all(0) & (blocks == 1.0).all(0)
    assert white.sum() > 0.8 * (small == 1.0).all(0).sum()  # background stays background
    assert np.abs(blocks - small).mean() < 0.02


def test_renderer_bad_input_is_named():
    scene = make_scene("pendulum", 10)
    with pytest.raises(TypeError, match="Renderer: scene must be a Scene, got 'pendulum'"):
        Renderer("pendulum")
    with pytest.raises(ValueError, match="Renderer: scale must be an integer >= 1, got 0"):
        Renderer(scene, scale=0)
    with pytest.raises(ValueError, match="Renderer: scale must be an integer >= 1, got 1.5"):
        Renderer(scene, scale=1.5)
    with pytest.raises(ValueError, match="Renderer: dtype must be torch.float32 or"):
        Renderer(scene, dtype=torch.int32)
    fast = Renderer(scene)
    with pytest.raises(ValueError, match=r"out must be a float32 array of shape \(2, 3, 10, 10\)"):
        fast.render(np.zeros((2, 2)), out=np.zeros((2, 3, 10, 10)))
    with pytest.raises(ValueError, match=r"state must have 2 components"):
        fast.render(np.zeros((2, 3)))


def test_batched_rectangles_equal_one_by_one():
    """The rectangles of a batch, in array operations, are those of one pose at a time, at
    ordinary, edge, off-image, scaled and NaN poses."""
    import numpy as np

    from certgym.scene import Renderer, make_scene

    scene = make_scene("acrobot", 25)
    r = Renderer(scene)
    rng = np.random.default_rng(0)
    for i in range(len(scene.entities)):
        coefs = np.column_stack(
            [
                rng.uniform(-40, 60, 300),
                rng.uniform(-40, 60, 300),
                *(lambda a: (np.cos(a), np.sin(a)))(rng.uniform(-7, 7, 300)),
                np.ones(300),
                rng.choice([1.0, 2.5, -1.5], 300),
            ]
        )
        coefs[:3, 0] = [np.nan, np.inf, -1e300]
        coefs[:, 4] = 1.0 / coefs[:, 5]
        rect, ok = r._rectangles(i, coefs)
        batched = [tuple(x) if v else None for x, v in zip(rect.tolist(), ok.tolist(), strict=True)]
        assert batched == [r._rectangle(i, list(c)) for c in coefs.tolist()]


@pytest.mark.parametrize("env", ["pendulum", "acrobot"])
def test_rotating_entities_drawn_in_groups_of_window_shapes_are_render(env):
    """Rods at every angle: the batch is drawn in several groups of one window shape each
    (`_shape_groups`, sorted by rectangle height), every image exactly once, and the images
    are `render`'s bit for bit."""
    from certgym.scene import renderer as rr

    scene = make_scene(env, 50)
    rng = np.random.default_rng(5)
    states = rng.uniform(-np.pi, np.pi, (1024, len(scene.state_names)))
    fast = Renderer(scene)
    seen = []
    real = rr._shape_groups

    def spy(h, w):
        parts = real(h, w)
        seen.append((len(h), parts))
        return parts

    try:
        rr._shape_groups = spy
        got = fast.render(states)
    finally:
        rr._shape_groups = real
    assert same_bits(got, reference(scene, states, None))
    assert any(len(parts) > 1 for _, parts in seen)
    for n, parts in seen:  # a partition of the batch's images
        assert sorted(np.concatenate(parts).tolist()) == list(range(n))
