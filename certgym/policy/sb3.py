"""Stable-Baselines3 actors as plain torch modules, the network presets, and model shipping.

Holds
- `CenteredExtractor`: a features extractor computing `(flatten(obs) - reference) * scale`,
  with `centering(env)` giving its `reference` (the empty scene, zero velocities) and `scale`
  (pixels times min(1, (25 / N)^2) for N-pixel images; velocities divided by their bound);
  without it PPO does not learn from pixels (see the class for why); `scratch` marks a batch
  that it may centre in place;
- `NET_ARCH`, the presets `paper6` (the paper's six-layer fully connected actor: five hidden
  ReLU layers of 64 and the action layer), `sb3` (SB3's default MlpPolicy, tanh 64-64) and
  `tiny` (one tanh layer of 16, for tests), and `policy_kwargs(preset, activation, center)`
  that turns one into SB3 `policy_kwargs`;
- `extract_actor` (the module that computes exactly what `model.predict(obs,
  deterministic=True)` computes, built from `certgym.policy.layers`' `Affine` and `Clamp` so
  CROWN takes it as is) and `action_kind` ("box" or "discrete");
- `ship_model`: save a model with the critic and optimizer state zeroed, compressed;
- `episode_returns`: one episode's return per seed, with the deterministic actions.

What `predict(deterministic=True)` does for an `ActorCriticPolicy` (SB3 >= 2): preprocess the
observation (`obs.float()`, divided by 255 for uint8 image spaces when `normalize_images`),
apply the actor's features extractor (`Flatten` for `MlpPolicy`, `NatureCNN` for
`CnnPolicy`, or `CenteredExtractor`), `mlp_extractor.policy_net`, `action_net`, then take the
distribution's mode: the mean for Box actions, clipped to the action bounds (`np.clip`, in
float64 for a float64 action space); for Discrete actions the argmax of the float32
probabilities (the softmax of the logits), which is the argmax of the logits except where two
top logits are within float32 rounding of each other (a tie of the probabilities goes to the
first index; the reach loop's `tie_margin` keeps such cells undecided). The extracted
module ends with the clip for Box actions and with the logits for Discrete ones.

Only that computation is modelled, so `extract_actor` refuses (by name) what would change it:
non-Box observations (SB3 one-hot encodes Discrete ones), a policy or features extractor or
`mlp_extractor` whose class overrides a method of that path (e.g. sb3-contrib's recurrent or
maskable policies), and squashed gSDE actions.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    FlattenExtractor,
    MlpExtractor,
    NatureCNN,
)
from torch import nn

from certgym.policy.layers import Affine, Clamp

# The attribute `scratch` sets on an observation tensor
_SCRATCH = "_certgym_scratch"


class CenteredExtractor(BaseFeaturesExtractor):
    """Flatten the observation, subtract a constant reference observation (the empty scene,
    zero velocities) and multiply by a constant scale (1 for pixels, 1 / bound for velocities).

    Why: most pixels show the background, a constant 1.0 (white) for Gymnasium's scenes. With
    Adam every such input's weight moves by about the learning rate at every step, all in the
    same direction, so the first layer's pre-activations jump by lr x (number of background
    pixels) per update and PPO does not learn. Subtracting the empty scene makes those inputs 0;
    scaling brings velocities of up to 9 pi rad/s to the pixels' range. The layer is an exact
    affine map, which CROWN bounds without loss.
    """

    def __init__(self, observation_space: spaces.Box, reference, scale=None):
        super().__init__(observation_space, features_dim=int(np.prod(observation_space.shape)))
        ref = torch.as_tensor(np.asarray(reference, dtype=np.float32)).reshape(-1)
        sc = (
            torch.ones_like(ref)
            if scale is None
            else torch.as_tensor(np.asarray(scale, dtype=np.float32)).reshape(-1)
        )
        if ref.numel() != self.features_dim or sc.numel() != self.features_dim:
            raise ValueError(
                f"CenteredExtractor: reference and scale need {self.features_dim} values, got "
                f"{ref.numel()} and {sc.numel()}"
            )
        self.register_buffer("reference", ref)
        self.register_buffer("scale", sc)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        # (obs - reference) * scale, the product in place: the same two roundings, without
        # a second batch-sized array (at 25 px and 1000 states that is 4x faster); and only
        # from the first scale that is not 1 on (x * 1 == x exactly: at 25 px the pixels'
        # scale is 1, so only the velocities are multiplied)
        out = observations.flatten(1)
        mark = getattr(observations, _SCRATCH, None)
        if mark is None or torch.is_grad_enabled():
            out = out - self.reference
        else:  # a batch its caller rewrites next (`scratch`): the same values, where it lies
            if mark == "used":
                raise RuntimeError(
                    "CenteredExtractor: a scratch observation batch (certgym.policy.sb3.scratch) "
                    "went through the extractor twice; it was centred in place the first time"
                )
            setattr(observations, _SCRATCH, "used")
            out.sub_(self.reference)
        scaled = (self.scale != 1.0).nonzero()
        if len(scaled):
            k = int(scaled[0, 0])
            out[:, k:].mul_(self.scale[k:])
        return out


def scratch(observations: torch.Tensor) -> torch.Tensor:
    """Mark a batch of observations as memory its caller rewrites next, so that
    `CenteredExtractor` (with gradients off) centres it where it lies instead of into a new
    array of its size; returns the same tensor. The values are the same IEEE float32
    subtractions. Why: in the sampled check (`certgym.reach.check.simulate`) that array is
    7.5 MB per 1000 CartPole images at 25 px, and writing it cost a tenth of the check.

    Only for a batch nothing reads afterwards: SB3's own rollouts pass arrays that training
    keeps, and are never marked. A marked batch that reaches the extractor twice is refused
    (the second time it would be centred again)."""
    setattr(observations, _SCRATCH, "fresh")
    return observations


def centering(env, pixel_scale: float | None = None) -> dict:
    """`reference` and `scale` for `CenteredExtractor` from an `EntityLayerObservation`: the
    empty scene; velocities divided by their bound where it is finite; pixels multiplied by
    `pixel_scale`, by default min(1, (25 / N)^2) for N-pixel images.

    Why the pixel scale: an Adam step moves every first-layer weight by about the learning
    rate, so a pre-activation moves by about lr x the L1 norm of the centred image, which
    grows with the entities' area, N^2. Keeping that product at its 25 px value is what lets
    the same PPO settings train at 50 and 100 px.
    """
    ref = env.reference_observation().reshape(-1)
    scale = np.ones_like(ref)
    n_pix = 3 * env.scene.size**2
    if pixel_scale is None:
        pixel_scale = min(1.0, (25.0 / env.scene.size) ** 2)
    scale[:n_pix] = pixel_scale
    k = len(env.velocities)
    if k:
        hi = env.observation_space.high.reshape(-1)[-k:]
        scale[-k:] = np.where(np.isfinite(hi), 1.0 / hi, 1.0)
    return {"reference": ref, "scale": scale.astype(np.float32)}


NET_ARCH = {
    # The paper's controller: a six-layer fully connected network (five hidden layers of 64
    # and the action layer).
    "paper6": {"net_arch": {"pi": [64, 64, 64, 64, 64], "vf": [64, 64]}, "activation_fn": nn.ReLU},
    # SB3's default MlpPolicy actor.
    "sb3": {"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": nn.Tanh},
    # A small actor for tests and quick runs.
    "tiny": {"net_arch": {"pi": [16], "vf": [16]}, "activation_fn": nn.Tanh},
}


def policy_kwargs(preset: str, activation: str | None = None, center=None) -> dict:
    """SB3 `policy_kwargs` of a named preset (optionally with another activation: "relu",
    "tanh", "sigmoid", "leaky_relu"). `center` (an `EntityLayerObservation`, or a dict from
    `centering`) puts a `CenteredExtractor` in front, which pixel inputs need to train well."""
    if preset not in NET_ARCH:
        raise ValueError(f"unknown network preset {preset!r}; choose one of {sorted(NET_ARCH)}")
    kw = copy.deepcopy(NET_ARCH[preset])
    if activation is not None:
        acts = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid, "leaky_relu": nn.LeakyReLU}
        if activation not in acts:
            raise ValueError(f"unknown activation {activation!r}; choose one of {sorted(acts)}")
        kw["activation_fn"] = acts[activation]
    if center is not None:
        kw["features_extractor_class"] = CenteredExtractor
        kw["features_extractor_kwargs"] = center if isinstance(center, dict) else centering(center)
    return kw


def action_kind(model) -> str:
    """ "box" or "discrete"."""
    space = model.action_space
    if isinstance(space, spaces.Box):
        return "box"
    if isinstance(space, spaces.Discrete):
        return "discrete"
    raise ValueError(f"extract_actor: unsupported action space {space}")


def extract_actor(model) -> nn.Sequential:
    """The actor of an SB3 PPO/A2C model as a plain `nn.Sequential`.

    For Box actions its output is the action `predict(obs, deterministic=True)` returns; for
    Discrete actions it is the logits, whose argmax is that action. Weights are copies (float32,
    as in the model); CROWN converts them to float64. Its input is laid out as the policy's
    observation space (channels first where SB3 transposed a channels-last uint8 image env;
    `predict` transposes such observations itself).

    Example:
        >>> import gymnasium as gym
        >>> from stable_baselines3 import PPO
        >>> model = PPO("MlpPolicy", gym.make("CartPole-v1"), policy_kwargs=policy_kwargs("tiny"))
        >>> actor = extract_actor(model)
        >>> actor(torch.zeros(1, 4)).shape
        torch.Size([1, 2])
    """
    policy = getattr(model, "policy", model)
    from stable_baselines3.common.distributions import (
        CategoricalDistribution,
        DiagGaussianDistribution,
        StateDependentNoiseDistribution,
    )
    from stable_baselines3.common.policies import ActorCriticPolicy

    if not isinstance(policy, ActorCriticPolicy):
        raise ValueError(
            "extract_actor: expected an actor-critic policy (PPO, A2C), got "
            f"{type(policy).__name__}"
        )
    if isinstance(policy.observation_space, spaces.Dict):
        raise ValueError("extract_actor: Dict observations (MultiInputPolicy) are not supported")
    if not isinstance(policy.observation_space, spaces.Box):
        raise ValueError(
            f"extract_actor: {type(policy.observation_space).__name__} observations are not "
            "supported (SB3 one-hot encodes discrete ones); only Box observations are"
        )
    if policy.squash_output:
        raise ValueError("extract_actor: squash_output=True (tanh-squashed gSDE) is not supported")
    # a subclass may change what predict computes: the methods on its path must be SB3's own
    _same_methods(policy, ActorCriticPolicy, _PREDICT_PATH)
    kind = action_kind(model)
    dists = (DiagGaussianDistribution, StateDependentNoiseDistribution, CategoricalDistribution)
    if type(policy.action_dist) not in dists:
        raise ValueError(
            f"extract_actor: unsupported action distribution {type(policy.action_dist).__name__}"
        )
    layers: list[nn.Module] = []
    if policy.normalize_images and is_image_space(policy.observation_space):
        layers.append(Affine(divisor=255.0))  # SB3's `obs.float() / 255.0`
    fe = policy.pi_features_extractor
    if isinstance(fe, FlattenExtractor):
        _same_methods(fe, FlattenExtractor, ("forward",))
        layers.append(nn.Flatten())
    elif isinstance(fe, CenteredExtractor):
        _same_methods(fe, CenteredExtractor, ("forward",))
        sc = fe.scale.detach().clone()  # (x - reference) * scale, as the extractor computes it
        layers += [nn.Flatten(), Affine(sc, 0.0, -fe.reference.detach().clone())]
    elif isinstance(fe, NatureCNN):
        _same_methods(fe, NatureCNN, ("forward",))
        layers += list(fe.cnn) + list(fe.linear)
    else:
        raise ValueError(
            f"extract_actor: unsupported features extractor {type(fe).__name__}; supported are "
            "FlattenExtractor (MlpPolicy), CenteredExtractor and NatureCNN (CnnPolicy)"
        )
    mlp = policy.mlp_extractor
    if not isinstance(mlp, MlpExtractor):
        raise ValueError(
            f"extract_actor: unsupported mlp_extractor {type(mlp).__name__}; only SB3's "
            "MlpExtractor (net_arch) is supported"
        )
    _same_methods(mlp, MlpExtractor, ("forward_actor",))
    layers += list(mlp.policy_net)
    layers.append(policy.action_net)
    if kind == "box":
        space = policy.action_space
        # np.clip of float32 actions to the space's bounds computes in this dtype (float64 for
        # a float64 space: the clipped action is then the float64 bound itself)
        wide = np.result_type(np.float32, space.low.dtype, space.high.dtype) == np.float64
        layers.append(Clamp(space.low, space.high, torch.float64 if wide else torch.float32))
    actor = nn.Sequential(*copy.deepcopy(layers)).eval()
    for p in actor.parameters():
        p.requires_grad_(False)
    return actor


# the methods `predict(deterministic=True)` goes through on an ActorCriticPolicy
_PREDICT_PATH = (
    "predict",
    "_predict",
    "obs_to_tensor",
    "extract_features",
    "get_distribution",
    "_get_action_dist_from_latent",
)


def _same_methods(obj, base: type, names) -> None:
    """Raise ValueError, naming them, where `obj`'s class overrides any of `base`'s methods
    `names` (their own code is not modelled)."""
    changed = [n for n in names if getattr(type(obj), n) is not getattr(base, n)]
    if changed:
        raise ValueError(
            f"extract_actor: {type(obj).__name__} overrides {base.__name__}."
            f"{', '.join(changed)}, which predict(deterministic=True) calls; only SB3's own "
            "computation is modelled"
        )


def episode_returns(model, env, seeds) -> list[float]:
    """The return of one episode of `env` per seed, with the actions the verifier bounds
    (`model.predict(obs, deterministic=True)`), stepped by the env's own `step`."""
    returns = []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def ship_model(model, path) -> None:
    """Save `model` for shipping: the actor as trained; the critic's weights and the
    optimizer's state are zeroed (neither enters `predict`) and the zip is compressed, so it
    stays small and still loads with `PPO.load`. Modifies `model`."""
    policy = model.policy
    with torch.no_grad():
        for p in policy.mlp_extractor.value_net.parameters():
            p.zero_()
        for p in policy.value_net.parameters():
            p.zero_()
        if not policy.share_features_extractor:
            for p in policy.vf_features_extractor.parameters():
                p.zero_()
    policy.optimizer = policy.optimizer_class(
        policy.parameters(), lr=1e-4, **policy.optimizer_kwargs
    )
    model.save(path)
    _deflate(path)


def _deflate(path) -> None:
    """Rewrite an SB3 zip with compression (SB3 stores it uncompressed); `PPO.load` reads both."""
    import os
    import zipfile

    path = str(path)
    tmp = path + ".tmp"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            dst.writestr(item.filename, src.read(item.filename))
    os.replace(tmp, path)
