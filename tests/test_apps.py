"""The Hydra apps: composed configs through the library functions, the README's verify command
as a subprocess, bad input that writes nothing, and one real multirun."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from stable_baselines3 import PPO

from certgym.apps import AppError, train, verify

warnings.filterwarnings("ignore", category=UserWarning)
ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")


def _cfg(name, overrides):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose(config_name=name, overrides=overrides)


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    """A policy trained for a few hundred steps at 10 px, shipped like the real ones."""
    d = tmp_path_factory.mktemp("train")
    out = d / "pendulum_10px.zip"
    cfg = _cfg(
        "train_app",
        ["env=pendulum", "image_size=10", "train=quick", "policy=tiny", f"train.out={out}"]
        + ["policy.pixel_scale=0.5"],
    )
    report = train(cfg, d / "run")
    assert (d / "run" / "model.zip").exists() and (d / "run" / "train.json").exists()
    assert report["eval_episodes"] == 1 and report["pixel_scale"] == 0.5
    return out


def test_shipped_policy_loads_and_acts_like_the_trained_one(policy):
    shipped = PPO.load(policy, device="cpu")
    full = PPO.load(policy.parent / "run" / "model.zip", device="cpu")
    obs = (
        np.random.default_rng(0).random((16,) + shipped.observation_space.shape).astype(np.float32)
    )
    assert np.array_equal(
        shipped.predict(obs, deterministic=True)[0], full.predict(obs, deterministic=True)[0]
    )
    assert policy.stat().st_size < (policy.parent / "run" / "model.zip").stat().st_size


def test_verify_writes_reach_json_and_png(policy, tmp_path):
    cfg = _cfg(
        "verify_app",
        [
            "env=pendulum",
            "image_size=10",
            "horizon=2",
            f"policy.path={policy}",
            "verify.n_samples=200",
        ],
    )
    result = verify(cfg, tmp_path)
    rec = json.loads((tmp_path / "reach.json").read_text())
    for key in (
        "env",
        "image_size",
        "horizon",
        "state_names",
        "initial_box",
        "boxes",
        "timings_s",
        "policy",
        "mode",
        "partitions",
        "escapes",
        "n_samples",
        "slackness_upper",
        "slackness_lower",
        "width_ratio",
        "cell_boxes",
        "properties",
    ):
        assert key in rec, key
    assert rec["env"] == "Pendulum-v1" and rec["image_size"] == 10 and rec["horizon"] == 2
    assert np.asarray(rec["boxes"]).shape == (3, 2, 2)
    assert rec["initial_box"] == rec["boxes"][0]
    assert rec["escapes"] == 0 == result.escapes
    assert rec["policy"] == str(policy)
    assert set(rec["timings_s"]) >= {"observation", "policy", "dynamics", "total"}
    assert len(rec["slackness_upper"]) == 3
    assert (tmp_path / "reach.png").stat().st_size > 10_000
    assert np.load(tmp_path / "samples.npz")["samples"].shape == (3, 200, 2)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["policy.path=/no/such/policy.zip"], "policy file not found: /no/such/policy.zip"),
        (
            ["image_size=12"],
            r"takes observations of shape \(301,\), but pendulum at 12 px gives \(433,\)",
        ),
        (
            ["env.initial_box.theta=[0.8,0.7]"],
            r"env.initial_box.theta is inverted: lo=0.8 > hi=0.7",
        ),
        (["horizon=0"], "horizon must be an integer >= 1, got 0"),
        (["verify.mode=loose"], r"verify.mode must be one of \('symbolic', 'tight', 'paper'\)"),
        (["verify.partitions=0"], "verify.partitions must be an integer >= 1, got 0"),
        (["verify.partitions=2.5"], "verify.partitions must be an integer >= 1, got 2.5"),
        (
            ["verify.observation_mode=exact"],
            "verify.observation_mode must be one of .*, got 'exact'",
        ),
        (
            ["verify.partition=random"],
            r"verify.partition must be one of \('uniform', 'refine'\), got 'random'",
        ),
        (["verify.float32_margin=-1"], "verify.float32_margin must be a finite number >= 0"),
        (["verify.float32_margin=nan"], "verify.float32_margin must be a finite number >= 0"),
        (
            ["env.properties.theta_dot=[a,1]"],
            r"env.properties.theta_dot must be \[lo, hi\] of two numbers, got \['a', 1\]",
        ),
        (
            ["env.properties.theta_dot=['-3','3']"],
            r"env.properties.theta_dot must be \[lo, hi\] of two numbers",
        ),
        (["env.properties.theta_dot=[nan,1]"], "env.properties.theta_dot must be numbers, not NaN"),
        (["env.initial_box.theta=[0,inf]"], "env.initial_box.theta must be finite"),
        (
            ["env.initial_box.theta=[0,null]"],
            r"env.initial_box.theta must be \[lo, hi\] of two numbers, got \[0, None\]",
        ),
        (
            ["env.properties.theta_dot=[1,0]"],
            r"env.properties.theta_dot must be \[lo, hi\] with lo <= hi",
        ),
        (["+env.properties.omega=[0,1]"], "env.properties.omega: unknown state variable"),
        (["image_size=7"], "image_size must be an integer >= 8, got 7"),
        (["env.initial_box.theta=[0.1]"], r"env.initial_box.theta must be \[lo, hi\] of two"),
    ],
)
def test_bad_input_is_named_and_writes_nothing(policy, tmp_path, overrides, message):
    base = [
        "env=pendulum",
        "image_size=10",
        "horizon=2",
        f"policy.path={policy}",
        "verify.n_samples=50",
    ]
    cfg = _cfg("verify_app", base + overrides)
    with pytest.raises(AppError, match=message):
        verify(cfg, tmp_path)
    assert not any((tmp_path / f).exists() for f in ("reach.json", "reach.png", "samples.npz"))


def test_wrong_file_is_named(tmp_path):
    bad = tmp_path / "notapolicy.zip"
    bad.write_text("hello")
    cfg = _cfg("verify_app", ["env=pendulum", "image_size=10", f"policy.path={bad}"])
    with pytest.raises(AppError, match="cannot load .* as a Stable-Baselines3 PPO model"):
        verify(cfg, tmp_path)


def test_the_readme_verify_command(policy, tmp_path):
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "verify/verify.py",
        "env=pendulum",
        "image_size=10",
        "horizon=2",
        f"policy.path={policy}",
        f"hydra.run.dir={run}",
        "verify.n_samples=100",
    ]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "escapes: 0 of 100" in out.stdout
    assert (run / "reach.json").exists() and (run / "reach.png").exists()
    bad = subprocess.run(
        cmd[:5] + ["policy.path=/missing.zip", f"hydra.run.dir={tmp_path / 'bad'}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert bad.returncode == 2 and "error: policy file not found: /missing.zip" in bad.stderr
    assert not (tmp_path / "bad" / "reach.json").exists()


def test_a_real_multirun(tmp_path):
    sweep = tmp_path / "sweep"
    cmd = [
        sys.executable,
        "train/train.py",
        "-m",
        "env=pendulum,cartpole",
        "image_size=8",
        "train=quick",
        "policy=tiny",
        "train.eval_episodes=0",
        f"hydra.sweep.dir={sweep}",
        "hydra/launcher=serial",
    ]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    reports = sorted(json.loads(p.read_text())["env"] for p in sweep.glob("*/train.json"))
    assert reports == ["cartpole", "pendulum"]


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["train.total_timesteps=0"], "train.total_timesteps must be an integer >= 1, got 0"),
        (["train.randomize=true"], "train.randomize=true needs a nuisance box"),
        (["policy.pixel_scale=0"], "policy.pixel_scale must be a positive number, got 0"),
        (["policy.pixel_scale=inf"], "policy.pixel_scale must be a positive number, got inf"),
        (
            ["train.cert.every=100", "env.initial_box.theta=[1.0,0.5]"],
            "env.initial_box.theta is inverted",
        ),
        (
            ["train.cert.every=100", "train.cert.horizon=0"],
            "train.cert.horizon must be an integer >= 1",
        ),
        (["env=mountaincar"], None),
    ],
)
def test_train_bad_input_is_named_before_training(tmp_path, overrides, message):
    if message is None:  # an unknown env is Hydra's own error: the option does not exist
        with pytest.raises(Exception, match="mountaincar"):
            _cfg("train_app", ["image_size=8", "train=quick", "policy=tiny"] + overrides)
        return
    cfg = _cfg(
        "train_app", ["env=pendulum", "image_size=8", "train=quick", "policy=tiny"] + overrides
    )
    with pytest.raises(AppError, match=message):
        train(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "model.zip").exists()


def test_the_main_command_on_the_shipped_policy(tmp_path):
    """The README's main job, on the shipped CartPole policy (a short horizon to stay quick)."""
    cfg = _cfg("verify_app", ["horizon=2", "verify.n_samples=200", "verify.max_cells=16"])
    assert cfg.env.name == "cartpole" and cfg.image_size == 25
    result = verify(cfg, tmp_path)
    assert result.escapes == 0
    assert json.loads((tmp_path / "reach.json").read_text())["policy"].endswith("cartpole_25px.zip")
