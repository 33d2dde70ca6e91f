"""The two jobs: `verify` (load a policy, check it fits the environment, run the reachability
analysis and write reach.json, reach.png, samples.npz and verify.log; `load_reach` reads a run
directory back) and `train` (PPO on a pixel environment, with CertCallback when asked)."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from certgym.apps.config import (
    AppError,
    VerifyJob,
    _abs,
    _box_from,
    _flag,
    _int,
    _load_policy,
    _plain,
    _positive,
    _properties_from,
    _threads,
    check_verify,
    env_parts,
    env_spec,
    reach_config,
)
from certgym.apps.output import (
    _emit,
    _log_name,
    _write_atomic,
    summary,
    write_job_record,
)
from certgym.utils import guess_angles, stage

# ------------------------------------------------------------------------------------ verify


def verify(cfg: DictConfig, run_dir: Path, job: VerifyJob | None = None, model=None):
    """Reachability of the configured policy; writes reach.json, reach.png, samples.npz and
    verify.log in `run_dir` and returns the ReachResult. (`job` and `model`: already checked
    or loaded by a caller, e.g. the benchmark app.)"""
    started = time.time()
    # CHECKS (torch-free for built-in envs; nothing is written until they all pass)
    job = job or check_verify(cfg)
    _threads(cfg)
    spec = job.spec
    prog = job.reach.progress

    # LOAD
    with stage(f"loading {spec.name} at {spec.image_size} px", enabled=prog):
        from certgym.reach import reach

        parts = env_parts(spec)
    box, props = job.box, job.properties
    names = tuple(parts.scene.state_names)
    if box is None:  # a user's env: its state names are known now (still before any bound)
        box = _box_from(cfg.env.initial_box, names)
        props = _properties_from(cfg.env.get("properties"), names)
    if model is None:
        with stage(f"loading policy {job.policy}", enabled=prog):
            model = _load_policy(
                job.policy, parts.env.observation_space.shape, spec.name, spec.image_size
            )

    # RUN
    try:
        result = reach(
            model,
            parts.scene,
            job.horizon,
            box,
            config=job.reach,
            properties=props,
            system=parts.system,
            env=parts.env,
            policy_path=str(job.policy) if job.policy else None,
        )
    except ValueError as err:
        raise AppError(str(err)) from err

    # OUTPUT
    angles = spec.angles if spec.angles is not None else guess_angles(names)
    run_dir.mkdir(parents=True, exist_ok=True)
    record = result.to_json()
    record["reach_config"] = record.pop("config")  # the ReachConfig used
    record["config"] = OmegaConf.to_container(cfg, resolve=True)  # the whole app config
    record["angles"] = list(angles)
    _write_atomic(
        run_dir / "reach.json", lambda p: p.write_text(json.dumps(record, indent=2) + "\n")
    )

    def savez(p):
        with open(p, "wb") as f:
            np.savez_compressed(f, samples=result.samples)

    _write_atomic(run_dir / "samples.npz", savez)
    with stage("drawing reach.png", enabled=prog):
        from certgym.plotting import reach_figure, save_figure

        fig = reach_figure(result, angles=angles)
        save_figure(fig, run_dir / "reach.png")
    logname = _log_name("verify.log")
    text = summary(result, angles)
    written = ", ".join(
        str(run_dir / f) for f in ("reach.json", "reach.png", "samples.npz", logname)
    )
    _emit(text + f"\nwrote {written}", run_dir, logname)
    if result.escapes:  # the files stay, to look into; the job is a failure
        raise AppError(
            f"the soundness check failed: {result.escapes} of {result.n_samples} sampled "
            "closed-loop trajectories leave the reachable sets, so they certify nothing; the "
            "verifier's model of the loop is not the real one (most often a System whose step "
            f"differs from the env's); the trajectories are in {run_dir / 'samples.npz'}"
        )
    write_job_record(
        run_dir,
        {
            "app": "verify",
            "status": "ok",
            **_verify_row(result, angles),
            "started": started,
            "finished": time.time(),
        },
    )
    return result


def _verify_row(result, angles) -> dict:
    """The summary-table row of one verification."""
    b = np.asarray(result.boxes)[-1]
    row = {
        "env": result.env,
        "px": result.image_size,
        "T": result.horizon_done,
        "horizon": result.horizon,
        "stopped": getattr(result, "stopped", "") or None,  # why T < horizon, if it is
        "mode": result.mode,
        "cells": (result.cells_per_step or [None])[-1],
        "escapes": f"{result.escapes}/{result.n_samples}",
    }
    for p in result.properties:
        s = p["status"]
        if "lost_at" in p and s == "unknown":  # where the box left it
            s += f"@{p['lost_at']}"
        elif p.get("unsound"):  # inside, but sampled trajectories escape the sets
            s += f" (unsound: {p['unsound']} escapes)"
        elif "verified_until" in p:  # inside, until a time budget stopped the run
            s += f" (in to {p['verified_until']})"
        row[f"prop {p['variable']}"] = s
    for k, n in enumerate(result.state_names):
        w = float(b[k, 1] - b[k, 0])
        row[f"width {n}"] = f"{math.degrees(w):.3g}°" if n in angles else f"{w:.4g}"
    row["s/step"] = round(float(result.timings_s.get("per_step", 0.0)), 4)
    return row


def load_reach(run_dir) -> Any:
    """A verify run's result from its directory (reach.json and samples.npz), with the
    attributes the figures read (state_names, boxes, cell_boxes, samples, ...)."""
    from types import SimpleNamespace

    run_dir = Path(run_dir)
    rec = json.loads((run_dir / "reach.json").read_text())
    ns = SimpleNamespace(**rec)
    ns.state_names = tuple(rec["state_names"])
    ns.boxes = np.asarray(rec["boxes"], dtype=float)
    ns.initial_box = np.asarray(rec["initial_box"], dtype=float)
    ns.cell_boxes = [
        np.asarray(c, dtype=float).reshape(-1, len(ns.state_names), 2) for c in rec["cell_boxes"]
    ]
    ns.samples = np.load(run_dir / "samples.npz")["samples"]
    return ns


# ------------------------------------------------------------------------------------- train


def _vecnormalize_of(checkpoint: Path) -> Path:
    """The reward statistics SB3's CheckpointCallback saves beside a checkpoint
    `<prefix>_<steps>_steps.zip`: `<prefix>_vecnormalize_<steps>_steps.pkl`."""
    prefix, _, steps = checkpoint.stem.rpartition("_steps")[0].rpartition("_")
    return checkpoint.with_name(f"{prefix}_vecnormalize_{steps}_steps.pkl")


def train(cfg: DictConfig, run_dir: Path) -> dict:
    """PPO on the configured pixel environment; writes model.zip and train.json in `run_dir`
    (and a shipped copy at `train.out`). Returns the train.json record."""
    started = time.time()
    # CONFIG (torch-free checks first)
    spec = env_spec(cfg)
    size = spec.image_size
    ppo = _plain(cfg.env.ppo)
    n_envs = _int(ppo.pop("n_envs", 1), "env.ppo.n_envs")
    for key in ("n_steps", "batch_size", "n_epochs"):  # counts SB3 would take as they come
        if key in ppo:
            _int(ppo[key], f"env.ppo.{key}", 2 if key == "batch_size" else 1)
    # rewards scaled by a running estimate of the return's spread (SB3's VecNormalize on the
    # rewards only): training's business, the actor (and so what is verified) is unchanged
    norm_reward = _flag(ppo.pop("norm_reward", False), "env.ppo.norm_reward")
    total = _int(cfg.train.total_timesteps, "train.total_timesteps")
    seed = _int(cfg.seed, "seed", 0)
    # read after training, when a bad value would cost the trained model
    eval_episodes = _int(cfg.train.eval_episodes, "train.eval_episodes", 0)
    tensorboard = _flag(cfg.train.tensorboard, "train.tensorboard")
    checkpoint_every = _int(cfg.train.get("checkpoint_every", 0), "train.checkpoint_every", 0)
    resume = cfg.train.get("resume")
    if resume is not None:
        resume = _abs(str(resume))
        if not resume.is_file():
            raise AppError(f"train.resume: no such checkpoint: {resume}")
    resume_lr = cfg.train.get("resume_learning_rate")
    if resume_lr is not None:
        if resume is None:
            raise AppError(
                "train.resume_learning_rate: set train.resume too (it is for a resumed run)"
            )
        resume_lr = _positive(resume_lr, "train.resume_learning_rate")
    cert = cfg.train.get("cert")
    cert_every = _int(cert.every, "train.cert.every", 0) if cert else 0
    if cert_every:
        cert_horizon = _int(cert.horizon, "train.cert.horizon")
        cert_samples = _int(cert.n_samples, "train.cert.n_samples")
        cert_background = _flag(cert.get("background", False), "train.cert.background")
        cert_cfg = reach_config(
            cert,
            "train.cert",
            own=("every", "horizon", "background"),
            n_samples=cert_samples,
            progress=False,
        )
    randomize = _flag(cfg.train.randomize, "train.randomize")
    if randomize and not spec.nuisance:
        raise AppError("train.randomize=true needs a nuisance box (env.nuisance)")
    pixel_scale = cfg.policy.get("pixel_scale")
    if pixel_scale is not None and (
        isinstance(pixel_scale, bool)
        or not isinstance(pixel_scale, (int, float))
        or not (math.isfinite(pixel_scale) and pixel_scale > 0)
    ):
        raise AppError(f"policy.pixel_scale must be a positive number, got {pixel_scale!r}")

    def cert_checks(names):
        box = _box_from(cfg.env.initial_box, names)
        box = {n: tuple(b) for n, b in zip(names, box.tolist(), strict=True)}
        return box, _properties_from(cfg.env.get("properties"), names)

    if cert_every and spec.state_names is not None:
        cert_box, cert_props = cert_checks(spec.state_names)
    reset_options = _plain(cfg.env.get("reset_options")) or None
    if reset_options is not None and not isinstance(reset_options, dict):
        raise AppError(
            "env.reset_options must map reset() options to values, e.g. "
            f"{{x_init: 1.0, y_init: 1.0}}, got {reset_options!r}"
        )
    max_steps = cfg.env.get("max_episode_steps")
    if max_steps is not None:
        max_steps = _int(max_steps, "env.max_episode_steps")
    _threads(cfg)

    # SET-UP
    import gymnasium as gym
    from gymnasium.wrappers import TimeLimit
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor

    from certgym.callbacks import CertCallback, ProgressCallback
    from certgym.policy import policy_kwargs, ship_model
    from certgym.policy.sb3 import centering, episode_returns
    from certgym.vec_env import BatchedVecEnv, make_vec_env
    from certgym.wrappers import ResetOptions

    if spec.builtin and max_steps is None:
        from certgym.envs import MAX_STEPS

        max_steps = MAX_STEPS[spec.name]
    first = env_parts(spec)  # the verified parts; the factory is checked before training
    if cert_every and spec.state_names is None:
        cert_box, cert_props = cert_checks(tuple(first.scene.state_names))

    def with_options(env):
        return ResetOptions(env, reset_options) if reset_options else env

    def limited(env):
        return TimeLimit(env, max_steps) if max_steps else env

    # Monitor(TimeLimit(ResetOptions(wrapper))) per env, all rendered in one batched call.
    if spec.builtin:
        venv = make_vec_env(
            spec.name,
            n_envs,
            image_size=size,
            seed=seed,
            nuisance=spec.nuisance,
            randomize=randomize,
            reset_options=reset_options,
            max_episode_steps=max_steps,
        )
    else:

        def factory(rank):
            def make():
                env = with_options(env_parts(spec, randomize=randomize).env)
                env.reset(seed=seed + rank)
                return Monitor(limited(env))

            return make

        venv = BatchedVecEnv([factory(i) for i in range(n_envs)])
    if norm_reward:
        from stable_baselines3.common.vec_env import VecNormalize

        # a checkpoint's reward statistics, where it has them (see `_vecnormalize_of`)
        stats = _vecnormalize_of(resume) if resume else None
        if stats is not None and stats.is_file():
            try:
                venv = VecNormalize.load(str(stats), venv)
            except (ValueError, AssertionError) as err:  # another env or size
                raise AppError(f"train.resume: {stats} does not fit this run: {err}") from err
        else:
            venv = VecNormalize(
                venv, norm_obs=False, norm_reward=True, gamma=ppo.get("gamma", 0.99)
            )
    ppo["batch_size"] = min(int(ppo.get("batch_size", 64)), n_envs * int(ppo.get("n_steps", 2048)))
    try:
        center = centering(first.env, None if pixel_scale is None else float(pixel_scale))
        activation = cfg.policy.activation or cfg.env.get("activation")
        kwargs = policy_kwargs(cfg.policy.preset, activation, center=center)
    except ValueError as err:
        raise AppError(str(err)) from err
    callbacks = [ProgressCallback(total, every=max(total // 20, 1))]
    if cert_every:
        # a built-in env by name; a user's as its (scene, system, env)
        where = (
            dict(env=spec.name, image_size=size)
            if spec.builtin
            else dict(env=first.env, scene=first.scene, system=first.system)
        )
        try:
            callbacks.append(
                CertCallback(
                    **where,
                    initial_box=cert_box,
                    horizon=cert_horizon,
                    every=cert_every,
                    config=cert_cfg,
                    properties=cert_props,
                    nuisance=spec.nuisance if spec.builtin else None,
                    budget_s=cert.get("budget_s"),
                    background=cert_background,
                    verbose=1,
                )
            )
        except (ValueError, TypeError) as err:
            raise AppError(f"train.cert: {err}") from err
    if checkpoint_every:
        from stable_baselines3.common.callbacks import CheckpointCallback

        # SB3 counts calls, each one step of every env: every checkpoint_every // n_envs calls
        callbacks.append(
            CheckpointCallback(
                max(checkpoint_every // n_envs, 1),
                str(run_dir / "checkpoints"),
                "model",
                save_vecnormalize=norm_reward,
            )
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    tb = str(run_dir / "tb") if tensorboard else None
    done = 0
    if resume:
        # the checkpoint's policy (its architecture with it), optimizer state and PPO
        # hyper-parameters (its learning rate unless train.resume_learning_rate: SB3 rebuilds
        # the schedule from it on load); the run goes on to train.total_timesteps in all (not
        # bit for bit an uninterrupted run: the envs restart and the random streams are new)
        custom = {} if resume_lr is None else {"learning_rate": resume_lr}
        try:
            model = PPO.load(
                resume, env=venv, device=cfg.device, tensorboard_log=tb, custom_objects=custom
            )
        except (ValueError, KeyError, AssertionError) as err:  # another env, size or action
            raise AppError(f"train.resume: {resume} does not fit this run: {err}") from err
        done = int(model.num_timesteps)
        if done >= total:
            raise AppError(
                f"train.resume: the checkpoint has {done} steps already, "
                f"train.total_timesteps is {total}"
            )
    else:
        try:
            model = PPO(
                "MlpPolicy",
                venv,
                seed=seed,
                device=cfg.device,
                verbose=0,
                policy_kwargs=kwargs,
                tensorboard_log=tb,
                **ppo,
            )
        except (TypeError, ValueError, AssertionError) as err:  # an unknown or bad env.ppo key
            raise AppError(f"building PPO from env.ppo and policy: {err}") from err
    print(
        f"training {spec.name} at {size} px for {total} steps ({cfg.policy.preset} actor)"
        + (f", from {done} in {resume}" if resume else ""),
        file=sys.stderr,
    )

    # LOOP
    model.learn(total_timesteps=total - done, callback=callbacks, reset_num_timesteps=not resume)

    # LOGGING
    env = limited(with_options(env_parts(spec).env))
    if not isinstance(env, gym.Env):  # pragma: no cover (the factory's env is checked above)
        raise AppError("env.factory: the env is not a gymnasium.Env")
    seeds = [seed + 1000 + k for k in range(eval_episodes)]
    returns = episode_returns(model, env, seeds)
    report = {
        "env": spec.name,
        "image_size": size,
        "timesteps": total,
        # what PPO ran: it finishes the rollout that passes `total` (n_envs x n_steps a round)
        "trained_timesteps": int(model.num_timesteps),
        "preset": cfg.policy.preset,
        "activation": kwargs["activation_fn"].__name__,
        "pixel_scale": float(kwargs["features_extractor_kwargs"]["scale"][0]),
        "eval_return_mean": float(np.mean(returns)) if returns else None,
        "eval_return_std": float(np.std(returns)) if returns else None,
        "eval_episodes": len(returns),
        "reset_options": reset_options,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if resume:
        report["resumed_from"] = {"checkpoint": str(resume), "steps": done}
    cert_cb = [c for c in callbacks if isinstance(c, CertCallback)]
    if cert_cb:
        report["cert"] = cert_cb[0].results
    model.save(run_dir / "model.zip")
    (run_dir / "train.json").write_text(json.dumps(report, indent=2) + "\n")
    if cfg.train.out:
        out = _abs(str(cfg.train.out))
        out.parent.mkdir(parents=True, exist_ok=True)
        ship_model(model, out)
        out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
        print(f"shipped {out}", file=sys.stderr)
    if returns:
        print(
            f"{spec.name} {size}px: mean return {report['eval_return_mean']:.1f} +- "
            f"{report['eval_return_std']:.1f} over {len(returns)} episodes"
        )
    row = {"env": spec.name, "px": size, "steps": total, "return": report["eval_return_mean"]}
    write_job_record(
        run_dir,
        {"app": "train", "status": "ok", **row, "started": started, "finished": time.time()},
    )
    return report
