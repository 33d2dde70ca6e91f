"""EntityLayerObservation and the registered pixel environments."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import certgym  # noqa: F401  (registers the environments)
from certgym import EntityLayerObservation, make_env, make_scene, render
from certgym.bounds import DTYPE

IDS = ["certgym/CartPole-v1", "certgym/Pendulum-v1", "certgym/Acrobot-v1"]


class FakeEnv(gym.Env):
    """A tiny environment whose step and reset are injected."""

    def __init__(self, step=None, reset=None, n=2):
        self.observation_space = spaces.Box(-1, 1, (n,))
        self.action_space = spaces.Discrete(2)
        self.state = np.zeros(n)
        self._step = step or (lambda s, a: s + 0.1 * (a - 0.5))
        self._reset = reset or (lambda rng: rng.uniform(-0.1, 0.1, n))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self._reset(self.np_random)
        return self.state.astype(np.float32), {}

    def step(self, action):
        self.state = self._step(self.state, action)
        return self.state.astype(np.float32), 1.0, False, False, {}


@pytest.mark.parametrize("gid", IDS)
@pytest.mark.parametrize("size", [10, 100])
def test_env_checkers_pass(gid, size):
    """Gymnasium's checker with its render check (it makes the env in every mode the
    metadata lists and renders it) and SB3's, with its render check too."""
    for mode in (None, "rgb_array"):
        env = gym.make(gid, image_size=size, render_mode=mode)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gym_check_env(env)
            sb3_check_env(env, skip_render_check=False)
        assert env.observation_space.dtype == np.float32


CANDIDATE_MODES = [None, "rgb_array", "human", "rgb_array_list", "ansi", "depth_array"]


@pytest.mark.parametrize("gid", IDS)
def test_metadata_lists_exactly_the_modes_make_accepts(gid):
    accepted = []
    for mode in CANDIDATE_MODES:
        try:
            env = gym.make(gid, image_size=10, render_mode=mode)
        except ValueError as err:
            assert "render_mode must be None or 'rgb_array'" in str(err)
            continue
        env.reset(seed=0)
        frame = env.render()
        assert env.render_mode == mode
        if mode is not None:
            assert frame.shape == (10, 10, 3) and frame.dtype == np.uint8
            accepted.append(mode)
    env = gym.make(gid, image_size=10)
    assert env.metadata["render_modes"] == accepted == ["rgb_array"]
    # the frame rate is the inner Gymnasium env's, for video writers
    assert env.metadata["render_fps"] == gym.make(gid.split("/")[1]).metadata["render_fps"]


def test_wrapper_metadata_is_its_own():
    env = EntityLayerObservation(FakeEnv(), make_scene("pendulum", 10))
    assert env.metadata == {"render_modes": ["rgb_array"]}  # FakeEnv declares no frame rate
    assert env.env.metadata["render_modes"] == []


def test_record_video_writes_an_episode(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = gym.make("certgym/CartPole-v1", image_size=16, render_mode="rgb_array", render_scale=2)
    out = tmp_path / "videos"
    env = RecordVideo(env, str(out), episode_trigger=lambda k: True, disable_logger=True)
    env.reset(seed=0)
    for _ in range(12):  # a short episode: push one way until the pole falls, or 12 steps
        *_, terminated, truncated, _ = env.step(1)
        if terminated or truncated:
            break
    env.close()
    videos = list(out.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


@pytest.mark.parametrize("gid", IDS)
def test_observation_is_the_render_of_the_state(gid):
    env = gym.make(gid, image_size=25)
    obs, _ = env.reset(seed=3)
    wrapper = env.get_wrapper_attr("scene")
    names = env.get_wrapper_attr("velocities")
    for _ in range(20):
        state = np.asarray(env.unwrapped.state, dtype=np.float64)
        img = render(wrapper, torch.as_tensor(state, dtype=DTYPE)[None], dtype=torch.float32).image
        vel = [state[wrapper.state_names.index(v)] for v in names]
        expected = np.concatenate([img.numpy().reshape(-1), np.asarray(vel, dtype=np.float32)])
        assert np.array_equal(obs, expected)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()


@pytest.mark.parametrize("name", ["cartpole", "pendulum", "acrobot"])
def test_dynamics_and_rewards_are_the_original_ones(name):
    ours = gym.make(f"certgym/{certgym.envs.GYM_ID[name]}", image_size=10)
    theirs = gym.make(certgym.envs.GYM_ID[name])
    ours.reset(seed=7)
    theirs.reset(seed=7)
    ours.action_space.seed(1)
    for _ in range(60):
        a = ours.action_space.sample()
        _, r1, t1, u1, _ = ours.step(a)
        _, r2, t2, u2, _ = theirs.step(a)
        assert r1 == r2 and t1 == t2 and u1 == u2
        assert np.array_equal(ours.unwrapped.state, theirs.unwrapped.state)
        if t1 or u1:
            break
    assert ours.spec.max_episode_steps == theirs.spec.max_episode_steps


def test_velocities_flatten_and_image_mode():
    env = make_env("acrobot", image_size=12)
    assert env.observation_space.shape == (3 * 144 + 2,)
    assert env.observation_space.high[-1] == np.float32(9 * np.pi)
    img_env = make_env("acrobot", image_size=12, velocities=False, flatten=False)
    obs, _ = img_env.reset(seed=0)
    assert obs.shape == (3, 12, 12) and img_env.observation_space.contains(obs)


def test_domain_randomisation_samples_the_nuisance_box():
    box = {"camera_dx": (-1.0, 1.0), "brightness": (-0.1, 0.1)}
    env = make_env("pendulum", image_size=16, nuisance=box, randomize=True)
    env.reset(seed=0)
    seen = []
    for _ in range(30):
        env.step(env.action_space.sample())
        seen.append(env.last_nuisance.copy())
    seen = np.array(seen)
    assert seen.shape == (30, 2)
    assert (seen[:, 0] >= -1).all() and (seen[:, 0] <= 1).all() and seen[:, 0].std() > 0.1
    assert (np.abs(seen[:, 1]) <= 0.1).all()
    # the observation is the render with that nuisance
    state = env.unwrapped.state
    obs = env.observation(None)
    expected = env.observe(state[None], env.last_nuisance[None])[0]
    assert np.array_equal(obs, expected)


def test_render_mode_returns_the_image():
    env = make_env("cartpole", image_size=20, render_mode="rgb_array")
    assert env.render() is None  # nothing observed yet
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (20, 20, 3) and frame.dtype == np.uint8
    assert frame.min() < 50  # the black cart is there
    # exactly the observed image, as uint8
    image = obs[: 3 * 400].reshape(3, 20, 20).transpose(1, 2, 0)
    assert np.array_equal(frame, (image * 255).round().astype(np.uint8))
    assert make_env("cartpole", image_size=20).render() is None  # render_mode=None


def test_render_scale_draws_a_larger_picture_of_the_same_state():
    small = make_env("acrobot", image_size=12, render_mode="rgb_array")
    big = make_env("acrobot", image_size=12, render_mode="rgb_array", render_scale=5)
    small.reset(seed=4)
    big.reset(seed=4)
    a, b = small.render(), big.render()
    assert b.shape == (60, 60, 3) and b.dtype == np.uint8
    # the same scene: block means of the big picture stay close to the small one
    blocks = b.reshape(12, 5, 12, 5, 3).mean(axis=(1, 3))
    assert np.abs(blocks - a.astype(float)).mean() < 12.0
    obs_small, *_ = small.step(0)
    obs_big, *_ = big.step(0)
    assert np.array_equal(obs_small, obs_big)  # the observation does not change with it


def test_user_wrapped_environment():
    """A user's environment with a user's scene: the README's example."""
    from certgym import Entity, Pose, Scene
    from certgym.scene import Canvas

    dot = Canvas(3, 3).disc(1.0, 1.0, 1.2, (0.0, 0.0, 1.0)).sprite()
    scene = Scene(
        16,
        ("p", "q"),
        [Entity("dot", dot, (1.0, 1.0), lambda p: Pose(tx=8.0 + 6.0 * p, ty=8.0), inputs=("p",))],
    )
    env = EntityLayerObservation(FakeEnv(), scene, velocities=("q",))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3 * 256 + 1,)
    assert obs[-1] == np.float32(env.unwrapped.state[1])
    obs2, *_ = env.step(1)
    assert not np.array_equal(obs, obs2)


def test_wrapper_bad_input_is_named():
    scene = make_scene("pendulum", 10)
    with pytest.raises(
        ValueError, match=r"EntityLayerObservation: velocities \['omega'\] are not state"
    ):
        EntityLayerObservation(FakeEnv(), scene, velocities=("omega",))
    with pytest.raises(ValueError, match="flatten=False gives an image-only observation"):
        EntityLayerObservation(FakeEnv(), scene, velocities=("theta_dot",), flatten=False)
    with pytest.raises(ValueError, match="randomize=True needs a scene with a nuisance box"):
        EntityLayerObservation(FakeEnv(), scene, randomize=True)
    with pytest.raises(TypeError, match="scene must be a Scene"):
        EntityLayerObservation(FakeEnv(), "pendulum")
    with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array', got 'human'"):
        EntityLayerObservation(FakeEnv(), scene, render_mode="human")
    with pytest.raises(ValueError, match="render_scale must be an integer >= 1, got 0"):
        EntityLayerObservation(FakeEnv(), scene, render_scale=0)
    with pytest.raises(ValueError, match="render_scale must be an integer >= 1, got 2.0"):
        EntityLayerObservation(FakeEnv(), scene, render_scale=2.0)
    env = EntityLayerObservation(FakeEnv(), scene)
    with pytest.raises(ValueError, match=r"out must be a C-contiguous float32 array of shape"):
        env.observe(np.zeros((2, 2)), out=np.zeros((2, 300)))
    with pytest.raises(TypeError, match="make_env: scene must be a Scene"):
        make_env("pendulum", scene="pendulum")
    # another env's scene: Acrobot's 4 angles would be drawn as CartPole's x and theta
    with pytest.raises(ValueError, match="make_env: scene 'CartPole-v1' has the state"):
        make_env("acrobot", velocities=False, scene=make_scene("cartpole", 10))
    with pytest.raises(ValueError, match="scene 'Pendulum-v1' has the state .* not cartpole's"):
        make_env("cartpole", scene=make_scene("pendulum", 10))
    # one name, not a sequence: tuple() would have read it as the letters t, h, e, ...
    with pytest.raises(TypeError, match="velocities must be a sequence of state names, got 'th"):
        EntityLayerObservation(FakeEnv(), scene, velocities="theta_dot")
    with pytest.raises(ValueError, match="sample_nuisance: n must be an integer >= 0, got -1"):
        make_env("pendulum", image_size=10, nuisance={"brightness": (0, 0.1)}).sample_nuisance(-1)
    with pytest.raises(ValueError, match="velocity_bounds need 1 values each"):
        EntityLayerObservation(
            FakeEnv(), scene, velocities=("theta_dot",), velocity_bounds=([0, 1], [1, 2])
        )
    with pytest.raises(ValueError, match=r"velocity_bounds must be a pair \(low, high\), got 5"):
        EntityLayerObservation(FakeEnv(), scene, velocities=("theta_dot",), velocity_bounds=5)
    with pytest.raises(ValueError, match=r"velocity_bounds low \[1.0\] exceeds high \[-1.0\]"):
        EntityLayerObservation(
            FakeEnv(), scene, velocities=("theta_dot",), velocity_bounds=([1], [-1])
        )
    with pytest.raises(TypeError, match="state_fn must be a function of the env, got 3"):
        EntityLayerObservation(FakeEnv(), scene, state_fn=3)
    with pytest.raises(ValueError, match="unknown environment 'pong'"):
        make_env("pong")
    with pytest.raises(gym.error.Error):
        gym.make("certgym/Pong-v1")


def test_reset_options_narrow_the_initial_states():
    from certgym.wrappers import ResetOptions

    env = ResetOptions(make_env("pendulum", image_size=10), {"x_init": 0.2, "y_init": 0.1})
    for seed in range(20):
        env.reset(seed=seed)
        th, thdot = env.unwrapped.state
        assert abs(th) <= 0.2 and abs(thdot) <= 0.1
    wide = []
    for seed in range(20):  # explicit options still win
        env.reset(seed=seed, options={"x_init": 3.0, "y_init": 1.0})
        wide.append(abs(env.unwrapped.state[0]))
    assert max(wide) > 0.2
    with pytest.raises(TypeError, match="options must be a dict"):
        ResetOptions(env, [1, 2])


def readme_python_blocks(section: str) -> list[str]:
    """The fenced ```python blocks of a README section, up to its first subsection."""
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start = text.index(section)
    end = text.find("\n## ", start + len(section))
    part = text[start : end if end > 0 else None].split("\n### ")[0]  # its lead, to a subsection
    return re.findall(r"^```python\n(.*?)^```", part, flags=re.S | re.M)


def test_readme_pixel_environment_snippets_run(tmp_path, monkeypatch):
    """Every Python snippet of the README's pixel-observation section, in order, in one
    namespace (the video one only where moviepy is installed)."""
    monkeypatch.chdir(tmp_path)
    blocks = readme_python_blocks("## Pixel-observation environments")
    assert len(blocks) == 3
    namespace: dict = {}
    for block in blocks:
        if "RecordVideo" in block:
            try:
                import moviepy  # noqa: F401
            except ImportError:
                continue
        exec(compile(block, "README.md", "exec"), namespace)
    venv = namespace["venv"]
    assert venv.num_envs == 8
    assert namespace["obs"].shape == (8, 3 * 25 * 25 + 2)  # CartPole: image, x_dot, theta_dot
    assert all(venv.observation_space.contains(o) for o in namespace["obs"])
