"""The Hydra apps: composed configs through the library functions, the README's verify command
as a subprocess, bad input that writes nothing, and one real multirun."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from background import Command
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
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
        + ["policy.pixel_scale=0.5", "train.checkpoint_every=2048"],
    )
    report = train(cfg, d / "run")
    assert (d / "run" / "model.zip").exists() and (d / "run" / "train.json").exists()
    assert report["eval_episodes"] == 1 and report["pixel_scale"] == 0.5
    # 512 steps asked for; PPO runs whole rollouts of 4 envs x 1024 steps
    assert report["timesteps"] == 512 and report["trained_timesteps"] == 4096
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
    # train.checkpoint_every=2048: 4 envs x 1024 steps, a checkpoint at 2048 and 4096 steps
    # (the last one taken in the rollout, before PPO's last update)
    saved = sorted(p.name for p in (policy.parent / "run" / "checkpoints").glob("*.zip"))
    assert saved == ["model_2048_steps.zip", "model_4096_steps.zip"]
    first = PPO.load(policy.parent / "run" / "checkpoints" / saved[0], device="cpu")
    assert first.num_timesteps == 2048
    assert first.predict(obs, deterministic=True)[0].shape == (16, 1)


def test_train_resumes_from_a_checkpoint(policy, tmp_path):
    """train.resume: the fixture's checkpoint at 2048 steps (with its reward statistics:
    Pendulum normalises rewards) goes on to train.total_timesteps in all, at
    train.resume_learning_rate where given (the checkpoint's 1e-3 otherwise)."""
    ckpt = policy.parent / "run" / "checkpoints" / "model_2048_steps.zip"
    assert (ckpt.parent / "model_vecnormalize_2048_steps.pkl").is_file()
    base = ["env=pendulum", "image_size=10", "train=quick", "policy=tiny", "policy.pixel_scale=0.5"]
    # (PPO trains whole rollouts of 4 envs x 1024 steps: 2048 + 4096)
    assert PPO.load(ckpt, device="cpu").learning_rate == 1e-3
    more = [f"train.resume={ckpt}", "train.total_timesteps=6144", "train.resume_learning_rate=2e-4"]
    report = train(_cfg("train_app", base + more), tmp_path / "run")
    assert report["resumed_from"] == {"checkpoint": str(ckpt), "steps": 2048}
    resumed = PPO.load(tmp_path / "run" / "model.zip", device="cpu")
    assert resumed.num_timesteps == 6144 and resumed.learning_rate == 2e-4
    # the rate the optimizer trained with (SB3 sets it from the schedule at every update)
    assert [g["lr"] for g in resumed.policy.optimizer.param_groups] == [2e-4]
    # a checkpoint that is already as far as the run would go
    cfg = _cfg("train_app", base + [f"train.resume={ckpt}", "train.total_timesteps=2048"])
    with pytest.raises(AppError, match="the checkpoint has 2048 steps already"):
        train(cfg, tmp_path / "again")
    # a checkpoint of another image size (its reward statistics, then its policy, refuse)
    other = base[:1] + ["image_size=8"] + base[2:] + [f"train.resume={ckpt}"]
    for extra in ([], ["env.ppo.norm_reward=false"]):
        with pytest.raises(AppError, match="train.resume: .* does not fit this run"):
            train(_cfg("train_app", other + extra), tmp_path / "other")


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
        # a misspelt option would otherwise run with the preset's value
        (["+verify.max_cell=4"], r"verify.max_cell: unknown option \(value 4\); the options"),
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
        (["image_size=100000"], "image_size must be an integer <= 4096, got 100000"),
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


def test_a_run_the_budget_stops_is_summed_up_and_recorded(policy, tmp_path):
    """A time budget that stops the run with every box so far inside a property leaves it
    unknown with `verified_until` and no `lost_at`: the summary says so, and the job record
    (job.json, written last) is written too (it raised KeyError: 'lost_at')."""
    cfg = _cfg(
        "verify_app",
        ["env=pendulum", "image_size=10", "horizon=3", f"policy.path={policy}"]
        + ["verify=quick", "verify.n_samples=20", "verify.budget_s=1e-3"],
    )
    result = verify(cfg, tmp_path)
    assert result.horizon_done < 3
    job = json.loads((tmp_path / "job.json").read_text())
    assert job["status"] == "ok" and job["T"] == result.horizon_done and job["horizon"] == 3
    assert job["stopped"].startswith("the time budget")
    assert job["prop theta_dot"] == f"unknown (in to {result.horizon_done})"
    log = (tmp_path / "verify.log").read_text()
    assert "stopped early: the time budget" in log
    assert (
        f"theta_dot in [-8, 8]: unknown: the reachable box of every step 0..{result.horizon_done}"
        " lies inside it, but the run stopped before its horizon" in log
    )
    assert "step None" not in log


def test_wrong_file_is_named(tmp_path):
    bad = tmp_path / "notapolicy.zip"
    bad.write_text("hello")
    cfg = _cfg("verify_app", ["env=pendulum", "image_size=10", f"policy.path={bad}"])
    with pytest.raises(AppError, match="cannot load .* as a Stable-Baselines3 PPO model"):
        verify(cfg, tmp_path)


README_VERIFY = Command(
    "readme-verify",
    lambda d: [
        sys.executable,
        "verify/verify.py",
        "env=pendulum",
        "image_size=25",
        "horizon=2",
        "policy.path=results/policies/pendulum_25px.zip",
        f"hydra.run.dir={d / 'run'}",
        "verify.n_samples=100",
    ],
)


@README_VERIFY.test
def test_the_readme_verify_command():
    """The README's `verify/verify.py env=pendulum image_size=25 ... policy.path=PATH.zip
    hydra.run.dir=DIR`, on the shipped 25 px policy (a short horizon to stay quick)."""
    out, d = README_VERIFY.result()
    run = d / "run"
    assert out.returncode == 0, out.stderr[-2000:]
    assert "escapes: 0 of 100" in out.stdout
    assert (run / "reach.json").exists() and (run / "reach.png").exists()
    # verify.log holds the summary, and its last line names every file written
    log = (run / "verify.log").read_text()
    assert "escapes: 0 of 100" in log and "theta (rad = deg)" in log
    last = log.strip().splitlines()[-1]
    assert last.startswith("wrote ")
    for f in ("reach.json", "reach.png", "samples.npz", "verify.log"):
        assert str(run / f) in last
    # (a missing policy file: exit 2 with one error line, in
    # test_configuration_errors_are_reported_before_torch_is_imported)


MULTIRUN = Command(
    "multirun",
    lambda d: [
        sys.executable,
        "train/train.py",
        "-m",
        "env=pendulum,cartpole",
        "image_size=8",
        "train=quick",
        "policy=tiny",
        "train.eval_episodes=0",
        "env.ppo.n_steps=32",  # (Pendulum's own 1024 x 4 envs would be one 9 s rollout)
        f"hydra.sweep.dir={d / 'sweep'}",
        "hydra/launcher=serial",
    ],
    timeout=900,
)


@MULTIRUN.test
def test_a_real_multirun():
    out, d = MULTIRUN.result()
    sweep = d / "sweep"
    assert out.returncode == 0, out.stderr[-2000:]
    reports = sorted(json.loads(p.read_text())["env"] for p in sweep.glob("*/train.json"))
    assert reports == ["cartpole", "pendulum"]
    # the sweep's summary over its jobs, markdown and JSON
    jobs = json.loads((sweep / "summary.json").read_text())["jobs"]
    assert sorted(j["env"] for j in jobs) == ["cartpole", "pendulum"]
    md = (sweep / "summary.md").read_text()
    assert "2 jobs, 0 failed" in md and md.count("| ok |") == 2


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["train.total_timesteps=0"], "train.total_timesteps must be an integer >= 1, got 0"),
        (["train.randomize=true"], "train.randomize=true needs a nuisance box"),
        (["train.checkpoint_every=-1"], "train.checkpoint_every must be an integer >= 0, got -1"),
        (["train.resume=/no/such/model.zip"], "train.resume: no such checkpoint: /no/such/m"),
        (["train.resume_learning_rate=1e-4"], "train.resume_learning_rate: set train.resume too"),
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
        (["env.ppo.n_envs=0"], "env.ppo.n_envs must be an integer >= 1, got 0"),
        (["env.ppo.n_envs=two"], "env.ppo.n_envs must be an integer >= 1, got 'two'"),
        (["env.ppo.n_steps=-5"], "env.ppo.n_steps must be an integer >= 1, got -5"),
        (
            ["+env.ppo.n_step=32"],
            "PPO from env.ppo and policy: .*unexpected keyword argument 'n_step'",
        ),
        # read after training: a bad value would lose the trained model
        (["train.eval_episodes=ten"], "train.eval_episodes must be an integer >= 0, got 'ten'"),
        (["train.tensorboard=yes"], "train.tensorboard must be true or false, got 'yes'"),
        (["seed=-1"], "seed must be an integer >= 0, got -1"),
        (["env.reset_options=5"], "env.reset_options must map reset.. options to values"),
        (
            ["train.cert.every=100", "train.cert.background=maybe"],
            "train.cert.background must be true or false, got 'maybe'",
        ),
        (
            ["train.cert.every=100", "+train.cert.max_cell=4"],
            r"train.cert.max_cell: unknown option \(value 4\)",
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


# ------------------------------------------------------------ errors before torch is imported

TORCH_FREE = """
import contextlib, io, json, runpy, sys
out, cases, run_dir = [], json.loads(sys.argv[1]), sys.argv[2]
for args in cases:
    sys.argv = ["verify/verify.py", *args, "hydra.run.dir=" + run_dir]
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            runpy.run_path("verify/verify.py", run_name="__main__")
        code = 0
    except SystemExit as e:
        code = e.code
    out.append({"code": code, "stderr": err.getvalue(), "torch": "torch" in sys.modules})
print(json.dumps(out))
"""

CONFIG_ERRORS = [
    (["env.initial_box.theta=[0.8,0.7]"], "env.initial_box.theta is inverted: lo=0.8 > hi=0.7"),
    (["env.initial_box.theta=[nan,0.7]"], "env.initial_box.theta must be finite"),
    (["+env.initial_box.omega=[0,1]"], r"unknown \['omega'\]"),
    (["+env.properties.omega=[0,1]"], "env.properties.omega: unknown state variable"),
    (["env.name=pong"], "unknown environment 'pong'"),
    (["horizon=0"], "horizon must be an integer >= 1, got 0"),
    (["image_size=7"], "image_size must be an integer >= 8, got 7"),
    (["verify.mode=loose"], "verify.mode must be one of"),
    (["+verify.max_cell=4"], "verify.max_cell: unknown option"),
    (["+env.nuisance.blur=[0,1]"], "env.nuisance.blur: unknown nuisance"),
    (["threads=0"], "threads must be an integer >= 1, got 0"),
    (["policy.path=/no/such.zip"], "policy file not found: /no/such.zip"),
]


CONFIG_RUN = Command(
    "config-errors",
    lambda d: [
        sys.executable,
        "-c",
        TORCH_FREE,
        json.dumps([["env=pendulum", *args] for args, _ in CONFIG_ERRORS]),
        str(d / "run"),
    ],
    timeout=300,
)


@CONFIG_RUN.test
def test_configuration_errors_are_reported_before_torch_is_imported():
    out, d = CONFIG_RUN.result()
    assert out.returncode == 0, out.stderr[-2000:]
    results = json.loads(out.stdout.strip().splitlines()[-1])
    for (args, message), r in zip(CONFIG_ERRORS, results, strict=True):
        assert r["code"] == 2, (args, r)
        lines = r["stderr"].strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (args, r["stderr"])
        assert __import__("re").search(message, lines[0]), (args, lines[0])
        assert not r["torch"], f"{args}: torch was imported before the error"
    assert not (d / "run" / "reach.json").exists()


# ------------------------------------------------------------------- a user's env (factory)


@pytest.fixture(scope="module")
def rail_policy(tmp_path_factory):
    """An untrained tiny actor for the tests' user env (tests/userenv.py) at 10 px."""
    import userenv

    from certgym.policy import policy_kwargs, ship_model

    env = userenv.make_parts(10).env
    path = tmp_path_factory.mktemp("rail") / "rail_10px.zip"
    kwargs = policy_kwargs("tiny", center=env)
    ship_model(PPO("MlpPolicy", env, seed=0, device="cpu", policy_kwargs=kwargs), path)
    return path


RAIL = ["env=custom", "env.factory._target_=userenv.make_parts", "image_size=10"]
RAIL_BOX = "env.initial_box={pos:[-0.2,0.2],vel:[0.0,0.0]}"


def test_verify_app_takes_a_users_env_through_its_factory(rail_policy, tmp_path):
    cfg = _cfg(
        "verify_app",
        RAIL
        + [
            RAIL_BOX,
            "env.properties={pos:[-1.0,1.0]}",
            "horizon=3",
            f"policy.path={rail_policy}",
            "verify=quick",
        ],
    )
    result = verify(cfg, tmp_path)
    assert result.escapes == 0 and result.state_names == ("pos", "vel")
    rec = json.loads((tmp_path / "reach.json").read_text())
    assert rec["env"] == "rail" and np.asarray(rec["boxes"]).shape == (4, 2, 2)
    assert rec["properties"][0]["variable"] == "pos"
    assert "pos in [-1, 1]" in (tmp_path / "verify.log").read_text()


def test_a_run_that_fails_its_soundness_check_is_an_error_that_verifies_nothing(
    rail_policy, tmp_path
):
    """A System that models another loop (3 times the env's push): the samples escape, no
    property is verified, and the app stops with an error after writing its files."""
    over = RAIL[:1] + ["env.factory._target_=userenv.wrong_parts", "image_size=10"]
    cfg = _cfg(
        "verify_app",
        over
        + [
            "env.initial_box={pos:[-0.2,0.2],vel:[0.5,0.5]}",
            "env.properties={pos:[-5.0,5.0]}",
            "horizon=3",
            f"policy.path={rail_policy}",
            "verify=quick",
        ],
    )
    with pytest.raises(AppError, match=r"soundness check failed: [1-9]\d* of"):
        verify(cfg, tmp_path)
    rec = json.loads((tmp_path / "reach.json").read_text())
    assert rec["escapes"] > 0
    (p,) = rec["properties"]
    assert p["status"] == "unknown" and p["unsound"] == rec["escapes"]
    log = (tmp_path / "verify.log").read_text()
    assert "FAILED: these sets are not sound" in log and "verify nothing" in log


def test_train_app_takes_a_users_env_through_its_factory(tmp_path):
    cfg = _cfg(
        "train_app",
        RAIL
        + [
            RAIL_BOX,
            "train=quick",
            "policy=tiny",
            "train.total_timesteps=64",
            "env.ppo.n_envs=1",
            "env.ppo.n_steps=64",
            "env.ppo.n_epochs=1",
            "env.max_episode_steps=20",
            f"train.out={tmp_path / 'rail.zip'}",
            "train.cert.every=32",  # CertCallback on the user's (scene, system, env)
            "train.cert.horizon=2",
            "train.cert.n_samples=50",
        ],
    )
    report = train(cfg, tmp_path / "run")
    assert report["env"] == "custom" and report["eval_episodes"] == 1
    assert report["cert"] and all(r["escapes"] == 0 for r in report["cert"])
    model = PPO.load(tmp_path / "rail.zip", device="cpu")
    assert model.observation_space.shape == (3 * 10 * 10 + 1,)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["env=custom"], r"env.factory._target_ is not set"),
        (
            ["env=custom", "env.factory._target_=userenv.nothing_here", RAIL_BOX],
            "env.factory userenv.nothing_here: ",
        ),
        (
            ["env=custom", "env.factory._target_=userenv.Rail", RAIL_BOX],
            r"env.factory userenv.Rail: Error in call to target 'userenv.Rail': TypeError",
        ),
        (
            ["env=custom", "env.factory._target_=userenv.not_parts", RAIL_BOX],
            r"env.factory userenv.not_parts must return \(scene, system, env\), got str",
        ),
        (
            ["env=custom", "env.factory._target_=userenv.make_parts", "env.initial_box={x:[0,1]}"],
            r"env.initial_box needs \['pos', 'vel'\]",
        ),
        (["env=custom", "env.factory._target_=userenv.make_parts"], "env.initial_box is not set"),
    ],
)
def test_a_bad_factory_is_named(rail_policy, tmp_path, overrides, message):
    cfg = _cfg("verify_app", overrides + ["image_size=10", f"policy.path={rail_policy}"])
    with pytest.raises(AppError, match=message):
        verify(cfg, tmp_path)
    assert not (tmp_path / "reach.json").exists()


@pytest.mark.parametrize(
    "preset", sorted(p.stem for p in (ROOT / "conf" / "verify").glob("*.yaml"))
)
def test_every_verify_preset_is_a_valid_reach_config(preset):
    """Each conf/verify/ preset composes and gives a ReachConfig with its own keys."""
    from certgym.apps.config import reach_config

    cfg = _cfg("verify_app", [f"verify={preset}"])
    rc = reach_config(cfg.verify, "verify")
    own = OmegaConf.load(ROOT / "conf" / "verify" / f"{preset}.yaml")
    for key, value in own.items():
        if key != "defaults":
            assert getattr(rc, key) == value, (preset, key)


def test_the_earlier_alpha_crown_name_still_sets_alpha():
    """`verify.alpha_crown` (alpha's earlier name) wins over the preset's `alpha: off`."""
    from certgym.apps.config import reach_config

    cfg = _cfg("verify_app", ["+verify.alpha_crown=final"])
    assert reach_config(cfg.verify, "verify").alpha == "final"


def test_the_built_in_tables_match_the_library():
    """apps keeps torch-free copies of the built-in envs' names; they must not drift."""
    import certgym
    from certgym.apps import BUILTIN_GYM_IDS, BUILTIN_STATE_NAMES, NUISANCE_NAMES
    from certgym.envs import GYM_ID, MAX_STEPS, REWARD_THRESHOLD
    from certgym.scene.builtin import STATE_NAMES
    from certgym.scene.scene import NUISANCE

    assert BUILTIN_STATE_NAMES == STATE_NAMES and BUILTIN_GYM_IDS == GYM_ID
    assert NUISANCE_NAMES == tuple(NUISANCE)
    for gid, (name, steps, threshold) in certgym.REGISTERED.items():
        assert GYM_ID[name] == gid and MAX_STEPS[name] == steps
        assert REWARD_THRESHOLD[name] == threshold


IMPORT = Command(
    "import-certgym",
    lambda d: [
        sys.executable,
        "-c",
        "import sys, certgym, gymnasium; assert 'certgym/Acrobot-v1' in gymnasium.registry; "
        "print('torch' in sys.modules); certgym.Pose; print('torch' in sys.modules)",
    ],
    timeout=120,
)


@IMPORT.test
def test_import_certgym_does_not_import_torch():
    out, _ = IMPORT.result()
    assert out.stdout.split() == ["False", "True"], out.stderr[-1000:]


# ---------------------------------------------------------------------- output a person reads


def _fake_result():
    from types import SimpleNamespace

    boxes = np.array([[[0.0, 0.1], [0.0, 0.0]], [[0.0, 0.3], [0.1, 0.2]]])
    props = [
        {"variable": "theta", "bounds": [-0.2, 0.2], "status": "unknown", "lost_at": 1},
        {"variable": "v", "bounds": [-1.0, 1.0], "status": "verified"},
        {
            "variable": "v",
            "bounds": [-1.0, 0.15],
            "status": "violated",
            "lost_at": 1,
            "counterexample": {"initial_state": [0.05, 0.0], "step": 1, "value": 0.17},
        },
    ]
    return SimpleNamespace(
        state_names=("theta", "v"),
        boxes=boxes,
        slackness_upper=[0.0, 0.1],
        slackness_lower=[0.0, 0.05],
        cells_per_step=[1, 2],
        escapes=0,
        n_samples=50,
        properties=props,
        stopped="",
        timings_s={"per_step": 0.5, "observation": 0.1},
    )


def test_the_summary_gives_degrees_and_explains_each_verdict():
    from certgym.apps import summary

    text = summary(_fake_result())
    assert "[+0.0000, +0.3000] = [+0.00°, +17.19°]" in text  # theta: radians and degrees
    assert (
        "theta in [-11.46°, +11.46°] (= [-0.2000, 0.2000] rad): unknown: the reachable box "
        "left it at step 1" in text
    )
    assert "and none of the 50 sampled trajectories did" in text
    assert "v in [-1, 1]: verified: the reachable box of every step 0..1 lies inside it" in text
    assert (
        "v in [-1, 0.15]: violated: a sampled closed-loop trajectory from x0 = [0.05, 0] "
        "reaches v = +0.17 at step 1" in text
    )
    assert "escapes: 0 of 50" in text
    # a budget-stopped run whose boxes stayed inside: unknown, with no step it was lost at
    r = _fake_result()
    r.properties = [
        {"variable": "v", "bounds": [-1.0, 1.0], "status": "unknown", "verified_until": 1}
    ]
    text = summary(r)
    assert (
        "v in [-1, 1]: unknown: the reachable box of every step 0..1 lies inside it, but the "
        "run stopped before its horizon (the time budget" in text
    )
    assert "step None" not in text
    # inside at every step, but sampled trajectories escape the sets: unsound, not "lost"
    r.properties = [{"variable": "v", "bounds": [-1.0, 1.0], "status": "unknown", "unsound": 3}]
    text = summary(r)
    assert "every step 0..1 lies inside it, but 3 sampled trajectories leave" in text
    assert "step None" not in text


def test_a_job_that_raises_unexpectedly_is_recorded_in_a_multirun(tmp_path, monkeypatch, capsys):
    """In a multirun any job's exception (a user's env that raises, say) becomes its job
    record, so the sweep's summary still comes; alone, it raises as Python gives it."""
    import types

    from hydra.core.hydra_config import HydraConfig

    from certgym.apps import output

    def job(cfg, run_dir):
        raise RuntimeError("the env broke")

    hc = types.SimpleNamespace(runtime=types.SimpleNamespace(output_dir=str(tmp_path)))
    monkeypatch.setattr(HydraConfig, "get", staticmethod(lambda: hc))
    monkeypatch.setattr(output, "in_multirun", lambda: True)
    assert output.run_app(job, OmegaConf.create({}), "verify") is None
    rec = json.loads((tmp_path / "job.json").read_text())
    assert rec["status"] == "error" and rec["error"] == "RuntimeError: the env broke"
    assert "Traceback" in capsys.readouterr().err
    monkeypatch.setattr(output, "in_multirun", lambda: False)
    with pytest.raises(RuntimeError, match="the env broke"):
        output.run_app(job, OmegaConf.create({}), "verify")
