"""Batched rendering for vectorised training: N envs stepped, their N images drawn in one call.

Holds `BatchedVecEnv`, a Stable-Baselines3 `VecEnv` that steps N copies of a wrapped
Gymnasium env in this process, exactly as SB3's `DummyVecEnv` does, except that the
`EntityLayerObservation` in each env only records its state (and nuisance draw) and the VecEnv
renders every recorded state of the step in one batched `Renderer` call. And `make_vec_env`,
the built-in pixel envs vectorised the way the training app uses them (one shared scene,
`ResetOptions`, `TimeLimit`, `Monitor`, seeds).

Why it equals `DummyVecEnv` over the wrapper. Each env keeps its whole wrapper stack; stepping,
resets, seeds, `ResetOptions`, time limits, `Monitor` episode info and the nuisance draws
(from the env's own `np_random`, in the same order) are the wrapper stack's own code. Only
the image is made later, by the renderer that `EntityLayerObservation.observe` uses, whose
images do not depend on the batch they are drawn in. `tests/test_vec_env.py` checks equal
observations, rewards, dones and infos (terminal observations included) over hundreds of
steps.

One process or several. On this project's 2-core machine one batched call for all N envs is
cheaper than SB3's `SubprocVecEnv` (which pickles every observation through a pipe and
competes with PPO's own torch threads for the cores); `verify/bench_training.py` measures
both. `make_vec_env(..., vec_env_cls=SubprocVecEnv)` builds the latter where many cores make
it worth it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from copy import deepcopy

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from certgym.envs import MAX_STEPS, make_env
from certgym.scene.builtin import canonical_name, make_scene
from certgym.scene.scene import NUISANCE
from certgym.wrappers import EntityLayerObservation, ResetOptions


def _observation_layer(env: gym.Env, index: int) -> EntityLayerObservation:
    """The `EntityLayerObservation` inside env's wrapper stack; nothing above it may change
    observations (the batched image replaces what it returns)."""
    layer = env
    while not isinstance(layer, EntityLayerObservation):
        if not isinstance(layer, gym.Wrapper):
            raise TypeError(
                f"BatchedVecEnv: env {index} has no EntityLayerObservation in its wrappers "
                f"({env}); use DummyVecEnv for it"
            )
        if isinstance(layer, gym.ObservationWrapper):
            raise ValueError(
                f"BatchedVecEnv: env {index} has the observation wrapper {type(layer).__name__} "
                "above its EntityLayerObservation, which the batched rendering would bypass; "
                "use DummyVecEnv, or apply it as a VecEnvWrapper"
            )
        layer = layer.env
    if env.observation_space != layer.observation_space:
        raise ValueError(
            f"BatchedVecEnv: env {index}'s wrappers change the observation space "
            f"({layer.observation_space} -> {env.observation_space}); the batched rendering "
            "would bypass them"
        )
    return layer


class BatchedVecEnv(DummyVecEnv):
    """`DummyVecEnv` whose pixel observations are rendered for all envs in one call.

    Args:
        env_fns: functions that each build one env whose wrapper stack holds an
            `EntityLayerObservation` with no observation-changing wrapper above it (e.g.
            `Monitor(TimeLimit(ResetOptions(make_env(...))))`). Envs whose wrappers share one
            `Scene` object are rendered together; `make_vec_env` builds them so.

    Everything else is `DummyVecEnv`'s: `reset`, `step` (with `terminal_observation` and
    `TimeLimit.truncated` in the infos and the automatic reset), `seed`, `set_options`,
    `get_attr`, `env_method`, `render`. Until `close()`, the envs in `self.envs` defer their
    rendering to this VecEnv: stepped on their own, they return a zero placeholder (through
    `env_method` they draw their own observations, as under `DummyVecEnv`). After `close()`
    it steps and resets as `DummyVecEnv` does, each env drawing its own image.

    Example:
        >>> from certgym.envs import make_env
        >>> venv = BatchedVecEnv([lambda: make_env("pendulum", image_size=10) for _ in range(3)])
        >>> venv.seed(0)
        [0, 1, 2]
        >>> obs = venv.reset()
        >>> obs.shape, obs.dtype
        ((3, 301), dtype('float32'))
        >>> obs, rewards, dones, infos = venv.step(np.zeros((3, 1), dtype=np.float32))
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]]):
        super().__init__(env_fns)
        self._layers = [_observation_layer(env, i) for i, env in enumerate(self.envs)]
        self._queue: list = []
        self._closed = False
        self._defer(True)

    def _defer(self, on: bool) -> None:
        """Make the envs record their observations for this VecEnv (on) or draw them."""
        for layer in self._layers:
            layer._deferred = self._queue if on else None

    def _record(self, i: int, before: int) -> int:
        """The queue slot of env i's observation, after one step or reset of it."""
        q = self._queue
        if len(q) != before + 1 or q[-1][0] is not self._layers[i]:
            raise RuntimeError(
                f"BatchedVecEnv: env {i} made {len(q) - before} observations in one call; "
                "expected exactly one from its EntityLayerObservation"
            )
        return before

    def _render_queue(self) -> np.ndarray:
        """Observations of every recorded (state, nuisance), shape (len(queue), *obs shape):
        one batched `observe` per scene (and observation layout)."""
        q = self._queue
        out = np.empty((len(q), *self.observation_space.shape), dtype=np.float32)
        groups: dict[tuple, list[int]] = {}
        for k, (layer, _, _) in enumerate(q):
            key = (id(layer.scene), layer.flatten, layer.velocities)
            groups.setdefault(key, []).append(k)
        for rows in groups.values():
            layer = q[rows[0]][0]
            states = np.stack([q[k][1] for k in rows])
            nuisance = None
            if any(q[k][2] is not None for k in rows):
                identity = np.array([NUISANCE[n] for n in layer.scene.nuisance_names])
                nuisance = np.stack([identity if q[k][2] is None else q[k][2] for k in rows])
            if len(rows) == len(q):  # the usual case: one scene, drawn straight into `out`
                layer.observe(states, nuisance, out=out)
            else:
                out[rows] = layer.observe(states, nuisance)
        return out

    def step_wait(self):
        if self._closed:  # the envs draw their own images again: DummyVecEnv's loop is exact
            return super().step_wait()
        # DummyVecEnv.step_wait, with the observations made after the loop.
        self._queue.clear()
        slots, terminal = [0] * self.num_envs, {}
        for i, env in enumerate(self.envs):
            before = len(self._queue)
            _, self.buf_rews[i], terminated, truncated, self.buf_infos[i] = env.step(
                self.actions[i]
            )
            slot = self._record(i, before)
            self.buf_dones[i] = terminated or truncated
            self.buf_infos[i]["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[i]:
                terminal[i] = slot
                before = len(self._queue)
                _, self.reset_infos[i] = env.reset()
                slot = self._record(i, before)
            slots[i] = slot
        obs = self._render_queue()
        for i, slot in enumerate(slots):
            self._save_obs(i, obs[slot])
        for i, slot in terminal.items():
            self.buf_infos[i]["terminal_observation"] = obs[slot]
        return (
            self._obs_from_buf(),
            np.copy(self.buf_rews),
            np.copy(self.buf_dones),
            deepcopy(self.buf_infos),
        )

    def close(self) -> None:
        self._closed = True
        self._defer(False)  # the envs render for themselves again
        super().close()

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        if self._closed:
            return super().env_method(method_name, *method_args, indices=indices, **method_kwargs)
        # Called on their own (`env_method("reset", seed=3)`), the envs return what they
        # observe, as under DummyVecEnv, not the placeholder the batched step replaces.
        self._defer(False)
        try:
            return super().env_method(method_name, *method_args, indices=indices, **method_kwargs)
        finally:
            self._defer(True)

    def reset(self):
        if self._closed:
            return super().reset()
        self._queue.clear()
        slots = []
        for i, env in enumerate(self.envs):
            before = len(self._queue)
            maybe_options = {"options": self._options[i]} if self._options[i] else {}
            _, self.reset_infos[i] = env.reset(seed=self._seeds[i], **maybe_options)
            slots.append(self._record(i, before))
        obs = self._render_queue()
        for i, slot in enumerate(slots):
            self._save_obs(i, obs[slot])
        self._reset_seeds()
        self._reset_options()
        return self._obs_from_buf()


def make_vec_env(
    env: str,
    n_envs: int = 8,
    image_size: int = 25,
    seed: int | None = None,
    nuisance: dict | None = None,
    randomize: bool = False,
    reset_options: dict | None = None,
    velocities: bool = True,
    render_mode: str | None = None,
    render_scale: int = 1,
    max_episode_steps: int | None = None,
    monitor: bool = True,
    vec_env_cls: Callable[[Sequence[Callable[[], gym.Env]]], VecEnv] = BatchedVecEnv,
) -> VecEnv:
    """N copies of a built-in pixel env, vectorised as the training app trains on them.

    Each env is `Monitor(TimeLimit(ResetOptions(make_env(...))))` over one shared scene (so
    `BatchedVecEnv` renders all of them in one call), as SB3's `make_vec_env` builds its
    envs: each action space seeded with `seed + rank`, and `seed(seed)` for the first reset.

    Args:
        env: "cartpole", "pendulum", "acrobot" or their Gymnasium ids.
        n_envs: number of envs (integer >= 1).
        image_size: image side in pixels.
        seed: the first reset's seed of env 0 (env k gets seed + k); None: unseeded.
        nuisance: the scene's perception nuisance box.
        randomize: draw the nuisance anew at every observation (domain randomisation).
        reset_options: options passed to every reset given none (`ResetOptions`).
        velocities: append the velocity components to the image.
        render_mode: None or "rgb_array".
        render_scale: integer upscale of the rendered pictures.
        max_episode_steps: the time limit (integer >= 1); default Gymnasium's for the env.
        monitor: wrap each env in SB3's `Monitor` (episode return and length in the infos).
        vec_env_cls: `BatchedVecEnv` (default), `DummyVecEnv` or `SubprocVecEnv`.

    Example:
        >>> venv = make_vec_env("cartpole", n_envs=4, image_size=12, seed=0)
        >>> venv.reset().shape
        (4, 434)
        >>> obs, rewards, dones, infos = venv.step(np.array([0, 1, 0, 1]))
        >>> rewards
        array([1., 1., 1., 1.], dtype=float32)
    """
    name = canonical_name(env)
    if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
        raise ValueError(f"make_vec_env: n_envs must be an integer >= 1, got {n_envs!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise TypeError(f"make_vec_env: seed must be an integer or None, got {seed!r}")
    if reset_options is not None and not isinstance(reset_options, dict):
        raise TypeError(f"make_vec_env: reset_options must be a dict, got {reset_options!r}")
    if max_episode_steps is not None and (
        isinstance(max_episode_steps, bool)
        or not isinstance(max_episode_steps, (int, np.integer))
        or max_episode_steps < 1
    ):
        raise ValueError(
            "make_vec_env: max_episode_steps must be an integer >= 1 or None, got "
            f"{max_episode_steps!r}"
        )
    # An int: Gymnasium's TimeLimit refuses numpy integers.
    limit = MAX_STEPS[name] if max_episode_steps is None else int(max_episode_steps)
    scene = make_scene(name, image_size, nuisance)

    def factory(rank: int):
        def make() -> gym.Env:
            e = make_env(
                name,
                velocities=velocities,
                randomize=randomize,
                render_mode=render_mode,
                render_scale=render_scale,
                scene=scene,
            )
            if reset_options:
                e = ResetOptions(e, reset_options)
            e = TimeLimit(e, limit)
            if monitor:
                e = Monitor(e)
            if seed is not None:
                e.action_space.seed(int(seed) + rank)
            return e

        return make

    venv = vec_env_cls([factory(k) for k in range(int(n_envs))])
    if seed is not None:
        venv.seed(int(seed))
    return venv
