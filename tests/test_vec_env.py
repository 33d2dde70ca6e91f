"""BatchedVecEnv and make_vec_env: DummyVecEnv's behaviour, one render call per step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import certgym  # noqa: F401  (registers the environments)
from certgym.envs import make_env
from certgym.policy import policy_kwargs
from certgym.vec_env import BatchedVecEnv, make_vec_env

NUISANCE = {"camera_dx": (-1.0, 1.0), "camera_rot": (-0.1, 0.1), "brightness": (-0.1, 0.1)}
RESET = {"cartpole": {"low": -0.2, "high": 0.2}, "acrobot": {"low": -0.3, "high": 0.3}}
RESET["pendulum"] = {"x_init": 0.5, "y_init": 0.5}


def same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def assert_same_step(a, b, t, same_dtypes=True):
    (oa, ra, da, ia), (ob, rb, db, ib) = a, b
    assert same_bits(oa, ob), f"observations differ at step {t}"
    if not same_dtypes:  # SubprocVecEnv returns float64 rewards, DummyVecEnv float32 ones
        ra, rb = ra.astype(np.float32), rb.astype(np.float32)
    assert same_bits(ra, rb) and same_bits(da, db), f"rewards or dones differ at step {t}"
    for x, y in zip(ia, ib, strict=True):
        assert x.keys() == y.keys(), f"info keys differ at step {t}: {x.keys()} {y.keys()}"
        assert x["TimeLimit.truncated"] == y["TimeLimit.truncated"]
        if "terminal_observation" in x:
            assert same_bits(x["terminal_observation"], y["terminal_observation"])
            assert x["episode"]["r"] == y["episode"]["r"] and x["episode"]["l"] == y["episode"]["l"]


@pytest.mark.parametrize("name", ["cartpole", "pendulum", "acrobot"])
@pytest.mark.parametrize("randomized", [False, True], ids=["plain", "nuisance"])
def test_batched_equals_dummy_vec_env_over_the_wrapper(name, randomized):
    """Same seeds, same actions: bit-equal observations (terminal ones too), rewards, dones,
    episode info and nuisance draws over 300 steps, through resets, a re-seed and options."""
    kw = dict(
        n_envs=3,
        image_size=10,
        seed=11,
        nuisance=NUISANCE if randomized else None,
        randomize=randomized,
        reset_options=RESET[name] if randomized else None,
        max_episode_steps=40,
    )
    dummy = make_vec_env(name, vec_env_cls=DummyVecEnv, **kw)
    batched = make_vec_env(name, **kw)
    assert isinstance(batched, BatchedVecEnv)
    assert same_bits(dummy.reset(), batched.reset())
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(300):
        if t == 150:  # a re-seed and options for the next reset, as SB3 users do
            for venv in (dummy, batched):
                venv.seed(99)
                venv.set_options(RESET[name])
            assert same_bits(dummy.reset(), batched.reset())
        actions = np.stack([dummy.action_space.sample() for _ in range(3)])
        if isinstance(dummy.action_space, gym.spaces.Discrete):
            actions = rng.integers(0, dummy.action_space.n, 3)
        a, b = dummy.step(actions), batched.step(actions)
        assert_same_step(a, b, t)
        ends += int(a[2].sum())
        if randomized:
            assert same_bits(
                np.stack(dummy.get_attr("last_nuisance")),
                np.stack(batched.get_attr("last_nuisance")),
            )
    assert ends >= 3  # episodes ended (terminations or the 40-step limit) and were reset


def test_one_render_call_per_step_for_all_envs():
    venv = make_vec_env("cartpole", n_envs=4, image_size=10, seed=0)
    calls = []
    layer = venv._layers[0]
    original = layer._renderer.render

    def counting(states, nuisance=None, out=None):
        calls.append(len(states))
        return original(states, nuisance, out)

    for other in venv._layers:
        other._renderer.render = counting
    venv.reset()
    assert calls == [4]
    done_seen = False
    for _ in range(60):
        calls.clear()
        _, _, dones, _ = venv.step(np.ones(4, dtype=np.int64))  # push right: the pole falls
        assert len(calls) == 1 and calls[0] == 4 + int(dones.sum())  # terminal states too
        done_seen |= bool(dones.any())
    assert done_seen


def test_render_mode_metadata_and_images():
    venv = make_vec_env("acrobot", n_envs=2, image_size=10, seed=0, render_mode="rgb_array")
    assert venv.render_mode == "rgb_array"
    assert venv.metadata["render_modes"] == ["rgb_array"] and venv.metadata["render_fps"] == 15
    obs = venv.reset()
    images = venv.get_images()
    assert [im.shape for im in images] == [(10, 10, 3)] * 2
    first = obs[0, :300].reshape(3, 10, 10).transpose(1, 2, 0)
    assert np.array_equal(images[0], (first * 255).round().astype(np.uint8))
    assert venv.render().shape == (20, 10, 3)  # SB3 tiles the envs' pictures
    big = make_vec_env("acrobot", n_envs=2, image_size=10, render_mode="rgb_array", render_scale=3)
    big.reset()
    assert big.get_images()[1].shape == (30, 30, 3)
    assert make_vec_env("acrobot", n_envs=2, image_size=10).render_mode is None


def test_ppo_trains_on_it_with_monitor_episodes():
    venv = make_vec_env("cartpole", n_envs=2, image_size=10, seed=0)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=32,
        batch_size=32,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs=policy_kwargs("tiny"),
    )
    model.learn(128)
    assert model.num_timesteps == 128
    assert len(model.ep_info_buffer) > 0  # Monitor's episode info reached SB3


def test_user_built_stack_and_shared_or_separate_scenes():
    """Any stack with the wrapper inside works; envs with separate scenes render apart."""

    def make():
        return Monitor(TimeLimit(make_env("pendulum", image_size=10), 30))

    batched = BatchedVecEnv([make, make])
    dummy = DummyVecEnv([make, make])
    for venv in (batched, dummy):
        venv.seed(3)
    assert same_bits(batched.reset(), dummy.reset())
    for t in range(40):
        actions = np.full((2, 1), 0.5, dtype=np.float32)
        assert_same_step(dummy.step(actions), batched.step(actions), t)
    env = batched.envs[0]
    assert not env.step(np.zeros(1, dtype=np.float32))[0].any()  # deferred: a placeholder
    batched.close()
    assert env.step(np.zeros(1, dtype=np.float32))[0][:300].max() == 1.0  # draws itself again


@pytest.mark.parametrize("name", ["cartpole", "pendulum", "acrobot"])
def test_env_method_returns_the_envs_own_observations(name):
    """`env_method("reset", seed=...)` and `env_method("step", a)` give what DummyVecEnv's
    envs give (not the batched step's zero placeholder), and the VecEnv batches again after."""
    kw = dict(n_envs=2, image_size=8, seed=4, nuisance=NUISANCE, randomize=True)
    dummy = make_vec_env(name, vec_env_cls=DummyVecEnv, **kw)
    batched = make_vec_env(name, **kw)
    assert same_bits(dummy.reset(), batched.reset())
    a = [venv.env_method("reset", seed=7, indices=[1]) for venv in (dummy, batched)]
    assert same_bits(a[0][0][0], a[1][0][0]) and a[1][0][0][:192].any()
    action = dummy.action_space.sample()
    b = [venv.env_method("step", action, indices=0) for venv in (dummy, batched)]
    assert same_bits(b[0][0][0], b[1][0][0]) and b[1][0][0][:192].any()
    for t in range(5):
        actions = np.stack([action, action])
        assert_same_step(dummy.step(actions), batched.step(actions), t)


def test_closed_vec_env_steps_and_resets_as_dummy_vec_env():
    """After `close()`, DummyVecEnv's classic-control envs still step and reset; so do ours,
    drawing their own images (no 'made 0 observations' error)."""
    kw = dict(n_envs=2, image_size=8, seed=0, max_episode_steps=5)
    dummy = make_vec_env("cartpole", vec_env_cls=DummyVecEnv, **kw)
    batched = make_vec_env("cartpole", **kw)
    assert same_bits(dummy.reset(), batched.reset())
    for venv in (dummy, batched):
        venv.close()
    for t in range(8):  # through the 5-step limit's reset
        actions = np.array([t % 2, 1])
        assert_same_step(dummy.step(actions), batched.step(actions), t)
    assert same_bits(dummy.reset(), batched.reset())


def test_bad_envs_and_arguments_are_named():
    with pytest.raises(TypeError, match="BatchedVecEnv: env 0 has no EntityLayerObservation"):
        BatchedVecEnv([lambda: gym.make("CartPole-v1")])
    with pytest.raises(ValueError, match="observation wrapper TransformObservation above"):
        BatchedVecEnv(
            [
                lambda: gym.wrappers.TransformObservation(
                    make_env("pendulum", image_size=10), lambda o: o, None
                )
            ]
        )
    with pytest.raises(ValueError, match="make_vec_env: n_envs must be an integer >= 1, got 0"):
        make_vec_env("pendulum", n_envs=0)
    with pytest.raises(TypeError, match="make_vec_env: seed must be an integer or None, got 1.5"):
        make_vec_env("pendulum", n_envs=1, seed=1.5)
    with pytest.raises(TypeError, match="make_vec_env: reset_options must be a dict"):
        make_vec_env("pendulum", n_envs=1, reset_options=[0.1])
    with pytest.raises(ValueError, match="unknown environment 'pong'"):
        make_vec_env("pong", n_envs=1)
    for bad in (0, 5.0):
        with pytest.raises(ValueError, match=f"max_episode_steps must be an integer >= 1 .*{bad}"):
            make_vec_env("pendulum", n_envs=1, image_size=8, max_episode_steps=bad)
    # a numpy integer (e.g. from a config array) is a time limit like any other
    venv = make_vec_env("pendulum", n_envs=1, image_size=8, max_episode_steps=np.int64(2))
    venv.reset()
    assert not venv.step(np.zeros((1, 1), np.float32))[2][0] and venv.step(np.zeros((1, 1)))[2][0]


@pytest.mark.slow
def test_subproc_vec_env_variant_matches():
    kw = dict(n_envs=2, image_size=10, seed=5, max_episode_steps=30)
    sub = make_vec_env("acrobot", vec_env_cls=SubprocVecEnv, **kw)
    batched = make_vec_env("acrobot", **kw)
    try:
        assert same_bits(sub.reset(), batched.reset())
        for t in range(60):
            actions = np.array([t % 3, (t + 1) % 3])
            assert_same_step(sub.step(actions), batched.step(actions), t, same_dtypes=False)
    finally:
        sub.close()
