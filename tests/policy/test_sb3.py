"""extract_actor computes exactly what SB3's predict(deterministic=True) computes, and CROWN
on it, fed by real observation bounds, is sound."""

from __future__ import annotations

import copy
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from helpers import assert_network_sound, random_affine, random_box, sample_box, sample_inside
from stable_baselines3 import A2C, PPO
from torch import nn

from certgym.bounds import DTYPE, Box
from certgym.envs import make_env
from certgym.perception import flat_observation, observation_bounds
from certgym.policy import Network, crown, extract_actor, policy_kwargs
from certgym.policy.sb3 import CenteredExtractor, scratch

warnings.filterwarnings("ignore", category=UserWarning)


def _model(env, policy="MlpPolicy", preset="tiny", **kw):
    return PPO(
        policy, env, policy_kwargs={**policy_kwargs(preset), **kw}, device="cpu", seed=0, n_steps=64
    )


def _random_obs(env, n, seed=0):
    rng = np.random.default_rng(seed)
    space = env.observation_space
    lo = np.where(np.isfinite(space.low), space.low, -3.0)
    hi = np.where(np.isfinite(space.high), space.high, 3.0)
    return (lo + rng.random((n,) + space.shape) * (hi - lo)).astype(space.dtype)


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "acrobot"])
def test_mlp_actor_equals_predict(name):
    env = make_env(name, image_size=12)
    model = _model(env, preset="sb3")
    # perturb the weights so that the test is not about a fresh initialisation
    with torch.no_grad():
        for p in model.policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    actor = extract_actor(model)
    obs = _random_obs(env, 256)
    action, _ = model.predict(obs, deterministic=True)
    out = actor(torch.as_tensor(obs))
    if isinstance(env.action_space, spaces.Box):
        assert np.array_equal(out.numpy(), action)
        assert (np.abs(action) <= 2.0).all() and (np.abs(action) == 2.0).any()  # the clip is in
    else:
        assert np.array_equal(out.argmax(-1).numpy(), action)


CNN_SIZE = 36  # the smallest image NatureCNN (CnnPolicy) accepts


def _cnn_model(env):
    return PPO(
        "CnnPolicy",
        env,
        policy_kwargs={
            "normalize_images": False,
            "features_extractor_kwargs": {"features_dim": 32},
        },
        device="cpu",
        seed=0,
        n_steps=64,
    )


@pytest.mark.parametrize("name", ["pendulum", "cartpole"])
def test_cnn_actor_equals_predict(name):
    env = make_env(name, image_size=CNN_SIZE, velocities=False, flatten=False)
    model = _cnn_model(env)
    actor = extract_actor(model)
    obs = _random_obs(env, 32)
    action, _ = model.predict(obs, deterministic=True)
    out = actor(torch.as_tensor(obs))
    if isinstance(env.action_space, spaces.Box):
        assert np.allclose(out.numpy(), action, atol=1e-6)
    else:
        assert np.array_equal(out.argmax(-1).numpy(), action)
    # and CROWN accepts it
    net = Network(actor, env.observation_space.shape)
    assert net(torch.as_tensor(obs)).shape[0] == 32


class UInt8Images(gym.Env):
    """A uint8 image environment: SB3 divides these by 255, so the extracted actor must too."""

    observation_space = spaces.Box(0, 255, (3, 36, 36), dtype=np.uint8)
    action_space = spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_uint8_image_normalisation_is_extracted():
    model = PPO(
        "CnnPolicy",
        UInt8Images(),
        device="cpu",
        seed=0,
        n_steps=64,
        policy_kwargs={"features_extractor_kwargs": {"features_dim": 16}},
    )
    actor = extract_actor(model)
    obs = np.stack([UInt8Images.observation_space.sample() for _ in range(16)])
    action, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(actor(torch.as_tensor(obs).float()).argmax(-1).numpy(), action)


def test_paper_preset_is_six_linear_layers():
    env = make_env("pendulum", image_size=10)
    actor = extract_actor(_model(env, preset="paper6"))
    assert sum(isinstance(m, nn.Linear) for m in actor) == 6
    with pytest.raises(ValueError, match="unknown network preset 'huge'"):
        policy_kwargs("huge")


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "acrobot"])
def test_crown_on_sb3_policy_with_observation_bounds_is_sound(name):
    env = make_env(name, image_size=16)
    model = _model(env, preset="sb3")
    with torch.no_grad():
        for p in model.policy.parameters():
            p.mul_(3.0)  # a sharper policy than a fresh one
    actor = extract_actor(model)
    net = Network(actor, env.observation_space.shape)
    scene = env.scene
    n = len(scene.state_names)
    lo = torch.zeros(n, dtype=DTYPE)
    hi = torch.zeros(n, dtype=DTYPE)
    lo[0], hi[0] = 0.1, 0.1 + math.radians(4)
    lo[n - 1], hi[n - 1] = -0.3, 0.3  # a velocity
    box = Box(lo, hi)
    obs_b = flat_observation(observation_bounds(scene, box, deployed=True), env.velocities)
    out = crown(net, obs_b)
    z = box.sample(1500, generator=torch.Generator().manual_seed(0))
    obs = env.observe(z[0].numpy())
    y = actor(torch.as_tensor(obs)).to(DTYPE)
    L, U = out.evaluate(z)
    # the float32 actor differs from the real-valued one by float32 rounding (~1e-6)
    assert (L[0] - 1e-5 - y).max() <= 0 and (y - U[0] - 1e-5).max() <= 0
    # the real-valued network (float64, decided exactly where float64 says out): tolerance 0
    obs64 = torch.as_tensor(obs, dtype=DTYPE)
    assert_network_sound(actor, obs64[None], net(obs64)[None], out, z, what="actor output")


def test_unsupported_models_are_named():
    env = make_env("pendulum", image_size=10)
    with pytest.raises(ValueError, match="expected an actor-critic policy"):
        extract_actor(object())
    model = _model(env)
    model.policy._squash_output = True  # what use_sde=True, squash_output=True sets
    with pytest.raises(ValueError, match="squash_output"):
        extract_actor(model)


@pytest.mark.parametrize("name", ["pendulum", pytest.param("cartpole", marks=pytest.mark.slow)])
def test_crown_on_cnn_policy_actor_is_sound(name):
    """CROWN on the NatureCNN actor of a CnnPolicy, from dense LinearBounds around a real
    observation: every input between the lower and upper input functions (the extremes
    included) at every sampled point of the box gives actor outputs within the output bounds."""
    env = make_env(name, image_size=CNN_SIZE, velocities=False, flatten=False)
    model = _cnn_model(env)
    with torch.no_grad():
        for p in model.policy.parameters():
            p.mul_(2.0)  # a sharper policy than a fresh one: more unstable ReLUs
    actor = extract_actor(model)
    shape = env.observation_space.shape  # (3, 36, 36)
    state = np.zeros(len(env.scene.state_names))
    state[0] = 0.3  # a position or angle away from the rest state
    obs = torch.as_tensor(env.observe(state), dtype=DTYPE)  # (1, 3, 36, 36)
    g = torch.Generator().manual_seed(0)
    box = random_box(3, g, 0.2)
    n = math.prod(shape)
    x = random_affine(box, n, g, scale=0.01, slack=0.5) + obs.reshape(1, n)
    x = x.reshape((box.batch,) + shape)
    net = Network(actor, shape)
    out = crown(net, x)
    assert out.shape == (box.batch, net.output_shape[0])
    z = sample_box(box, 60, g)  # every corner, then uniform points
    v = sample_inside(x, z, g)  # (B, m, 3, 36, 36), a third at each input extreme
    B, m = v.shape[:2]
    actor64 = copy.deepcopy(actor).double()
    y = actor64(v.reshape((B * m,) + shape)).reshape(B, m, -1)
    # the float64 actor is the function CROWN bounds
    assert torch.allclose(y, net(v.reshape((B * m,) + shape)).reshape(B, m, -1), rtol=0, atol=1e-12)
    assert_network_sound(actor, v, y, out, z, what="actor output")
    assert (out.upper() > out.lower()).all()  # the inputs really vary


def _equals_predict(model, env, n: int, seed: int):
    """The extracted actor's actions are predict's on n random observations, bit for bit
    (Box: the clipped actions; Discrete: the argmax of the logits); returns the actor, the
    observations and predict's actions."""
    actor = extract_actor(model)
    obs = _random_obs(env, n, seed=seed)
    action, _ = model.predict(obs, deterministic=True)
    out = actor(torch.as_tensor(obs))
    if isinstance(env.action_space, spaces.Box):
        assert np.array_equal(out.numpy(), action)
    else:
        assert np.array_equal(out.argmax(-1).numpy(), action)
    return actor, obs, action


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "acrobot"])
def test_centered_actor_equals_predict(name):
    """Through CenteredExtractor (reference subtracted, pixels and velocities scaled), the
    extracted actor gives exactly SB3's deterministic action."""
    env = make_env(name, image_size=12)
    model = PPO(
        "MlpPolicy",
        env,
        policy_kwargs=policy_kwargs("sb3", center=env),
        device="cpu",
        seed=0,
        n_steps=64,
    )
    assert isinstance(model.policy.pi_features_extractor, CenteredExtractor)
    with torch.no_grad():
        for p in model.policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    actor, _, action = _equals_predict(model, env, 256, seed=1)
    if isinstance(env.action_space, spaces.Box):
        assert (np.abs(action) == env.action_space.high).any()  # the clip is exercised


class SpaceEnv(gym.Env):
    """An environment with the given spaces, observations drawn from the observation space."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def _crown_sound(actor, obs, g, width=0.05):
    """CROWN's bounds on `actor` from dense LinearBounds around the observation `obs` hold, at
    tolerance 0, at sampled points between the input's lower and upper functions: against the
    actor module itself run in float64 (not `Network`'s own model of it), entries float64
    cannot decide by the exact network (`assert_network_sound`); returns the bounds."""
    shape = tuple(obs.shape)
    n = math.prod(shape)
    box = random_box(2, g, width)
    centre = torch.as_tensor(obs, dtype=DTYPE).reshape(1, n)
    x = (random_affine(box, n, g, scale=0.01, slack=0.5) + centre).reshape((box.batch,) + shape)
    net = Network(actor, shape)
    out = crown(net, x)
    z = sample_box(box, 64, g)
    v = sample_inside(x, z, g)
    B, m = v.shape[:2]
    with torch.no_grad():
        y = copy.deepcopy(actor).double()(v.reshape((B * m,) + shape)).reshape(B, m, -1)
    assert_network_sound(actor, v, y, out, z)
    return out


def test_uint8_normalisation_divides_as_sb3_does():
    """SB3 divides uint8 images by 255; a product with the float32 nearest 1/255 rounds 126 of
    the 256 pixel values differently, which the actor's outputs then show. The extracted actor
    divides: its actions equal predict's bit for bit, and CROWN on it is sound."""
    space = spaces.Box(0, 255, (3, 8, 8), np.uint8)
    act = spaces.Box(-1e3, 1e3, (2,), np.float32)  # wide: no action is clipped
    model = PPO("MlpPolicy", SpaceEnv(space, act), device="cpu", seed=0, n_steps=64)
    with torch.no_grad():
        for p in model.policy.parameters():
            p.add_(0.3 * torch.randn_like(p))
    actor = extract_actor(model)
    pixels = torch.arange(256, dtype=torch.float32)
    assert torch.equal(actor[0](pixels), pixels / 255.0)
    obs = np.random.default_rng(0).integers(0, 256, (1000,) + space.shape).astype(np.uint8)
    action, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(actor(torch.as_tensor(obs).float()).numpy(), action)
    _crown_sound(actor, obs[0].astype(np.float64), torch.Generator().manual_seed(0), width=2.0)


def test_float64_action_bounds_clip_exactly():
    """SB3 clips the float32 mean to a float64 action space's bounds in float64: a saturated
    action is the bound itself (0.7), not the float32 nearest it (0.69999999 < 0.7). The
    extracted actor clips alike, and CROWN's bounds contain predict's clipped actions."""
    obs_space = spaces.Box(-1.0, 1.0, (6,), np.float32)
    act = spaces.Box(np.array([-0.7, 0.1]), np.array([0.7, 2.3]), dtype=np.float64)
    model = PPO("MlpPolicy", SpaceEnv(obs_space, act), device="cpu", seed=0, n_steps=64)
    with torch.no_grad():
        for p in model.policy.parameters():
            p.add_(0.5 * torch.randn_like(p))
        model.policy.action_net.bias.add_(torch.tensor([3.0, 3.0]))  # most actions at high
    actor = extract_actor(model)
    obs = np.random.default_rng(0).uniform(-1, 1, (1000, 6)).astype(np.float32)
    action, _ = model.predict(obs, deterministic=True)
    assert action.dtype == np.float64 and (action == act.high).any()
    assert np.array_equal(actor(torch.as_tensor(obs)).numpy(), action)
    g = torch.Generator().manual_seed(0)
    at_high = obs[(action == act.high).all(1)][:3]
    assert len(at_high) == 3
    for o in at_high:
        out = _crown_sound(actor, o.astype(np.float64), g, width=1e-3)
        a = torch.as_tensor(model.predict(o, deterministic=True)[0])
        assert (out.lower() <= a).all() and (a <= out.upper()).all()


def test_non_box_observations_are_refused():
    """SB3 one-hot encodes Discrete and MultiDiscrete observations; the actor does not model
    that, so only Box observations are taken."""
    for space in (spaces.Discrete(5), spaces.MultiDiscrete([3, 2]), spaces.MultiBinary(4)):
        model = PPO("MlpPolicy", SpaceEnv(space, spaces.Discrete(2)), device="cpu", n_steps=64)
        with pytest.raises(ValueError, match=f"{type(space).__name__} observations"):
            extract_actor(model)


def test_overrides_of_the_predict_path_are_refused():
    """A policy, features extractor or mlp_extractor of a subclass that changes what predict
    computes is refused by name, not modelled as SB3's own."""
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor

    class Doubled(FlattenExtractor):
        def forward(self, observations):
            return 2.0 * super().forward(observations)

    class Flipped(ActorCriticPolicy):
        def _predict(self, observation, deterministic=False):
            return 1 - super()._predict(observation, deterministic)

    class Actor(nn.Module):  # SB3's documented custom network: policy_net, value_net
        def __init__(self, n):
            super().__init__()
            self.latent_dim_pi = self.latent_dim_vf = 4
            self.policy_net = nn.Sequential(nn.Linear(n, 4), nn.ReLU())
            self.value_net = nn.Sequential(nn.Linear(n, 4), nn.ReLU())

        def forward_actor(self, features):
            return self.policy_net(-features)

        def forward_critic(self, features):
            return self.value_net(features)

        def forward(self, features):
            return self.forward_actor(features), self.forward_critic(features)

    class Custom(ActorCriticPolicy):
        def _build_mlp_extractor(self):
            self.mlp_extractor = Actor(self.features_dim)

    env = make_env("cartpole", image_size=8)
    cases = [
        ("MlpPolicy", {"features_extractor_class": Doubled}, "Doubled overrides"),
        (Flipped, {}, "Flipped overrides ActorCriticPolicy._predict"),
        (Custom, {}, "unsupported mlp_extractor Actor"),
    ]
    for policy, kw, message in cases:
        model = PPO(policy, env, policy_kwargs={**policy_kwargs("tiny"), **kw}, device="cpu")
        with pytest.raises(ValueError, match=message):
            extract_actor(model)


CONFIGS = {
    "ppo-list-relu": (PPO, "cartpole", {"net_arch": [16, 8], "activation_fn": nn.ReLU}),
    "a2c-dict-tanh": (A2C, "pendulum", {"net_arch": {"pi": [16], "vf": [8]}}),
    "ppo-leaky-unshared": (
        PPO,
        "acrobot",
        {"activation_fn": nn.LeakyReLU, "share_features_extractor": False},
    ),
    "a2c-sigmoid-no-ortho": (
        A2C,
        "cartpole",
        {"net_arch": [8, 8], "activation_fn": nn.Sigmoid, "ortho_init": False},
    ),
    "ppo-sde-relu": (PPO, "pendulum", {"net_arch": [16], "activation_fn": nn.ReLU}),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_configurations_equal_predict_and_bound_soundly(name):
    """Across algorithms, net_arch forms, activations, unshared extractors, ortho_init and
    gSDE (on envs with their velocity features), the extracted actor's actions are predict's
    on 1000 observations (bit for bit; Discrete: the same action), and CROWN on it is sound."""
    algo, env_name, kw = CONFIGS[name]
    env = make_env(env_name, image_size=8)
    sde = {"use_sde": True} if "sde" in name else {}
    model = algo("MlpPolicy", env, policy_kwargs=kw, device="cpu", seed=0, n_steps=64, **sde)
    with torch.no_grad():
        for p in model.policy.parameters():
            p.add_(0.5 * torch.randn_like(p))
    actor, obs, _ = _equals_predict(model, env, 1000, seed=2)
    _crown_sound(actor, obs[0].astype(np.float64), torch.Generator().manual_seed(1))


@pytest.mark.parametrize("act", [nn.ELU, nn.GELU, nn.SiLU])
def test_unsupported_activations_are_refused_by_name(act):
    """CROWN has no relaxation for ELU, GELU or SiLU: the actor's Network is refused, naming
    the layer, rather than bounded as something else."""
    env = make_env("cartpole", image_size=8)
    kw = {"net_arch": [8], "activation_fn": act}
    model = PPO("MlpPolicy", env, policy_kwargs=kw, device="cpu", n_steps=64)
    with pytest.raises(ValueError, match=f"Unsupported layer for CROWN: {act.__name__}"):
        Network(extract_actor(model), env.observation_space.shape)


@pytest.mark.parametrize("scale_pixels", [1.0, 0.25])
def test_centered_extractor_computes_obs_minus_reference_times_scale_bit_for_bit(scale_pixels):
    """The extractor multiplies only from its first scale that is not 1 on; the floats are
    (obs - reference) * scale's, bit for bit, on random, signed-zero, subnormal, huge and
    infinite observations, whether the pixels' scale is 1 or not; and the same where a
    `scratch` batch lies (gradients off; once only), which is otherwise left unchanged."""
    g = torch.Generator().manual_seed(0)
    n = 30
    ref = torch.rand(n, generator=g)
    scale = torch.full((n,), scale_pixels)
    scale[-3:] = torch.tensor([0.1, 1.0, 3.0])  # the velocities' (one of them 1)
    ext = CenteredExtractor(spaces.Box(-np.inf, np.inf, (n,), np.float32), ref, scale)
    obs = torch.randn(64, n, generator=g) * 10.0 ** torch.randint(-40, 39, (64, n))
    obs[0], obs[1, :4] = ref, torch.tensor([-0.0, 1e-45, float("inf"), -3e38])
    want = (obs - ref) * scale
    kept = obs.clone()
    got = ext(obs)
    assert torch.equal(got.view(torch.int32), want.view(torch.int32))
    assert torch.equal(obs.view(torch.int32), kept.view(torch.int32))  # (its input untouched)
    # a batch marked as scratch, with gradients off: the same floats, where the batch lies
    batch = scratch(kept.clone())
    with torch.no_grad():
        got = ext(batch)
        assert got.data_ptr() == batch.data_ptr()
        assert torch.equal(got.view(torch.int32), want.view(torch.int32))
        with pytest.raises(RuntimeError, match="went through the extractor twice"):
            ext(batch)
    # with gradients on (training), a marked batch is left as it is
    marked = scratch(kept.clone())
    got = ext(marked)
    assert torch.equal(marked.view(torch.int32), kept.view(torch.int32))
    assert torch.equal(got.view(torch.int32), want.view(torch.int32))
