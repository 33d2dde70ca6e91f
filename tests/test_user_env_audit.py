"""An audit of the user's own-environment path, from the README alone (tests/userenv.py's
`make_zoom`, a continuous action and a state-dependent scale, and `make_spin`, a discrete
action, a rotating bar, a wrapped angle and a camera/brightness nuisance).

Checked: the sampled soundness check (0 escapes of 2000), the pixel bounds of every step's
reported cells against the wrapper's own observation at tolerance 0 (states and nuisance
sampled inside each cell; wrapped angles also sampled as the env would hold them), the user's
System against the env's step, the apps' `env=custom` path, and the errors a user's mistakes
give. The last tests are the bugs the audit found, each failing on the code before its fix.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
import userenv
from hydra import compose, initialize_config_dir
from stable_baselines3 import PPO
from userenv import Canvas, Entity, Pose, Scene, System, ops

from certgym.bounds import DTYPE, Box
from certgym.perception import observation_bounds
from certgym.policy import policy_kwargs
from certgym.reach import ReachConfig, reach
from certgym.wrappers import EntityLayerObservation

warnings.filterwarnings("ignore", category=UserWarning)

N = 10
ZOOM_BOX = {"depth": (2.0, 2.4), "v": (-0.1, 0.1)}
SPIN_BOX = {"theta": (3.0, 3.1), "omega": (0.8, 1.0)}  # crosses pi (the wrap) at step 1
QUICK = ReachConfig(max_cells=4, split_depth=1, n_samples=100, progress=False)


def _model(env, steps=0):
    m = PPO(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=32,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs=policy_kwargs("tiny", center=env),
    )
    if steps:
        m.learn(steps)
    return m


@pytest.fixture(scope="module")
def zoom():
    parts = userenv.make_zoom(N)
    return parts, _model(parts.env, 128)


@pytest.fixture(scope="module")
def spin():
    parts = userenv.make_spin(N, nuisance=userenv.SPIN_NUISANCE, randomize=True)
    return parts, _model(parts.env, 128)


def _pixels_inside(scene, env, cell_boxes, wrapped=(), n=32, seed=0) -> int:
    """Sample states and nuisance in each cell of each step; the wrapper's observation must lie
    inside the cell's deployed pixel bounds (interval and linear), tolerance 0. Returns the
    number of images checked."""
    rng = np.random.default_rng(seed)
    names = scene.nuisance_names
    wlo = np.array([scene.nuisance[k][0] for k in names])
    whi = np.array([scene.nuisance[k][1] for k in names])
    nx, size, checked = len(scene.state_names), scene.size, 0
    for cells in cell_boxes:
        cells = np.asarray(cells)
        K = cells.shape[0]
        lo = np.concatenate([cells[:, :, 0], np.broadcast_to(wlo, (K, len(names)))], 1)
        hi = np.concatenate([cells[:, :, 1], np.broadcast_to(whi, (K, len(names)))], 1)
        ib = observation_bounds(scene, Box(lo, hi, names=scene.variables), deployed=True)
        ilo, ihi = ib.interval()
        u = rng.random((K, n, lo.shape[1]))
        u[:, 0], u[:, 1] = 0.0, 1.0  # two corners
        z = np.clip(lo[:, None] + u * (hi - lo)[:, None], lo[:, None], hi[:, None])
        elo, ehi = ib.evaluate(torch.as_tensor(z, dtype=DTYPE))
        variants = [z]
        if wrapped:  # the same states as the env holds them (angles in [-pi, pi))
            zw = z.copy()
            for j in wrapped:
                zw[..., j] = userenv.wrap_angle(zw[..., j])
            variants.append(zw)
        for zz in variants:
            w = zz[..., nx:].reshape(-1, len(names)) if names else None
            obs = env.observe(zz[..., :nx].reshape(-1, nx), w)
            img = torch.as_tensor(obs[:, : 3 * size * size], dtype=DTYPE)
            img = img.reshape(K, n, 3, size, size)
            assert (ilo[:, None] <= img).all() and (img <= ihi[:, None]).all()
            assert (elo <= img).all() and (img <= ehi).all()
            checked += K * n
    return checked


# ------------------------------------------------------------------ soundness


@pytest.mark.parametrize("which", ["zoom", "spin"])
def test_user_env_is_verified_soundly(which, zoom, spin):
    (scene, system, env), model = zoom if which == "zoom" else spin
    box = ZOOM_BOX if which == "zoom" else SPIN_BOX
    props = {"depth": (1.0, 4.0)} if which == "zoom" else {"omega": (-2.0, 2.0)}
    cfg = ReachConfig(max_cells=16, split_depth=3, n_samples=2000, progress=False)
    r = reach(model, scene, 4, box, config=cfg, properties=props, system=system, env=env)
    assert r.escapes == 0 and r.n_samples == 2000
    assert r.properties[0]["status"] == "verified"
    if which == "spin":  # the bar's angle went past pi: the env wrapped it, the report keeps arcs
        assert r.wrapped == ("theta",) and r.samples[1, :, 0].min() < -3.0
        assert r.nuisance is not None and set(r.nuisance) == set(userenv.SPIN_NUISANCE)
    assert _pixels_inside(scene, env, r.cell_boxes, system.wrapped_index) > 0


@pytest.mark.parametrize("which", ["zoom", "spin"])
def test_pixel_bounds_hold_on_random_boxes_with_every_nuisance(which):
    full = {
        "camera_dx": (-1.0, 1.0),
        "camera_dy": (-0.7, 0.3),
        "camera_rot": (-0.1, 0.1),
        "brightness": (-0.1, 0.1),
        "contrast": (0.8, 1.2),
    }
    mk = userenv.make_zoom if which == "zoom" else userenv.make_spin
    lo, hi = ([1.0, -0.5], [4.0, 0.5]) if which == "zoom" else ([-7.0, -2.0], [7.0, 2.0])
    rng = np.random.default_rng(1)
    for size in (8, 12):
        for nuisance in (None, full):
            scene, system, env = mk(size, nuisance=nuisance)
            cells = []
            for width in (1e-6, 0.01, 0.3, 3.0):
                a = rng.uniform(lo, hi, (4, 2))
                b = a + rng.uniform(0, width, (4, 2))  # spin's angle may pass pi or 2 pi
                cells.append(np.stack([a, np.minimum(b, hi) if which == "zoom" else b], -1))
            assert _pixels_inside(scene, env, cells, system.wrapped_index, n=16) > 0


@pytest.mark.parametrize("which", ["zoom", "spin"])
def test_user_system_step_is_the_envs(which):
    scene, system, env = (userenv.make_zoom if which == "zoom" else userenv.make_spin)(N)
    inner = env.unwrapped
    inner.reset(seed=0)
    rng = np.random.default_rng(0)
    if which == "zoom":
        x = np.column_stack([rng.uniform(1.0, 4.0, 500), rng.uniform(-0.5, 0.5, 500)])
        a = rng.uniform(-1.5, 1.5, 500)
    else:
        x = np.column_stack([rng.uniform(-np.pi, np.pi, 500), rng.uniform(-2, 2, 500)])
        a = rng.integers(0, 3, 500)
    u = a if which == "zoom" else np.asarray(system.inputs)[a]
    ours = system.step(torch.tensor(x, dtype=DTYPE), torch.tensor(u, dtype=DTYPE)).numpy()
    for i in range(500):
        system.set_state(inner, x[i])
        inner.step(np.array([a[i]]) if which == "zoom" else int(a[i]))
        got = system.get_state(inner)
        if which == "spin":  # the env wraps theta; the verified model does not
            ours[i, 0] = userenv.wrap_angle(ours[i, 0])
        assert np.abs(got - ours[i]).max() <= 1e-12


def test_cert_callback_on_a_users_continuous_env(zoom):
    from certgym.callbacks import CertCallback

    (scene, system, env), _ = zoom
    model = _model(env)
    cert = CertCallback(
        env=env, system=system, initial_box=ZOOM_BOX, horizon=2, every=64, config=QUICK
    )
    model.learn(128, callback=cert)
    assert cert.results and all(r["escapes"] == 0 for r in cert.results)


def test_verify_app_takes_the_spin_env_with_a_nuisance(spin, tmp_path):
    from pathlib import Path

    from certgym.apps import verify
    from certgym.policy import ship_model

    (_, _, _), model = spin
    path = tmp_path / "spin.zip"
    ship_model(model, path)
    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base=None):
        cfg = compose(
            config_name="verify_app",
            overrides=[
                "env=custom",
                "env.factory._target_=userenv.make_spin",
                f"image_size={N}",
                "horizon=3",
                "env.initial_box={theta:[3.0,3.1],omega:[0.8,1.0]}",
                "env.nuisance={camera_dx:[-0.5,0.5],brightness:[-0.05,0.05]}",
                "env.properties={omega:[-2,2]}",
                f"policy.path={path}",
                "verify=quick",
            ],
        )
    r = verify(cfg, tmp_path / "run")
    assert r.escapes == 0 and r.wrapped == ("theta",)
    assert set(r.nuisance) == {"camera_dx", "brightness"}
    assert "theta" in (tmp_path / "run" / "verify.log").read_text()


# ------------------------------------------------------------------ a user's mistakes

DOT = Canvas(5, 5).disc(2.0, 2.0, 2.2, (0.9, 0.2, 0.1)).sprite()


def _scene(pose, inputs=("depth",), sprite=DOT):
    entity = Entity("dot", sprite, (2.0, 2.0), pose, inputs=inputs)
    return Scene(size=N, state_names=("depth", "v"), entities=[entity], name="zoom")


def _run(zoom, scene=None, system=None, box=ZOOM_BOX, props=None):
    (good_scene, good_system, good_env), _ = zoom
    env = good_env if scene is None else EntityLayerObservation(userenv.Zoom(), scene, ("v",))
    model = _model(good_env)
    return reach(
        model,
        scene or good_scene,
        2,
        box,
        config=QUICK,
        system=system or good_system,
        env=env,
        properties=props,
    )


@pytest.mark.parametrize(
    "make, message",
    [
        (
            lambda: _scene(lambda depth: (5.0, 5.0)),
            r"'dot': pose map must return a Pose, got tuple",
        ),
        (
            lambda: _scene(lambda depth: Pose(tx=ops.stack([depth, depth], -1), ty=5.0)),
            r"'dot': pose map returned tx of shape \(1, 2\)",
        ),
        (lambda: _scene(lambda depth: Pose(), inputs=("dpth",)), r"unknown variables \['dpth'\]"),
    ],
)
def test_a_bad_pose_map_is_named_when_the_env_is_made(make, message):
    with pytest.raises((TypeError, ValueError), match=message):
        EntityLayerObservation(userenv.Zoom(), make(), ("v",)).reset(seed=0)


@pytest.mark.parametrize("value", [1.5, -0.2, math.nan])
def test_a_sprite_outside_0_1_is_refused(value):
    with pytest.raises(ValueError, match=r"Entity 'dot': sprite values must lie in \[0, 1\]"):
        Entity("dot", np.full((4, 3, 3), value), (1.0, 1.0), lambda: Pose())


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"box": {"depth": (2.0, 2.4)}}, r"initial box needs \('depth', 'v'\); missing \['v'\]"),
        ({"box": {"depth": (2.4, 2.0), "v": (0, 0)}}, r"'depth'.*lo=2.4 > hi=2.0"),
        ({"props": {"position": (0, 1)}}, r"property on unknown state variable 'position'"),
        ({"props": {"depth": (3, 1)}}, r"property 'depth' must be \(lo, hi\) with lo <= hi"),
        (
            {
                "system": System(
                    name="z", state_names=("d", "v"), step=userenv.zoom_step, action="box"
                )
            },
            r"the system's state \('d', 'v'\) differs from the scene's \('depth', 'v'\)",
        ),
    ],
)
def test_a_bad_reach_input_is_named(zoom, kw, message):
    with pytest.raises(ValueError, match=message):
        _run(zoom, **kw)


def test_a_system_that_disagrees_with_the_env_shows_escapes(zoom):
    def fast(x, u):  # twice the env's force
        d, v = x[:, 0], x[:, 1]
        v = ops.clip(v + 0.2 * ops.clip(u, -1.0, 1.0), -0.5, 0.5)
        return ops.stack([ops.clip(d + 0.1 * v, 1.0, 4.0), v], -1)

    wrong = System(name="zoom", state_names=("depth", "v"), step=fast, action="box")
    assert _run(zoom, system=wrong).escapes > 0


# ------------------------------------------------------------------ bugs found, now fixed


def test_properties_are_not_verified_when_the_soundness_check_fails(zoom):
    def fast(x, u):
        d, v = x[:, 0], x[:, 1]
        v = ops.clip(v + 0.2 * ops.clip(u, -1.0, 1.0), -0.5, 0.5)
        return ops.stack([ops.clip(d + 0.1 * v, 1.0, 4.0), v], -1)

    wrong = System(name="zoom", state_names=("depth", "v"), step=fast, action="box")
    r = _run(zoom, system=wrong, props={"depth": (1.0, 4.0)})
    assert r.escapes > 0
    assert r.properties[0]["status"] != "verified"


@pytest.mark.parametrize(
    "step",
    [lambda x, u: x[:, 0], lambda x, u: np.stack([x[:, 0], x[:, 1]], -1)],
    ids=["shape", "numpy"],
)
def test_a_bad_system_step_is_named(zoom, step):
    bad = System(name="zoom", state_names=("depth", "v"), step=step, action="box")
    with pytest.raises(ValueError, match=r"System 'zoom'.*step"):
        _run(zoom, system=bad)


def test_discrete_inputs_of_the_wrong_length_are_named(spin):
    (scene, _, env), model = spin
    two = System(
        name="spin",
        state_names=("theta", "omega"),
        step=userenv.spin_step,
        action="discrete",
        inputs=(-1.0, 1.0),
        wrapped=("theta",),
    )
    with pytest.raises(ValueError, match=r"System has 2 inputs"):
        reach(model, scene, 2, SPIN_BOX, config=QUICK, system=two, env=env)


def test_a_pose_map_with_other_parameter_names_is_named():
    scene = _scene(lambda d: Pose(tx=5.0, ty=5.0))
    with pytest.raises(TypeError, match=r"'dot'"):
        EntityLayerObservation(userenv.Zoom(), scene, ("v",)).reset(seed=0)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_a_pose_map_not_written_with_ops_is_named(zoom):
    scene = _scene(lambda depth: Pose(tx=5.0 + np.sin(depth), ty=5.0))
    EntityLayerObservation(userenv.Zoom(), scene, ("v",)).reset(seed=0)  # renders fine
    with pytest.raises(TypeError, match=r"'dot'.*ops"):
        _run(zoom, scene=scene)


def test_a_scale_that_reaches_zero_is_named(zoom):
    scene = _scene(lambda depth: Pose(tx=5.0, ty=5.0, scale=depth - 2.2))
    EntityLayerObservation(userenv.Zoom(), scene, ("v",)).reset(seed=0)  # renders at 2.x
    with pytest.raises(ValueError, match=r"'dot'.*scale"):
        _run(zoom, scene=scene)


def test_a_nan_pose_is_refused():
    scene = _scene(lambda depth: Pose(tx=math.nan, ty=5.0))
    with pytest.raises(ValueError, match=r"'dot'"):
        EntityLayerObservation(userenv.Zoom(), scene, ("v",)).reset(seed=0)


def test_a_sprite_error_names_the_value():
    with pytest.raises(ValueError, match=r"1\.5"):
        Entity("dot", np.full((4, 3, 3), 1.5), (1.0, 1.0), lambda: Pose())


class _Half(__import__("gymnasium").ActionWrapper):
    """A user's action wrapper between the pixel wrapper and the base env: halves the action."""

    def action(self, action):
        return 0.5 * np.asarray(action)


def test_an_action_wrapper_beneath_the_observation_wrapper_is_refused(zoom):
    (scene, system, _), _ = zoom
    env = EntityLayerObservation(_Half(userenv.Zoom()), scene, ("v",))
    box = {"depth": (2.0, 2.4), "v": (0.0, 0.0)}
    # the sampled check steps env.unwrapped, which the System models: the wrapper's halving
    # would be in neither the bounds nor the check (before: 0 escapes, and boxes the deployed
    # loop leaves from the corner (2.0, 0)), so the run is refused
    with pytest.raises(ValueError, match=r"wrapper _Half beneath"):
        reach(_model(env), scene, 4, box, config=QUICK, system=system, env=env)


class _HalfStep(__import__("gymnasium").Wrapper):
    """The same halving written as a plain Wrapper's step: not an ActionWrapper, as harmful."""

    def step(self, action):
        return self.env.step(0.5 * np.asarray(action))


def test_only_wrappers_that_pass_the_step_through_may_sit_beneath(zoom):
    (scene, system, _), _ = zoom
    gym = __import__("gymnasium")
    box = {"depth": (2.0, 2.4), "v": (0.0, 0.0)}
    env = EntityLayerObservation(_HalfStep(userenv.Zoom()), scene, ("v",))
    with pytest.raises(ValueError, match=r"wrapper _HalfStep beneath"):
        reach(_model(env), scene, 1, box, config=QUICK, system=system, env=env)
    # Gymnasium's bookkeeping wrappers change neither the action nor the state
    inner = gym.wrappers.OrderEnforcing(gym.wrappers.TimeLimit(userenv.Zoom(), 50))
    env = EntityLayerObservation(inner, scene, ("v",))
    r = reach(_model(env), scene, 1, box, config=QUICK, system=system, env=env)
    assert r.escapes == 0


def test_an_env_without_unwrapped_state_is_named():
    class Elsewhere(userenv.Zoom):
        def reset(self, *, seed=None, options=None):
            out = super().reset(seed=seed)
            self.s = self.__dict__.pop("state")
            return out

    scene = userenv.zoom_scene(N)
    with pytest.raises(Exception, match=r"state_fn"):
        EntityLayerObservation(Elsewhere(), scene, ("v",)).reset(seed=0)


def test_a_two_component_box_action_is_refused(zoom):
    (scene, _, _), _ = zoom

    class Zoom2D(userenv.Zoom):
        action_space = __import__("gymnasium").spaces.Box(-1.0, 1.0, (2,), np.float32)

        def step(self, action):
            a = np.asarray(action, dtype=np.float64).reshape(-1)
            return super().step(np.array([a[0] - a[1]]))

    def step(x, u):  # what a user might hope for: both components
        return userenv.zoom_step(x, u[:, 0] - u[:, 1])

    env = EntityLayerObservation(Zoom2D(), scene, ("v",))
    system = System(name="zoom2d", state_names=("depth", "v"), step=step, action="box")
    with pytest.raises(ValueError, match=r"Box action has 2 components"):
        reach(_model(env), scene, 2, ZOOM_BOX, config=QUICK, system=system, env=env)
