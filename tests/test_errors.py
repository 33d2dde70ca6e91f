"""Every user-facing error message that no other test covers: the exception type, and that the
message names the bad value (or, where there is no value to name, says what is wrong)."""

from __future__ import annotations

import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from certgym.bounds import DTYPE, Box, Interval, LinearBounds
from certgym.callbacks import CertCallback, ProgressCallback
from certgym.perception import flat_observation, observation_bounds
from certgym.policy import Network, crown, extract_actor, policy_kwargs
from certgym.policy.sb3 import CenteredExtractor, action_kind
from certgym.reach import ReachConfig, reach
from certgym.scene import make_scene
from certgym.scene.scene import Entity, Scene, render
from certgym.scene.sprites import Canvas, as_sprite
from certgym.scene.transforms import Pose
from certgym.wrappers import EntityLayerObservation

warnings.filterwarnings("ignore", category=UserWarning)


def _dot(name="dot", pivot=(0.5, 0.5), pose=Pose):
    """A 1 x 1 opaque texel."""
    return Entity(name, torch.ones(4, 1, 1, dtype=DTYPE), pivot, pose)


# ------------------------------------------------------------------------------ scene, sprites


def _glow():
    s = torch.zeros(4, 2, 2, dtype=DTYPE)
    s[0], s[3] = 0.5, 0.2  # red 0.5 over alpha 0.2: not premultiplied
    return s


SCENE_CASES = {
    "entity-pivot-scalar": (
        lambda: _dot(pivot=1.5),
        ValueError,
        r"Entity 'dot': pivot must be \(x, y\), got 1.5",
    ),
    "entity-pivot": (
        lambda: _dot(pivot=(1.0, 2.0, 3.0)),
        ValueError,
        r"Entity 'dot': pivot must be \(x, y\), got \(1.0, 2.0, 3.0\)",
    ),
    "entity-pose": (
        lambda: _dot(pose="spin"),
        TypeError,
        "Entity 'dot': pose must be callable, got 'spin'",
    ),
    "duplicate-state-names": (
        lambda: Scene(8, ("x", "x"), []),
        ValueError,
        r"duplicate state names in \('x', 'x'\)",
    ),
    "background": (
        lambda: Scene(8, ("x",), [], background=(1.0, 1.0)),
        ValueError,
        r"background must be an RGB triple, got \(1.0, 1.0\)",
    ),
    "nuisance-infinite": (
        lambda: make_scene("pendulum", 10, nuisance={"camera_dx": (0.0, float("inf"))}),
        ValueError,
        r"nuisance 'camera_dx' needs a finite lo <= hi, got \(0.0, inf\)",
    ),
    "nuisance-nan": (
        lambda: make_scene("pendulum", 10, nuisance={"brightness": (float("nan"), 0.1)}),
        ValueError,
        r"nuisance 'brightness' needs a finite lo <= hi, got \(nan, 0.1\)",
    ),
    "duplicate-entity-names": (
        lambda: Scene(8, ("x",), [_dot(), _dot()]),
        ValueError,
        r"duplicate entity names in \['dot', 'dot'\]",
    ),
    "not-an-entity": (
        lambda: Scene(8, ("x",), [_dot(), "rod"]),
        TypeError,
        "Scene: entity 1 is str, not an Entity",
    ),
    "nuisance-batch-shape": (
        lambda: render(
            make_scene("pendulum", 10, nuisance={"camera_dx": (-1.0, 1.0)}),
            torch.zeros(3, 2, dtype=DTYPE),
            torch.zeros(3, 2, dtype=DTYPE),
        ),
        ValueError,
        r"nuisance must have shape \(3, 1\) for \('camera_dx',\), got \(3, 2\)",
    ),
    "canvas-size": (lambda: Canvas(0, 3), ValueError, "size must be positive integers, got 0 x 3"),
    "canvas-float": (lambda: Canvas(2.5, 3), ValueError, "got 2.5 x 3"),
    "canvas-colour-range": (
        lambda: Canvas(2, 2).disc(1.0, 1.0, 1.0, (1.0, 0.0, 1.5)),
        ValueError,
        r"colour must be 3 numbers in \[0, 1\], got \(1.0, 0.0, 1.5\)",
    ),
    "canvas-colour-length": (
        lambda: Canvas(2, 2).rect(0.0, 0.0, 1.0, 1.0, (1.0, 0.0, 0.0, 1.0)),
        ValueError,
        r"colour must be 3 numbers in \[0, 1\], got \(1.0, 0.0, 0.0, 1.0\)",
    ),
    "sprite-not-premultiplied": (
        lambda: as_sprite(_glow(), "glow"),
        ValueError,
        "Entity 'glow': premultiplied sprite has colour above alpha; pass premultiplied=False",
    ),
}


@pytest.mark.parametrize("case", sorted(SCENE_CASES))
def test_scene_and_sprite_errors(case):
    fn, exc, match = SCENE_CASES[case]
    with pytest.raises(exc, match=match):
        fn()


def test_straight_alpha_sprite_is_accepted():
    """The remedy the premultiplied-sprite error suggests works."""
    s = as_sprite(_glow(), "glow", premultiplied=False)
    assert torch.allclose(s[0], torch.full((2, 2), 0.1, dtype=DTYPE))


# ------------------------------------------------------------------------------ wrappers


def test_wrapper_needs_a_gymnasium_env():
    with pytest.raises(TypeError, match="env must be a gymnasium.Env, got 'Pendulum-v1'"):
        EntityLayerObservation("Pendulum-v1", make_scene("pendulum", 10))


# ------------------------------------------------------------------------------ bounds

_BOX = Box([0.0, 0.0], [1.0, 1.0])
_X = LinearBounds.variables(_BOX)  # shape (1, 2)
_I = Interval(torch.zeros(2, dtype=DTYPE), torch.ones(2, dtype=DTYPE))

BOUNDS_CASES = {
    "box-names": (
        lambda: Box([0.0, 0.0], [1.0, 1.0], names=("theta",)),
        r"Box: 1 names \('theta',\) for 2 dimensions",
    ),
    "interval-shape": (
        lambda: LinearBounds(
            _X.lA, _X.lb, _X.uA, _X.ub, _BOX, torch.zeros(1, 3, dtype=DTYPE), _X.hi
        ),
        r"interval of shape \(1, 3\) for bounds of shape \(1, 2\)",
    ),
    "constant-broadcast": (
        lambda: _X + torch.zeros(1, 2, 3, dtype=DTYPE),
        r"constant of shape \(1, 2, 3\) does not broadcast to bounds of shape \(1, 2\)",
    ),
    "power": (lambda: _X**3, "LinearBounds: only the power 2 is supported, got 3"),
    "index-drops-batch": (
        lambda: _X[0],
        "LinearBounds: index 0 must keep the leading batch dimension",
    ),
    "index-tuple-drops-batch": (
        lambda: _X[0, :],
        r"index \(0, slice\(None, None, None\)\) must keep the leading batch dimension",
    ),
    "reshape-drops-batch": (
        lambda: _X.reshape(2, 1),
        r"reshape to \(2, 1\) must keep the batch dimension",
    ),
    "sum-over-batch": (lambda: _X.sum(0), "cannot sum over the batch dimension"),
    "sum-over-batch-negative": (lambda: _X.sum(-2), "cannot sum over the batch dimension"),
    "stack-along-batch": (
        lambda: LinearBounds.stack([_X, _X], 0),
        "cannot stack or concatenate along the batch dimension",
    ),
    "cat-along-batch": (
        lambda: LinearBounds.cat([_X, _X], 0),
        "cannot stack or concatenate along the batch dimension",
    ),
    "interval-lo-hi-shape": (
        lambda: Interval(torch.zeros(2, dtype=DTYPE), torch.zeros(3, dtype=DTYPE)),
        r"Interval: lo has shape \(2,\), hi \(3,\)",
    ),
    "interval-divide-by-0": (lambda: _I / 0.0, "Interval: division by the constant 0"),
    "interval-divide-by-tensor-with-0": (
        lambda: _I / torch.tensor([1.0, 0.0], dtype=DTYPE),
        "Interval: division by the constant 0",
    ),
    "interval-power": (lambda: _I**0.5, "Interval: only the power 2 is supported, got 0.5"),
}


@pytest.mark.parametrize("case", sorted(BOUNDS_CASES))
def test_bounds_errors(case):
    fn, match = BOUNDS_CASES[case]
    with pytest.raises(ValueError, match=match):
        fn()


# ------------------------------------------------------------------------------ CROWN

CROWN_CASES = {
    "conv-channels": (
        lambda: Network(nn.Conv2d(2, 3, 3), (3, 5, 5)),
        r"Conv2d layer Conv2d\(2, 3.* receives an input of shape \(3, 5, 5\)",
    ),
    "conv-flat-input": (
        lambda: Network(nn.Conv2d(2, 3, 3), (10,)),
        r"Conv2d layer .* receives an input of shape \(10,\)",
    ),
    "conv-padding-same": (
        lambda: Network(nn.Conv2d(2, 3, 3, padding="same"), (2, 5, 5)),
        "Unsupported Conv2d padding 'same'/'zeros'",
    ),
    "conv-padding-mode": (
        lambda: Network(nn.Conv2d(2, 3, 3, padding=1, padding_mode="reflect"), (2, 5, 5)),
        r"Unsupported Conv2d padding \(1, 1\)/'reflect'",
    ),
    "flatten-start": (
        lambda: Network(nn.Flatten(0), (2, 5, 5)),
        r"Only Flatten\(start_dim=1, end_dim=-1\) is supported, got Flatten\(start_dim=0, "
        r"end_dim=-1\)",
    ),
    "flatten-end": (
        lambda: Network(nn.Flatten(1, 2), (2, 5, 5)),
        r"got Flatten\(start_dim=1, end_dim=2\)",
    ),
    "spec-outputs": (
        lambda: crown(Network(nn.Linear(2, 3), (2,)), _X, C=torch.eye(2)),
        r"crown: C must be \(c, 3\) or \(1, c, 3\) for 3 outputs and batch 1, got \(2, 2\)",
    ),
    "spec-batch": (
        lambda: crown(Network(nn.Linear(2, 3), (2,)), _X, C=torch.zeros(4, 1, 3)),
        r"crown: C must be \(c, 3\) or \(1, c, 3\) for 3 outputs and batch 1, got \(4, 1, 3\)",
    ),
}


@pytest.mark.parametrize("case", sorted(CROWN_CASES))
def test_crown_errors(case):
    fn, match = CROWN_CASES[case]
    with pytest.raises(ValueError, match=match):
        fn()


def test_crown_observation_feature_count_is_named():
    scene = make_scene("pendulum", 8)
    obs = observation_bounds(scene, Box([0.0, 0.0], [0.01, 0.0]))
    obs = flat_observation(obs, ("theta_dot",))  # 3 x 8 x 8 + 1 = 193 features
    with pytest.raises(
        ValueError,
        match=re.escape(
            "the observation has 193 features but the network expects an input of shape (5,)"
        ),
    ):
        crown(Network(nn.Linear(5, 2), (5,)), obs)


# ------------------------------------------------------------------------------ SB3


class _VecEnv(gym.Env):
    """A 3-feature environment with a configurable action space."""

    observation_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class _MultiDiscreteEnv(_VecEnv):
    action_space = spaces.MultiDiscrete([2, 3])


class _DictEnv(_VecEnv):
    observation_space = spaces.Dict({"a": spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)})


class _OwnExtractor(BaseFeaturesExtractor):
    def __init__(self, observation_space):
        super().__init__(observation_space, features_dim=3)
        self.linear = nn.Linear(3, 3)

    def forward(self, x):
        return self.linear(x)


def _ppo(env, policy="MlpPolicy", **kw):
    return PPO(
        policy,
        env,
        policy_kwargs={**policy_kwargs("tiny"), **kw},
        device="cpu",
        seed=0,
        n_steps=64,
    )


def test_centered_extractor_sizes_are_named():
    space = spaces.Box(0.0, 1.0, (5,), dtype=np.float32)
    with pytest.raises(ValueError, match="reference and scale need 5 values, got 4 and 4"):
        CenteredExtractor(space, np.zeros(4))
    with pytest.raises(ValueError, match="reference and scale need 5 values, got 5 and 3"):
        CenteredExtractor(space, np.zeros(5), np.ones(3))


def test_unknown_activation_is_named():
    with pytest.raises(ValueError, match=r"unknown activation 'gelu'; choose one of \['leaky"):
        policy_kwargs("tiny", activation="gelu")


def test_unsupported_action_space_is_named():
    model = _ppo(_MultiDiscreteEnv())
    with pytest.raises(ValueError, match=r"unsupported action space MultiDiscrete\(\[2 3\]\)"):
        action_kind(model)
    with pytest.raises(ValueError, match=r"unsupported action space MultiDiscrete"):
        extract_actor(model)


def test_dict_observations_are_refused():
    model = _ppo(_DictEnv(), "MultiInputPolicy")
    with pytest.raises(ValueError, match=r"Dict observations \(MultiInputPolicy\)"):
        extract_actor(model)


def test_unsupported_features_extractor_is_named():
    model = _ppo(_VecEnv(), features_extractor_class=_OwnExtractor)
    with pytest.raises(ValueError, match="unsupported features extractor _OwnExtractor"):
        extract_actor(model)


# ------------------------------------------------------------------------------ callbacks


def test_callback_arguments_are_named():
    box = {"theta": (0.0, 0.1), "theta_dot": (0.0, 0.0)}
    with pytest.raises(ValueError, match="CertCallback: horizon must be >= 1, got 0"):
        CertCallback("pendulum", 10, box, horizon=0)
    with pytest.raises(ValueError, match="ProgressCallback: every must be positive, got 0"):
        ProgressCallback(100, every=0)
    with pytest.raises(ValueError, match="ProgressCallback: every must be positive, got -5"):
        ProgressCallback(100, every=-5)


# ------------------------------------------------------------------------------ reach

_PBOX = [[0.1, 0.2], [0.0, 0.0]]


def _torch_policy():
    return nn.Sequential(nn.Linear(3 * 10 * 10 + 1, 1))


def _reach_with(config):
    return reach(_torch_policy(), make_scene("pendulum", 10), 1, _PBOX, action="box", config=config)


REACH_CASES = {
    "torch-policy-without-action": (
        lambda: reach(_torch_policy(), make_scene("pendulum", 10), 1, _PBOX),
        ValueError,
        "a torch policy needs action='box' or action='discrete'",
    ),
    "torch-policy-bad-action": (
        lambda: reach(_torch_policy(), make_scene("pendulum", 10), 1, _PBOX, action="cont"),
        ValueError,
        "a torch policy needs action='box' or action='discrete', got 'cont'",
    ),
    "policy-type": (
        lambda: reach("ppo.zip", make_scene("pendulum", 10), 1, _PBOX),
        TypeError,
        "policy must be an SB3 model or a torch module, got str",
    ),
    "partition": (
        lambda: _reach_with(ReachConfig(partition="grid")),
        ValueError,
        "partition must be one of \\('uniform', 'refine'\\), got 'grid'",
    ),
    "partitions-zero": (
        lambda: _reach_with(ReachConfig(partitions=0)),
        ValueError,
        "ReachConfig: partitions must be an integer >= 1, got 0",
    ),
    "partitions-float": (
        lambda: _reach_with(ReachConfig(partitions=2.0)),
        ValueError,
        "ReachConfig: partitions must be an integer >= 1, got 2.0",
    ),
    "initial-box-missing": (
        lambda: reach(
            _torch_policy(), make_scene("pendulum", 10), 1, {"theta": (0.1, 0.2)}, action="box"
        ),
        ValueError,
        r"initial box needs \('theta', 'theta_dot'\); missing \['theta_dot'\], unknown \[\]",
    ),
    "initial-box-unknown": (
        lambda: reach(
            _torch_policy(),
            make_scene("pendulum", 10),
            1,
            {"theta": (0.1, 0.2), "theta_dot": (0.0, 0.0), "omega": (0.0, 0.0)},
            action="box",
        ),
        ValueError,
        r"missing \[\], unknown \['omega'\]",
    ),
}


@pytest.mark.parametrize("case", sorted(REACH_CASES))
def test_reach_errors(case):
    fn, exc, match = REACH_CASES[case]
    with pytest.raises(exc, match=match):
        fn()
