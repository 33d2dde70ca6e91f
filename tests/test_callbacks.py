"""CertCallback runs the verification pipeline during real PPO training and logs cert/...;
ProgressCallback prints progress."""

from __future__ import annotations

import csv
import math
import warnings

import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure

from certgym.callbacks import CertCallback, ProgressCallback
from certgym.envs import make_env
from certgym.policy import policy_kwargs

warnings.filterwarnings("ignore", category=UserWarning)
d2r = math.radians


def test_cert_callback_during_ppo(tmp_path, capsys):
    env = make_env("pendulum", image_size=10)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=32,
        n_epochs=1,
        device="cpu",
        seed=0,
        policy_kwargs=policy_kwargs("tiny", center=env),
    )
    model.set_logger(configure(str(tmp_path), ["csv", "tensorboard"]))
    box = {"theta": (d2r(40), d2r(45)), "theta_dot": (0.0, 0.0)}
    cert = CertCallback(
        "pendulum",
        10,
        box,
        horizon=2,
        every=128,
        properties={"theta": (0.3, 1.2), "theta_dot": (-8, 8)},
    )
    model.learn(total_timesteps=320, callback=[cert, ProgressCallback(320, every=160)])
    # counters: runs at 128 and 256 steps (the rollout of 64 steps ends at 320)
    assert [r["timesteps"] for r in cert.results] == [128, 256]
    assert all(r["escapes"] == 0 for r in cert.results)
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    logged = [r for r in rows if r.get("cert/escapes")]
    assert len(logged) == 2 and float(logged[0]["cert/escapes"]) == 0
    assert float(logged[0]["cert/property/theta_dot"]) == 1  # |theta_dot| <= 8 always holds
    assert float(logged[0]["cert/property/theta"]) == 1  # verified: two steps stay in [0.3, 1.2]
    widths = [float(r["cert/width/theta"]) for r in logged]
    assert all(0.087 < w < 0.3 for w in widths)  # the box starts 5 degrees wide and grows
    assert "cert/reach" not in logged[0]  # the figure goes to TensorBoard only
    assert list(tmp_path.glob("events.out.tfevents*"))
    assert "320/320" in capsys.readouterr().err


def test_cert_callback_bad_input():
    with pytest.raises(ValueError, match="every must be a positive number of steps, got 0"):
        CertCallback("pendulum", 10, {"theta": (0, 1), "theta_dot": (0, 0)}, every=0)
    with pytest.raises(ValueError, match="initial_box needs"):
        CertCallback("pendulum", 10, {"theta": (0, 1)})
    with pytest.raises(ValueError, match="unknown environment 'pong'"):
        CertCallback("pong", 10, {})
