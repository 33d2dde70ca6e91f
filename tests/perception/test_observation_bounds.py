"""Observation bounds are sound, and never looser than interval bounds, on every built-in scene.

For each environment, image size and box (the benchmark boxes, a wide one and a degenerate
one), at least 2000 sampled variables plus every corner of the box are rendered with the
renderer the wrapper uses, and every pixel must lie within the bounds evaluated at the same
variables (tolerance 0). The same holds with perception nuisance switched on, for every mode, and
for the float32 observation the wrapper returns against the `deployed` bounds.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import TOL_EXACT as TOL

from certgym.bounds import DTYPE, Box
from certgym.envs import make_env
from certgym.perception import OBSERVATION_MODES, flat_observation, observation_bounds
from certgym.scene import make_scene, render

d2r = math.radians

BOXES = {
    "pendulum": {
        "paper": ([d2r(40), 0.0], [d2r(45), 0.0]),
        "wide": ([-math.pi, -2.0], [math.pi, 2.0]),
        "point": ([0.3, 1.0], [0.3, 1.0]),
    },
    "acrobot": {
        "paper": ([d2r(45), d2r(10), 0.0, 0.0], [d2r(50), d2r(13), 0.0, 0.0]),
        "wide": ([0.0, -1.5, -1.0, -1.0], [2 * math.pi, 1.5, 1.0, 1.0]),
        "point": ([1.0, -0.5, 0.0, 0.0], [1.0, -0.5, 0.0, 0.0]),
    },
    "cartpole": {
        "paper": ([-0.1, 0.0, d2r(-3), 0.0], [0.1, 0.0, d2r(3), 0.0]),
        "wide": ([-2.4, -1.0, -0.6, -1.0], [2.4, 1.0, 0.6, 1.0]),
        "point": ([0.5, 0.0, 0.1, 0.0], [0.5, 0.0, 0.1, 0.0]),
    },
}
NUISANCE = {
    "camera_dx": (-1.5, 1.5),
    "camera_dy": (-1.0, 1.0),
    "camera_rot": (-0.03, 0.03),
    "brightness": (-0.05, 0.05),
    "contrast": (0.9, 1.1),
}
N_SAMPLES = 2000


def _points(box: Box, n: int, seed: int) -> torch.Tensor:
    return box.sample(n + 2**box.dim, generator=torch.Generator().manual_seed(seed), corners=True)


def _assert_sound(bounds, scene, z, deployed=False, chunk=400):
    """Every pixel of the render at z (1, n, d) lies within the bounds at z."""
    ns = len(scene.state_names)
    worst = -math.inf
    for k in range(0, z.shape[1], chunk):
        zz = z[:, k : k + chunk]
        nu = zz[0, :, ns:] if scene.nuisance_names else None
        img = render(scene, zz[0, :, :ns], nu, dtype=torch.float32 if deployed else DTYPE).image.to(
            DTYPE
        )
        lo, hi = bounds.evaluate(zz)
        worst = max(worst, (lo[0] - img).max().item(), (img - hi[0]).max().item())
    tol = TOL
    assert worst <= tol, f"a pixel escapes its bounds by {worst:.3e}"


def _full_box(scene, lo, hi, nuisance):
    names = scene.variables
    nlo = [nuisance[k][0] for k in scene.nuisance_names]
    nhi = [nuisance[k][1] for k in scene.nuisance_names]
    return Box(lo + nlo, hi + nhi, names=names)


@pytest.mark.parametrize("size", [10, 25, 50])
@pytest.mark.parametrize("env", sorted(BOXES))
@pytest.mark.parametrize("which", ["paper", "wide", "point"])
def test_state_mode_sound(env, size, which):
    scene = make_scene(env, size)
    lo, hi = BOXES[env][which]
    box = Box(lo, hi, names=scene.variables)
    bounds = observation_bounds(scene, box)
    _assert_sound(bounds, scene, _points(box, N_SAMPLES, size))


@pytest.mark.slow
@pytest.mark.parametrize("env", sorted(BOXES))
@pytest.mark.parametrize("which", ["paper", "wide"])
def test_state_mode_sound_100px(env, which):
    scene = make_scene(env, 100)
    lo, hi = BOXES[env][which]
    box = Box(lo, hi)
    _assert_sound(observation_bounds(scene, box), scene, _points(box, N_SAMPLES, 100))


@pytest.mark.parametrize("env", sorted(BOXES))
@pytest.mark.parametrize("mode", OBSERVATION_MODES)
@pytest.mark.parametrize("size", [10, 25])
def test_every_mode_sound_with_nuisance(env, mode, size):
    scene = make_scene(env, size, nuisance=NUISANCE)
    lo, hi = BOXES[env]["paper"]
    box = _full_box(scene, lo, hi, NUISANCE)
    bounds = observation_bounds(scene, box, mode=mode, cells=16)
    _assert_sound(bounds, scene, _points(box, N_SAMPLES, 7))


@pytest.mark.parametrize("env", sorted(BOXES))
@pytest.mark.parametrize("mode", ["paper", "joint", "ibp"])
def test_other_modes_sound_without_nuisance(env, mode):
    scene = make_scene(env, 25)
    for which in ("paper", "wide"):
        lo, hi = BOXES[env][which]
        box = Box(lo, hi)
        _assert_sound(observation_bounds(scene, box, mode=mode), scene, _points(box, N_SAMPLES, 3))


@pytest.mark.parametrize("env", sorted(BOXES))
def test_batched_cells_sound_and_match_single_boxes(env):
    """A batch of boxes is one call; each box's bounds equal those computed alone."""
    scene = make_scene(env, 16)
    lo, hi = (torch.tensor(v, dtype=DTYPE) for v in BOXES[env]["paper"])
    shift = torch.zeros(3, lo.shape[0], dtype=DTYPE)
    shift[:, 0] = torch.tensor([-0.3, 0.0, 0.4])
    box = Box(lo + shift, hi + shift)
    both = observation_bounds(scene, box)
    z = box.sample(600, generator=torch.Generator().manual_seed(0))
    blo, bhi = both.evaluate(z)
    for b in range(3):
        one = observation_bounds(scene, box[b])
        olo, ohi = one.evaluate(z[b : b + 1])
        assert torch.allclose(olo[0], blo[b], atol=1e-12) and torch.allclose(
            ohi[0], bhi[b], atol=1e-12
        )
        img = render(scene, z[b]).image
        assert (blo[b] - img).max() <= TOL and (img - bhi[b]).max() <= TOL


@pytest.mark.parametrize("env", sorted(BOXES))
def test_deployed_bounds_cover_the_float32_observation(env):
    """The wrapper's own float32 observation vector lies within the flat deployed bounds."""
    scene = make_scene(env, 20, nuisance={"camera_dx": (-1, 1), "brightness": (-0.05, 0.05)})
    lo, hi = BOXES[env]["paper"]
    box = _full_box(scene, lo, [h + 0.5 for h in hi], scene.nuisance)
    img = observation_bounds(scene, box, deployed=True)
    _assert_sound(img, scene, _points(box, 1000, 5), deployed=True)
    wrapped = make_env(env, image_size=20, nuisance=scene.nuisance)
    flat = flat_observation(img, wrapped.velocities).dense()
    z = _points(box, 1000, 6)
    ns = len(scene.state_names)
    obs = torch.as_tensor(wrapped.observe(z[0, :, :ns].numpy(), z[0, :, ns:].numpy()), dtype=DTYPE)
    flo, fhi = flat.evaluate(z)
    assert (flo[0] - obs).max() <= 0 and (obs - fhi[0]).max() <= 0


@pytest.mark.parametrize("env", sorted(BOXES))
@pytest.mark.parametrize("mode", ["state", "paper", "joint"])
def test_never_looser_than_ibp_on_any_pixel(env, mode):
    scene = make_scene(env, 25)
    for which in ("paper", "wide"):
        lo, hi = BOXES[env][which]
        box = Box(lo, hi)
        z = _points(box, 300, 11)
        blo, bhi = observation_bounds(scene, box, mode=mode).evaluate(z)
        ilo, ihi = observation_bounds(scene, box, mode="ibp").evaluate(z)
        assert ((bhi - blo) - (ihi - ilo)).max() <= 1e-12
        if which == "paper":  # and on a small box the linear bounds do real work
            assert (bhi - blo).mean() < 0.9 * (ihi - ilo).mean()


def test_state_mode_keeps_the_colour_beneath_a_layer_known(monkeypatch):
    """Where the layers below only pad a pixel (their footprint covers it, their sprite never
    does), the colour beneath the next layer is known up to those pads, and the composite is
    bounded from that layer's own cells over the colour's interval. Counting only exactly
    known colours (as before) blends them with McCormick products instead: 40 to 70% wider on
    CartPole (the pads of issue 10 made almost every such pixel inexact)."""
    import certgym.perception.composite as obs

    scene, box = make_scene("cartpole", 10), Box(*BOXES["cartpole"]["paper"])

    def width():
        l, h = observation_bounds(scene, box).interval()
        return float((h - l).mean())

    known = width()
    monkeypatch.setattr(obs, "_KNOWN_WIDTH", 0.0)
    assert known < 0.8 * width()


def test_entity_layers_are_sound():
    scene = make_scene("acrobot", 30)
    box = Box(*BOXES["acrobot"]["paper"])
    bounds = observation_bounds(scene, box)
    z = _points(box, 500, 2)
    out = render(scene, z[0], layers=True).layers  # (n, E, 4, N, N)
    for k, e in enumerate(scene.entities):
        lo, hi = bounds.entity_evaluate(e.name, z)
        assert (lo[0] - out[:, k]).max() <= TOL and (out[:, k] - hi[0]).max() <= TOL


def test_bad_boxes_are_named():
    scene = make_scene("pendulum", 10)
    with pytest.raises(ValueError, match="inverted interval"):
        observation_bounds(scene, Box([0.5, 0.0], [0.4, 0.0]))
    with pytest.raises(ValueError, match="the box is empty"):
        observation_bounds(scene, Box(torch.zeros(0, 2), torch.zeros(0, 2)))
    with pytest.raises(ValueError, match=r"box over \('theta', 'omega'\).*unknown: \['omega'\]"):
        observation_bounds(scene, Box([0.0, 0.0], [0.1, 0.0], names=("theta", "omega")))
    with pytest.raises(
        ValueError, match=r"box has 3 dimensions but scene 'Pendulum-v1' has 2 variables"
    ):
        observation_bounds(scene, Box([0.0, 0.0, 0.0], [0.1, 0.0, 0.0]))
    with pytest.raises(ValueError, match="unknown mode 'exact'"):
        observation_bounds(scene, Box([0.0, 0.0], [0.1, 0.0]), mode="exact")
    with pytest.raises(ValueError, match="cells must be a positive integer, got 0"):
        observation_bounds(scene, Box([0.0, 0.0], [0.1, 0.0]), cells=0)
    with pytest.raises(TypeError, match="box must be a certgym.bounds.Box"):
        observation_bounds(scene, [[0.0, 0.0], [0.1, 0.0]])


def test_padding_never_overwrites_pixel_zero():
    """Boxes of one batch reach different numbers of pixels, so shorter rows are padded; a
    padded slot must not clobber pixel 0 when pixel 0 is a bounded one."""
    from certgym.perception.observation import _dense_eval, _scatter_pixels

    B, C, N = 2, 3, 4
    box = Box(torch.zeros(B, 1), torch.ones(B, 1))
    base = torch.full((B, C, N * N), 0.5, dtype=DTYPE)
    index = torch.tensor([[0, 5, N * N], [0, 3, 7]])
    vals = torch.arange(B * 3 * C, dtype=DTYPE).reshape(B, 3, C)
    from certgym.bounds import LinearBounds

    lb = LinearBounds.from_interval(vals, vals, box)
    lo, _ = _dense_eval(base, index, lb, box.sample(1), N, C)
    assert (lo[:, 0, :, 0, 0] == vals[:, 0]).all()
    img = base.clone()
    _scatter_pixels(img, index, vals)
    assert (img[:, :, 0] == vals[:, 0]).all() and (img[0, :, 5] == vals[0, 1]).all()


def test_point_box_bounds_contain_the_render_exactly():
    """On a point box the bounds must contain the render with no tolerance at all (an upper
    bound rounded down to 0.9999999999999999 below a pixel of exactly 1.0 was found in review)."""
    for env in sorted(BOXES):
        for N in (16, 25):
            scene = make_scene(env, N)
            lo, hi = BOXES[env]["point"]
            box = Box(lo, hi)
            img = render(scene, torch.tensor([lo], dtype=DTYPE)).image[0]
            for mode in ("ibp", "state"):
                blo, bhi = observation_bounds(scene, box, mode=mode).interval()
                assert (blo[0] <= img).all() and (img <= bhi[0]).all(), (env, N, mode)


def test_tiny_velocities_are_covered_after_float32_rounding():
    env = make_env("pendulum", image_size=10)
    box = Box([0.5, 1e-45], [0.5, 1e-45])
    flat = flat_observation(
        observation_bounds(env.scene, box, deployed=True), env.velocities
    ).dense()
    obs = torch.as_tensor(env.observe([[0.5, 1e-45]]), dtype=DTYPE)  # float32(1e-45) = 1.4e-45
    assert (flat.lower()[0] <= obs[0]).all() and (obs[0] <= flat.upper()[0]).all()


def test_a_velocity_beyond_float32_is_refused_by_name():
    """float32(3.5e38) is inf in the wrapper's observation: no finite bound holds it."""
    env = make_env("cartpole", image_size=10)
    box = Box([0.0, 3.5e38, 0.1, 0.0], [0.0, 3.5e38, 0.1, 0.0])
    img = observation_bounds(env.scene, box, deployed=True)
    with pytest.raises(ValueError, match="velocity 'x_dot' reaches 3.5e"):
        flat_observation(img, env.velocities)
    flat_observation(img, env.velocities, deployed=False)  # float64 features: finite, fine


@pytest.mark.parametrize(
    "name, lo", [("acrobot", [0.1, 1.7e308, 0.0, 0.0]), ("cartpole", [5.6e306, 0.0, 0.1, 0.0])]
)
def test_paper_mode_names_centres_that_overflow(name, lo):
    """The paper mode fits lines through its grid in the transformation parameters, whose
    mean overflows near float64's largest value: a ValueError, not torch's LinAlgError."""
    with pytest.raises(ValueError, match="leave float64's range"):
        observation_bounds(make_scene(name, 10), Box(lo, lo), mode="paper")
