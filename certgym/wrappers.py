"""Gymnasium wrappers: the pixel observation the verifier bounds, and fixed reset options.

Holds `EntityLayerObservation`: it replaces an environment's observation with the entity-layer
rendering of its true state (float32 in [0, 1]), optionally followed by velocity components of
the state, and can randomise the scene's perception nuisance (camera shift and rotation,
brightness, contrast) for domain randomisation. The verifier bounds exactly this function:
`observe` is the batched form the closed-loop soundness check calls, `sample_nuisance` draws
from the nuisance box, and `reference_observation` is the empty scene (what
`certgym.policy.CenteredExtractor` subtracts). Images are drawn by the scene's compiled
`certgym.scene.Renderer`, bit for bit `certgym.scene.render`. Its `metadata` is its own:
`RENDER_MODES` (only "rgb_array"; `render_scale` enlarges the picture) and the inner env's
`render_fps`.

Also holds `ResetOptions`, which passes fixed `options` to every `reset()` given none (e.g. a
narrower range of initial states for training).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from certgym.scene.renderer import Renderer
from certgym.scene.scene import Scene

# The render modes the wrapper offers. No "human": certgym draws no window; wrap an
# "rgb_array" env in `gymnasium.wrappers.HumanRendering` (needs pygame) to watch one.
RENDER_MODES = ("rgb_array",)


def _default_state(env: gym.Env) -> np.ndarray:
    try:
        state = env.unwrapped.state
    except AttributeError:
        raise AttributeError(
            f"EntityLayerObservation: {type(env.unwrapped).__name__} has no `state`; pass "
            "state_fn=(env -> state vector) for an env that keeps its state elsewhere (and "
            "get_state/set_state to its System)"
        ) from None
    return np.asarray(state, dtype=np.float64)


def _is_pair(x) -> bool:
    try:
        return not isinstance(x, str) and len(x) == 2
    except TypeError:  # a number, a 0-d array
        return False


class EntityLayerObservation(gym.ObservationWrapper):
    """Observe the rendered scene of the environment's state instead of its observation.

    Args:
        env: the environment to wrap. Dynamics, rewards and `env.unwrapped.state` are untouched.
        scene: the `Scene` whose `state_names` describe the state vector.
        velocities: names of state components appended after the image (the paper's footnote:
            one image does not show velocity). Empty for image-only observations.
        velocity_bounds: (low, high) per appended component, for the observation space;
            unbounded when omitted.
        flatten: a flat `Box` (the default, what SB3's `MlpPolicy` takes) or a channel-first
            (3, N, N) `Box` image (needs `velocities=()`; for `CnnPolicy`).
        randomize: sample the scene's nuisance box anew at every observation, from the
            environment's own `np_random` (so `reset(seed=...)` fixes the draws too).
        state_fn: reads the state vector from the environment; default `env.unwrapped.state`.
        render_mode: None or "rgb_array": then `render()` returns the last observed image as
            uint8 (H, W, 3).
        render_scale: integer upscale of `render()`'s picture, drawn by the same renderer on
            a finer pixel grid (for videos); 1 gives the observed image itself.

    Example:
        >>> import gymnasium as gym
        >>> from certgym.scene import make_scene
        >>> env = EntityLayerObservation(gym.make("Pendulum-v1"), make_scene("pendulum", 16),
        ...                              velocities=("theta_dot",), render_mode="rgb_array")
        >>> obs, _ = env.reset(seed=0)
        >>> obs.shape, obs.dtype, env.render().shape
        ((769,), dtype('float32'), (16, 16, 3))
    """

    def __init__(
        self,
        env: gym.Env,
        scene: Scene,
        velocities: Sequence[str] = (),
        velocity_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
        flatten: bool = True,
        randomize: bool = False,
        state_fn: Callable[[gym.Env], np.ndarray] | None = None,
        render_mode: str | None = None,
        render_scale: int = 1,
    ):
        if not isinstance(env, gym.Env):
            raise TypeError(f"EntityLayerObservation: env must be a gymnasium.Env, got {env!r}")
        if not isinstance(scene, Scene):
            raise TypeError(f"EntityLayerObservation: scene must be a Scene, got {scene!r}")
        super().__init__(env)
        if isinstance(velocities, str):  # tuple() would split it into letters
            raise TypeError(
                "EntityLayerObservation: velocities must be a sequence of state names, got "
                f"{velocities!r} (write ({velocities!r},))"
            )
        self.scene = scene
        self.velocities = tuple(velocities)
        unknown = [v for v in self.velocities if v not in scene.state_names]
        if unknown:
            raise ValueError(
                f"EntityLayerObservation: velocities {unknown} are not state components of the "
                f"scene {scene.name!r} {scene.state_names}"
            )
        if not flatten and self.velocities:
            raise ValueError(
                "EntityLayerObservation: flatten=False gives an image-only observation; pass "
                f"velocities=() (got {self.velocities})"
            )
        if randomize and not scene.nuisance:
            raise ValueError(
                "EntityLayerObservation: randomize=True needs a scene with a nuisance box"
            )
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                "EntityLayerObservation: render_mode must be None or 'rgb_array', got "
                f"{render_mode!r} (no window is drawn; wrap an 'rgb_array' env in "
                "gymnasium.wrappers.HumanRendering to watch it)"
            )
        if (
            isinstance(render_scale, bool)
            or not isinstance(render_scale, (int, np.integer))
            or render_scale < 1
        ):
            raise ValueError(
                f"EntityLayerObservation: render_scale must be an integer >= 1, got "
                f"{render_scale!r}"
            )
        if state_fn is not None and not callable(state_fn):
            raise TypeError(
                f"EntityLayerObservation: state_fn must be a function of the env, got {state_fn!r}"
            )
        self.flatten, self.randomize = flatten, randomize
        self.state_fn = state_fn or _default_state
        self._render_mode = render_mode
        self.render_scale = int(render_scale)
        # What this wrapper really offers, and the inner env's frame rate (for video writers).
        self.metadata = {"render_modes": list(RENDER_MODES)}
        if "render_fps" in env.metadata:
            self.metadata["render_fps"] = env.metadata["render_fps"]
        self._vel_index = [scene.state_names.index(v) for v in self.velocities]
        N = scene.size
        k = len(self.velocities)
        if velocity_bounds is None:
            vlo, vhi = np.full(k, -np.inf), np.full(k, np.inf)
        else:
            if not _is_pair(velocity_bounds):
                raise ValueError(
                    "EntityLayerObservation: velocity_bounds must be a pair (low, high), got "
                    f"{velocity_bounds!r}"
                )
            vlo, vhi = (np.asarray(b, dtype=np.float64).reshape(-1) for b in velocity_bounds)
            if vlo.shape != (k,) or vhi.shape != (k,):
                raise ValueError(
                    f"EntityLayerObservation: velocity_bounds need {k} values each, got "
                    f"{vlo.shape[0]} and {vhi.shape[0]}"
                )
            if not (vlo <= vhi).all():  # (Box's own message lists the whole image's bounds)
                raise ValueError(
                    f"EntityLayerObservation: velocity_bounds low {vlo.tolist()} exceeds high "
                    f"{vhi.tolist()} for {self.velocities}"
                )
        if flatten:
            low = np.concatenate([np.zeros(3 * N * N), vlo]).astype(np.float32)
            high = np.concatenate([np.ones(3 * N * N), vhi]).astype(np.float32)
            self.observation_space = spaces.Box(low, high, dtype=np.float32)
        else:
            self.observation_space = spaces.Box(0.0, 1.0, (3, N, N), dtype=np.float32)
        self._renderer = Renderer(scene, torch.float32)
        self._picture = self._renderer if self.render_scale == 1 else None  # built on demand
        self.last_nuisance: np.ndarray | None = None
        self._last: tuple[np.ndarray, np.ndarray | None] | None = None  # state, nuisance
        # Set by certgym.vec_env.BatchedVecEnv: observations are recorded there and rendered
        # for all envs at once; `observation()` then returns this placeholder.
        self._deferred: list | None = None
        self._placeholder = np.zeros(self.observation_space.shape, dtype=np.float32)
        self._placeholder.flags.writeable = False

    @property
    def render_mode(self):
        return self._render_mode

    def sample_nuisance(self, n: int = 1) -> np.ndarray:
        """n draws from the scene's nuisance box, shape (n, n_w), from the env's `np_random`."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(
                f"EntityLayerObservation.sample_nuisance: n must be an integer >= 0, got {n!r}"
            )
        lo = np.array([self.scene.nuisance[k][0] for k in self.scene.nuisance_names])
        hi = np.array([self.scene.nuisance[k][1] for k in self.scene.nuisance_names])
        return lo + self.np_random.random((n, len(lo))) * (hi - lo)

    def observe(self, states, nuisance=None, out: np.ndarray | None = None) -> np.ndarray:
        """Observations of a batch of states (B, n_x) (and nuisance values (B, n_w)), exactly as
        the wrapper would return them: shape (B, *observation_space.shape), float32.

        The image is `certgym.scene.render(scene, states, nuisance, dtype=torch.float32)`, bit
        for bit, drawn by the scene's compiled `Renderer`. `out`, a C-contiguous float32 array
        of that shape, receives the observations in place."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim == 1:
            states = states[None]
        B, N = states.shape[0], self.scene.size
        shape = (B, *self.observation_space.shape)
        if out is None:
            out = np.empty(shape, dtype=np.float32)
        elif not (
            isinstance(out, np.ndarray)
            and out.shape == shape
            and out.dtype == np.float32
            and out.flags.c_contiguous
        ):
            raise ValueError(
                f"EntityLayerObservation: out must be a C-contiguous float32 array of shape "
                f"{shape}, got {getattr(out, 'dtype', type(out))} {getattr(out, 'shape', '')}"
            )
        if not self.flatten:
            return self._renderer.render(states, nuisance, out=out)
        # A view: splitting each row's contiguous image part into (3, N, N) needs no copy.
        self._renderer.render(states, nuisance, out=out[:, : 3 * N * N].reshape(B, 3, N, N))
        if self._vel_index:
            out[:, 3 * N * N :] = states[:, self._vel_index]
        return out

    def reference_observation(self) -> np.ndarray:
        """The observation of the empty scene: background and static layers, zero velocities
        (what `certgym.policy.CenteredExtractor` subtracts)."""
        N = self.scene.size
        img = self.scene._static_image().to(torch.float32).reshape(3, N, N).numpy()
        if not self.flatten:
            return img
        return np.concatenate([img.reshape(-1), np.zeros(len(self.velocities), dtype=np.float32)])

    def observation(self, observation):
        # A copy: an env may update its state array in place.
        state = np.array(self.state_fn(self.env), dtype=np.float64)
        nuisance = None
        if self.randomize:
            nuisance = self.sample_nuisance(1)[0]
            self.last_nuisance = nuisance
        self._last = (state, nuisance)
        if self._deferred is not None:
            self._deferred.append((self, state, nuisance))
            return self._placeholder
        return self.observe(state[None], None if nuisance is None else nuisance[None])[0]

    def render(self):
        """The last observed image as uint8 (H, W, 3), `render_scale` times larger; None
        unless `render_mode="rgb_array"` (or before the first reset)."""
        if self._render_mode != "rgb_array" or self._last is None:
            return None
        if self._picture is None:
            self._picture = Renderer(self.scene, torch.float32, scale=self.render_scale)
        state, nuisance = self._last
        img = self._picture.render(state[None], None if nuisance is None else nuisance[None])[0]
        return (np.clip(img.transpose(1, 2, 0), 0, 1) * 255).round().astype(np.uint8)


class ResetOptions(gym.Wrapper):
    """Pass fixed `options` to every `reset()` that is given none, e.g. a narrower range of
    initial states for training (Pendulum-v1 reads `x_init`, `y_init`; CartPole-v1 and
    Acrobot-v1 read `low`, `high`).

    Example:
        >>> import gymnasium as gym
        >>> env = ResetOptions(gym.make("Pendulum-v1"), {"x_init": 0.5, "y_init": 0.1})
        >>> obs, _ = env.reset(seed=0)
        >>> bool(abs(env.unwrapped.state[0]) <= 0.5)
        True
    """

    def __init__(self, env: gym.Env, options: dict):
        if not isinstance(options, dict):
            raise TypeError(f"ResetOptions: options must be a dict, got {options!r}")
        super().__init__(env)
        self.options = dict(options)

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed, options=self.options if options is None else options)
