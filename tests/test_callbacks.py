"""CertCallback runs the verification pipeline during real PPO training and logs cert/... at the
step of its snapshot; a failing run is contained, a time budget cuts a run at a step boundary;
ProgressCallback prints progress. (Background runs: test_callbacks_background.py; your own
environment: test_callbacks_custom.py.)"""

from __future__ import annotations

import csv
import dataclasses
import math
import warnings

import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger, SeqWriter, configure

from certgym.callbacks import CertCallback, ProgressCallback
from certgym.dynamics import get_system
from certgym.envs import make_env
from certgym.policy import policy_kwargs
from certgym.reach import ReachConfig

warnings.filterwarnings("ignore", category=UserWarning)
d2r = math.radians
BOX = {"theta": (d2r(40), d2r(45)), "theta_dot": (0.0, 0.0)}


class Capture(KVWriter, SeqWriter):
    """A logger output that keeps what it is given: (step, values) rows and text lines."""

    def __init__(self):
        self.rows, self.lines = [], []

    def write(self, key_values, key_excluded, step=0):
        assert set(key_values) == set(key_excluded)
        self.rows.append((step, dict(key_values)))

    def write_sequence(self, sequence):
        self.lines.append("".join(sequence))

    def close(self):
        pass

    def cert(self):
        """(step, values) of the verification records."""
        return [(s, kv) for s, kv in self.rows if "cert/failed" in kv]


def tiny_ppo(env, seed=0, center=None):
    """A small PPO on `env` (whose pixels are centred by the wrapper `center`, default env)."""
    return PPO(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=32,
        n_epochs=1,
        device="cpu",
        seed=seed,
        policy_kwargs=policy_kwargs("tiny", center=center or env),
    )


def with_capture(model, logger=None):
    cap = Capture()
    logger = logger or Logger(None, [])
    logger.output_formats.append(cap)
    model.set_logger(logger)
    return cap


def test_cert_callback_during_ppo(tmp_path, capsys):
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    cap = with_capture(model, configure(str(tmp_path), ["csv", "tensorboard"]))
    cert = CertCallback(
        "pendulum",
        10,
        BOX,
        horizon=2,
        every=128,
        properties={"theta": (0.3, 1.2), "theta_dot": (-8, 8)},
    )
    model.learn(total_timesteps=320, callback=[cert, ProgressCallback(320, every=160)])
    # counters: runs at 128 and 256 steps (the rollout of 64 steps ends at 320)
    assert [r["timesteps"] for r in cert.results] == [128, 256]
    assert all(r["escapes"] == 0 and not r["failed"] for r in cert.results)
    assert cert.last_result.horizon_done == 2
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    logged = [r for r in rows if r.get("cert/escapes")]
    assert len(logged) == 2 and float(logged[0]["cert/escapes"]) == 0
    assert [int(r["cert/timesteps"]) for r in logged] == [128, 256]
    assert float(logged[0]["cert/property/theta_dot"]) == 1  # |theta_dot| <= 8 always holds
    assert float(logged[0]["cert/property/theta"]) == 1  # verified: two steps stay in [0.3, 1.2]
    widths = [float(r["cert/width/theta"]) for r in logged]
    assert all(0.087 < w < 0.3 for w in widths)  # the box starts 5 degrees wide and grows
    assert "cert/reach" not in logged[0]  # the figure goes to TensorBoard only
    assert list(tmp_path.glob("events.out.tfevents*"))
    assert "320/320" in capsys.readouterr().err
    # every key, at the snapshot's step
    (s, kv), _ = cap.cert()
    assert s == kv["cert/timesteps"] == 128
    assert kv["cert/failed"] == 0 and kv["cert/skipped"] == 0 and kv["cert/horizon_done"] == 2
    assert kv["cert/cells"] >= 1
    for stage in ("observation", "policy", "dynamics", "sampling"):
        assert kv[f"cert/seconds/{stage}"] > 0
    assert sum(kv[f"cert/seconds/{s}"] for s in ("observation", "policy")) < kv["cert/seconds"]
    assert kv["cert/width_ratio/theta"] >= 1 - 1e-9  # a sound box covers the samples' range
    for side in ("upper", "lower"):
        assert [k for k in kv if k.startswith(f"cert/slackness_{side}/")] == [
            f"cert/slackness_{side}/step_1",
            f"cert/slackness_{side}/step_2",
        ]
        assert kv[f"cert/slackness_{side}/step_2"] == kv[f"cert/slackness_{side}"] >= 0
    assert kv["cert/reach"].image.ndim == 3 and kv["cert/reach"].dataformats == "HWC"


def test_tensorboard_gets_the_snapshot_step_and_the_layout(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    model.set_logger(configure(str(tmp_path), ["tensorboard"]))
    cert = CertCallback("pendulum", 10, BOX, horizon=2, every=128)
    model.learn(total_timesteps=256, callback=cert)
    ea = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    ea.Reload()
    assert [e.step for e in ea.Scalars("cert/escapes")] == [128, 256]
    assert [e.step for e in ea.Scalars("cert/slackness_upper/step_2")] == [128, 256]
    assert [e.step for e in ea.Images("cert/reach")] == [128, 256]
    # the Custom Scalars layout: each horizon step's slackness as a curve across training
    from tensorboard.plugins.custom_scalar import layout_pb2

    layout = layout_pb2.Layout()
    layout.ParseFromString(ea.Tensors("custom_scalars__config__")[0].tensor_proto.string_val[0])
    charts = {c.title: list(c.multiline.tag) for c in layout.category[0].chart}
    assert charts["upper slackness, by horizon step"] == [r"cert/slackness_upper/step_\d+"]


def test_a_failing_run_is_contained_and_the_next_succeeds(capsys):
    """A System whose step raises during the second verification (at 256 steps)."""
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    cap = with_capture(model)
    fail = {"now": False}
    base = get_system("pendulum")

    def step(x, u):
        if fail["now"]:
            raise RuntimeError("injected failure in step\nsecond line")
        return base.step(x, u)

    class Toggle(BaseCallback):
        def _on_step(self):
            fail["now"] = 256 <= self.num_timesteps < 384
            return True

    cert = CertCallback(
        scene=env.scene,
        system=dataclasses.replace(base, step=step),
        env=make_env("pendulum", image_size=10),
        initial_box=BOX,
        horizon=2,
        every=128,
        verbose=1,
    )
    model.learn(total_timesteps=448, callback=[Toggle(), cert])
    assert model.num_timesteps == 448  # training went on
    assert [r["timesteps"] for r in cert.results] == [128, 256, 384]
    assert [r["failed"] for r in cert.results] == [False, True, False]
    assert cert.results[1]["error"] == "RuntimeError: injected failure in step"
    assert "Traceback" in cert.results[1]["traceback"]
    assert cert.results[2]["escapes"] == 0
    rows = cap.cert()
    assert [kv["cert/failed"] for _, kv in rows] == [0, 1, 0]
    assert rows[1][1]["cert/error"] == "RuntimeError: injected failure in step"
    assert "cert/escapes" not in rows[1][1]
    line = "cert at 256 steps: failed: RuntimeError: injected failure in step"
    assert line in cap.lines  # the logger's text output
    assert line in capsys.readouterr().err


def test_raise_errors_restores_raising():
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    with_capture(model)
    base = get_system("pendulum")

    def step(x, u):
        raise RuntimeError("injected failure in step")

    cert = CertCallback(
        scene=env.scene,
        system=dataclasses.replace(base, step=step),
        env=env,
        initial_box=BOX,
        horizon=2,
        every=64,
        raise_errors=True,
    )
    with pytest.raises(RuntimeError, match="injected failure in step"):
        model.learn(total_timesteps=128, callback=cert)


def test_time_budget_cuts_a_run_and_training_goes_on():
    box = {"x": (-0.1, 0.1), "x_dot": (-0.1, 0.1), "theta": (-0.06, 0.06), "theta_dot": (0, 0)}
    env = make_env("cartpole", image_size=10)
    model = tiny_ppo(env)
    cap = with_capture(model)
    cert = CertCallback(
        "cartpole",
        10,
        box,
        horizon=3,
        every=128,
        budget_s=1e-3,
        config=ReachConfig(n_samples=50, progress=False),
    )
    assert cert.config.budget_s == 1e-3 and cert.config.n_samples == 50
    model.learn(total_timesteps=320, callback=cert)
    assert model.num_timesteps == 320
    assert [r["timesteps"] for r in cert.results] == [128, 256]
    done = [kv["cert/horizon_done"] for _, kv in cap.cert()]
    assert len(done) == 2 and all(d < 3 for d in done)
    assert all(r["escapes"] == 0 and "time budget" in r["stopped"] for r in cert.results)
    # the budget is overrun by at most the step that was under way (bound computation only;
    # the sampled check of the steps done comes after it)
    t = cert.last_result.timings_s
    assert t["total"] <= 1e-3 + t["observation"] + t["policy"] + t["dynamics"] + 0.25


def test_due_runs_follow_num_timesteps_across_learn_calls():
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    with_capture(model)
    cert = CertCallback("pendulum", 10, BOX, horizon=1, every=128, figure=False)
    model.learn(total_timesteps=128, callback=cert)
    model.learn(total_timesteps=256, callback=cert, reset_num_timesteps=False)
    # one run per 128 steps, not a burst to catch up on the second learn()
    assert [r["timesteps"] for r in cert.results] == [128, 256, 384]


def test_cert_callback_bad_input():
    box = {"theta": (0, 1), "theta_dot": (0, 0)}
    with pytest.raises(ValueError, match="every must be a positive number of steps, got 0"):
        CertCallback("pendulum", 10, box, every=0)
    with pytest.raises(ValueError, match="horizon must be >= 1, got 0"):
        CertCallback("pendulum", 10, box, horizon=0)
    with pytest.raises(ValueError, match="horizon must be an integer, got 2.5"):
        CertCallback("pendulum", 10, box, horizon=2.5)
    with pytest.raises(ValueError, match=r"initial_box needs .*missing \['theta_dot'\]"):
        CertCallback("pendulum", 10, {"theta": (0, 1)})
    with pytest.raises(ValueError, match=r"initial_box is required"):
        CertCallback("pendulum", 10)
    with pytest.raises(ValueError, match=r"initial_box\['theta'\] must be \(lo, hi\)"):
        CertCallback("pendulum", 10, {"theta": (1, 0), "theta_dot": (0, 0)})
    with pytest.raises(ValueError, match=r"initial_box must be .* \(2, 2\)"):
        CertCallback("pendulum", 10, [[0, 1]])
    with pytest.raises(ValueError, match="unknown environment 'pong'"):
        CertCallback("pong", 10, {})
    with pytest.raises(ValueError, match="'pendulum' needs image_size"):
        CertCallback("pendulum", initial_box=box)
    with pytest.raises(ValueError, match="image_size must be at least 8 pixels, got 4"):
        CertCallback("pendulum", 4, box)
    with pytest.raises(ValueError, match=r"properties on unknown state variables \['x'\]"):
        CertCallback("pendulum", 10, box, properties={"x": (0, 1)})
    with pytest.raises(ValueError, match=r"property 'theta' must be \(lo, hi\)"):
        CertCallback("pendulum", 10, box, properties={"theta": (float("nan"), 1)})
    with pytest.raises(ValueError, match=r"unknown nuisance parameters \['zoom'\]"):
        CertCallback("pendulum", 10, box, nuisance={"zoom": (0, 1)})
    with pytest.raises(ValueError, match="budget_s must be a positive number of seconds"):
        CertCallback("pendulum", 10, box, budget_s=0)
    with pytest.raises(ValueError, match="budget_s must be a positive number of seconds"):
        CertCallback("pendulum", 10, box, budget_s=float("inf"))
    with pytest.raises(TypeError, match="config must be a ReachConfig, got dict"):
        CertCallback("pendulum", 10, box, config={"n_samples": 10})
    with pytest.raises(TypeError, match="background must be True or False, got 'yes'"):
        CertCallback("pendulum", 10, box, background="yes")
    with pytest.raises(ValueError, match="worker_nice must be an integer >= 0, got -1"):
        CertCallback("pendulum", 10, box, worker_nice=-1)
    with pytest.raises(ValueError, match="start_method must be one of"):
        CertCallback("pendulum", 10, box, start_method="thread")
    with pytest.raises(ValueError, match="names a built-in environment; scene= and system="):
        CertCallback("pendulum", 10, box, system=get_system("pendulum"))


def test_counts_from_numpy_or_written_2e4_are_taken():
    """`every=np.int64(...)` (from a NumPy schedule) and `every=2e4` (as SB3 takes
    `total_timesteps`) are whole numbers of steps; they used to be refused as not positive."""
    import numpy as np

    box = {"theta": (0, 1), "theta_dot": (0, 0)}
    cert = CertCallback(
        "pendulum", 10, box, horizon=np.int32(2), every=np.int64(300), budget_s=np.float32(5)
    )
    assert (cert.every, cert.horizon, cert.config.budget_s) == (300, 2, 5.0)
    assert type(cert.every) is int and type(cert.horizon) is int
    assert CertCallback("pendulum", 10, box, every=2e4).every == 20_000
    assert CertCallback("pendulum", 10, box, worker_nice=np.int64(3)).worker_nice == 3
    with pytest.raises(ValueError, match="every must be a positive number of steps, got 2.5"):
        CertCallback("pendulum", 10, box, every=2.5)
    with pytest.raises(ValueError, match="every must be a positive number of steps, got True"):
        CertCallback("pendulum", 10, box, every=True)


def test_the_default_config_is_split_yaml():
    """The default light config is conf/verify/split.yaml (with 200 samples and no bars),
    mode included: ReachConfig's own default mode moved to tight, and the callback's with it."""
    from pathlib import Path

    from omegaconf import OmegaConf

    split = OmegaConf.load(Path(__file__).parents[1] / "conf" / "verify" / "split.yaml")
    config = CertCallback("pendulum", 10, BOX).config
    for key, value in split.items():
        if key != "defaults":
            assert getattr(config, key) == value, key
    assert (config.n_samples, config.progress) == (200, False)


def test_a_model_that_cannot_drive_the_env_stops_before_training():
    model = tiny_ppo(make_env("pendulum", image_size=12))
    box = {"theta": (0, 1), "theta_dot": (0, 0)}
    with pytest.raises(ValueError, match=r"observes shape \(433,\) but the env gives \(301,\)"):
        model.learn(64, callback=CertCallback("pendulum", 10, box))
    cartpole = {"x": (0, 0), "x_dot": (0, 0), "theta": (0, 0), "theta_dot": (0, 0)}
    with pytest.raises(ValueError, match="the model has box actions but 'cartpole' has discrete"):
        model.learn(64, callback=CertCallback("cartpole", 12, cartpole))


def test_a_model_on_normalised_observations_is_refused():
    """VecNormalize's default (norm_obs=True) feeds the policy normalised pixels; verifying
    the rendered ones would verify another closed loop. Rewards only (norm_obs=False) is fine."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    box = {"theta": (0.7, 0.71), "theta_dot": (0, 0)}
    for norm_obs in (True, False):
        venv = DummyVecEnv([lambda: make_env("pendulum", image_size=10)])
        venv = VecNormalize(venv, norm_obs=norm_obs)
        model = tiny_ppo(venv, center=make_env("pendulum", image_size=10))
        with_capture(model)
        cert = CertCallback("pendulum", 10, box, horizon=1, every=64, figure=False)
        if norm_obs:
            with pytest.raises(ValueError, match=r"normalises observations .*norm_obs=False"):
                model.learn(64, callback=cert)
        else:
            model.learn(64, callback=cert)
            assert [r["failed"] for r in cert.results] == [False]


def test_progress_prints_the_end_once(capsys):
    """A run whose total is not a whole number of rollouts goes past it: the progress line at
    the total comes once, not once per step of the last rollout."""
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    model.learn(total_timesteps=100, callback=ProgressCallback(100, every=50))
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "steps/s" in ln]
    assert [ln.split()[0] for ln in lines] == ["50/100", "100/100"]
