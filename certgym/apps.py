"""The work behind the Hydra apps `verify/verify.py` and `train/train.py`.

Holds `verify` (load a shipped or given SB3 policy, check it fits the environment, run the
reachability analysis and write reach.json, reach.png and samples.npz) and `train` (PPO on a
pixel environment, with the checks a user needs). Both take a composed Hydra config and a run
directory, so tests call them through `hydra.compose` and the scripts stay thin. Bad input
raises `AppError` before anything is written.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from certgym.scene.builtin import STATE_NAMES, canonical_name


class AppError(Exception):
    """A configuration or input problem, reported in one line."""


def _abs(path: str) -> Path:
    """A path relative to where the app was started (Hydra changes nothing else)."""
    from hydra.utils import to_absolute_path

    return Path(to_absolute_path(path))


def _int(value, name: str, least: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise AppError(f"{name} must be an integer >= {least}, got {value!r}")
    return value


def _pair(v, where: str, finite: bool = True) -> tuple[float, float]:
    """[lo, hi] of two numbers (finite ones unless not `finite`; never NaN), or an AppError
    naming `where` and the value."""
    ok = isinstance(v, (list, tuple)) and len(v) == 2
    ok = ok and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
    if not ok:
        raise AppError(f"{where} must be [lo, hi] of two numbers, got {v!r}")
    lo, hi = float(v[0]), float(v[1])
    if math.isnan(lo) or math.isnan(hi) or (finite and (math.isinf(lo) or math.isinf(hi))):
        raise AppError(f"{where} must be {'finite' if finite else 'numbers, not NaN'}, got {v!r}")
    return lo, hi


def _properties_from(cfg_props, names) -> dict:
    props = OmegaConf.to_container(cfg_props, resolve=True) if cfg_props else {}
    if not isinstance(props, dict):
        raise AppError(f"env.properties must map state variables to [lo, hi], got {props!r}")
    out = {}
    for n, v in props.items():
        if n not in names:
            raise AppError(
                f"env.properties.{n}: unknown state variable; variables are {list(names)}"
            )
        lo, hi = _pair(v, f"env.properties.{n}", finite=False)  # one-sided: [-inf, hi]
        if lo > hi:
            raise AppError(f"env.properties.{n} must be [lo, hi] with lo <= hi, got {v!r}")
        out[n] = (lo, hi)
    return out


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _box_from(cfg_box, names) -> np.ndarray:
    box = (
        OmegaConf.to_container(cfg_box, resolve=True)
        if isinstance(cfg_box, DictConfig)
        else cfg_box
    )
    if not isinstance(box, dict):
        raise AppError(
            f"env.initial_box must map each state variable {names} to [lo, hi], got {box!r}"
        )
    missing = [n for n in names if n not in box]
    unknown = [n for n in box if n not in names]
    if missing or unknown:
        raise AppError(f"env.initial_box needs {list(names)}: missing {missing}, unknown {unknown}")
    out = np.empty((len(names), 2))
    for k, n in enumerate(names):
        lo, hi = _pair(box[n], f"env.initial_box.{n}")
        if lo > hi:
            raise AppError(f"env.initial_box.{n} is inverted: lo={lo} > hi={hi}")
        out[k] = lo, hi
    return out


def _load_policy(path: Path, expected_shape, env_name: str, size: int):
    from stable_baselines3 import PPO

    if not path.exists():
        shipped = sorted(p.name for p in path.parent.glob("*.zip")) if path.parent.exists() else []
        hint = f"; shipped policies in {path.parent}: {shipped}" if shipped else ""
        raise AppError(f"policy file not found: {path}{hint}")
    try:
        model = PPO.load(path, device="cpu")
    except Exception as err:  # noqa: BLE001 (any load failure is the user's file)
        raise AppError(f"cannot load {path} as a Stable-Baselines3 PPO model: {err}") from err
    got = tuple(model.observation_space.shape)
    if got != tuple(expected_shape):
        raise AppError(
            f"policy {path} takes observations of shape {got}, but {env_name} at {size} px gives "
            f"{tuple(expected_shape)}; was it trained at another image size?"
        )
    return model


def _summary(result, names) -> str:
    head = "step | " + " | ".join(f"{n:^23s}" for n in names) + " | slack+   slack-"
    lines = [head, "-" * len(head)]
    for t in range(result.horizon + 1):
        cells = " | ".join(f"[{b[0]:+9.4f}, {b[1]:+9.4f}]" for b in result.boxes[t])
        lines.append(
            f"{t:4d} | {cells} | {result.slackness_upper[t]:7.4f}  {result.slackness_lower[t]:7.4f}"
        )
    lines.append("")
    lines.append(
        f"escapes: {result.escapes} of {result.n_samples} sampled trajectories (must be 0)"
    )
    for p in result.properties:
        extra = (
            f" (counterexample at step {p['counterexample']['step']})"
            if p["status"] == "violated"
            else ""
        )
        lines.append(f"property {p['variable']} in {p['bounds']}: {p['status']}{extra}")
    t = result.timings_s
    lines.append(
        f"time: {t['per_step']:.3f} s per step (observation {t['observation']:.2f} s, policy "
        f"{t['policy']:.2f} s, dynamics {t['dynamics']:.2f} s in all); sampling "
        f"{t['sampling']:.2f} s"
    )
    return "\n".join(lines)


def reach_config(section, where: str, **extra):
    """A `ReachConfig` from a config section (`verify`, `train.cert`): the keys ReachConfig
    knows (others are the app's own), then `extra`; a bad value is an AppError naming
    `<where>.<key>`."""
    from certgym.reach.config import ReachConfig

    values = OmegaConf.to_container(section, resolve=True) if section is not None else {}
    if "alpha_crown" in values and "alpha" not in values:  # its earlier name
        values["alpha"] = values.pop("alpha_crown")
    kwargs = {k: v for k, v in values.items() if k in ReachConfig.keys()}
    kwargs.update(extra)
    try:
        return ReachConfig(**kwargs)
    except (TypeError, ValueError) as err:
        raise AppError(str(err).replace("ReachConfig: ", f"{where}.")) from err


def verify(cfg: DictConfig, run_dir: Path):
    """Reachability of the configured policy; writes reach.json, reach.png and samples.npz in
    `run_dir` and returns the ReachResult."""
    from certgym.envs import make_env
    from certgym.plotting import reach_figure
    from certgym.reach import reach
    from certgym.scene.builtin import make_scene

    # CHECKS (nothing is written until they all pass)
    try:
        name = canonical_name(cfg.env.name)
    except ValueError as err:
        raise AppError(str(err)) from err
    horizon = _int(cfg.horizon, "horizon")
    size = _int(cfg.image_size, "image_size", 8)
    names = STATE_NAMES[name]
    box = _box_from(cfg.env.initial_box, names)
    nuisance = OmegaConf.to_container(cfg.env.nuisance, resolve=True) if cfg.env.nuisance else None
    props = _properties_from(cfg.env.properties, names)
    try:
        rcfg = reach_config(cfg.verify, "verify")
        env = make_env(name, image_size=size, nuisance=nuisance)
        scene = make_scene(name, size, nuisance)
    except (ValueError, TypeError) as err:
        raise AppError(str(err)) from err
    if cfg.policy.path is None:
        raise AppError("policy.path is not set")
    path = _abs(str(cfg.policy.path))
    model = _load_policy(path, env.observation_space.shape, name, size)

    # RUN
    try:
        result = reach(
            model,
            scene,
            horizon,
            box,
            config=rcfg,
            properties=props,
            env=env,
            policy_path=str(path),
        )
    except ValueError as err:
        raise AppError(str(err)) from err

    # OUTPUT
    run_dir.mkdir(parents=True, exist_ok=True)
    record = result.to_json()
    record["reach_config"] = record.pop("config")  # the ReachConfig used
    record["config"] = OmegaConf.to_container(cfg, resolve=True)  # the whole app config
    _write_atomic(
        run_dir / "reach.json", lambda p: p.write_text(json.dumps(record, indent=2) + "\n")
    )

    def savez(p):
        with open(p, "wb") as f:
            np.savez_compressed(f, samples=result.samples)

    def savefig(p):
        with open(p, "wb") as f:
            fig.savefig(f, dpi=110, format="png")

    _write_atomic(run_dir / "samples.npz", savez)
    fig = reach_figure(result)
    _write_atomic(run_dir / "reach.png", savefig)
    import matplotlib.pyplot as plt

    plt.close(fig)
    print(_summary(result, names))
    print(f"wrote {run_dir / 'reach.json'}, {run_dir / 'reach.png'}")
    return result


def train(cfg: DictConfig, run_dir: Path) -> dict:
    """PPO on the configured pixel environment; writes model.zip and train.json in `run_dir`
    (and a shipped copy at `train.out`). Returns the train.json record."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    from certgym.callbacks import CertCallback, ProgressCallback
    from certgym.envs import GYM_ID, make_env
    from certgym.policy import policy_kwargs, ship_model
    from certgym.policy.sb3 import centering
    from certgym.reach import ReachConfig
    from certgym.vec_env import make_vec_env
    from certgym.wrappers import ResetOptions

    # CONFIG
    try:
        name = canonical_name(cfg.env.name)
    except ValueError as err:
        raise AppError(str(err)) from err
    size = _int(cfg.image_size, "image_size", 8)
    nuisance = OmegaConf.to_container(cfg.env.nuisance, resolve=True) if cfg.env.nuisance else None
    ppo = OmegaConf.to_container(cfg.env.ppo, resolve=True)
    n_envs = int(ppo.pop("n_envs"))
    total = _int(cfg.train.total_timesteps, "train.total_timesteps")
    cert = cfg.train.get("cert")
    cert_every = _int(cert.every, "train.cert.every", 0) if cert else 0
    if cert_every:
        cert_box = _box_from(cfg.env.initial_box, STATE_NAMES[name])
        cert_box = {n: tuple(b) for n, b in zip(STATE_NAMES[name], cert_box.tolist(), strict=True)}
        cert_horizon = _int(cert.horizon, "train.cert.horizon")
        cert_samples = _int(cert.n_samples, "train.cert.n_samples")
        cert_props = _properties_from(cfg.env.properties, STATE_NAMES[name])
    randomize = bool(cfg.train.randomize)
    if randomize and not nuisance:
        raise AppError("train.randomize=true needs a nuisance box (env.nuisance)")

    # SET-UP
    reset_options = cfg.env.get("reset_options")
    reset_options = OmegaConf.to_container(reset_options, resolve=True) if reset_options else None

    def with_options(env):
        return ResetOptions(env, reset_options) if reset_options else env

    # Monitor(TimeLimit(ResetOptions(wrapper))) per env, all rendered in one batched call.
    venv = make_vec_env(
        name,
        n_envs,
        image_size=size,
        seed=int(cfg.seed),
        nuisance=nuisance,
        randomize=randomize,
        reset_options=reset_options,
    )
    ppo["batch_size"] = min(int(ppo.get("batch_size", 64)), n_envs * int(ppo.get("n_steps", 2048)))
    try:
        pixel_scale = cfg.policy.get("pixel_scale")
        if pixel_scale is not None and (
            isinstance(pixel_scale, bool)
            or not isinstance(pixel_scale, (int, float))
            or not (math.isfinite(pixel_scale) and pixel_scale > 0)
        ):
            raise ValueError(f"policy.pixel_scale must be a positive number, got {pixel_scale!r}")
        center = make_env(name, image_size=size, nuisance=nuisance)
        center = centering(center, None if pixel_scale is None else float(pixel_scale))
        activation = cfg.policy.activation or cfg.env.get("activation")
        kwargs = policy_kwargs(cfg.policy.preset, activation, center=center)
    except ValueError as err:
        raise AppError(str(err)) from err
    run_dir.mkdir(parents=True, exist_ok=True)
    model = PPO(
        "MlpPolicy",
        venv,
        seed=int(cfg.seed),
        device=cfg.device,
        verbose=0,
        policy_kwargs=kwargs,
        tensorboard_log=str(run_dir / "tb") if cfg.train.tensorboard else None,
        **ppo,
    )
    print(
        f"training {name} at {size} px for {total} steps ({cfg.policy.preset} actor)",
        file=sys.stderr,
    )

    # LOOP
    callbacks = [ProgressCallback(total, every=max(total // 20, 1))]
    if cert_every:
        callbacks.append(
            CertCallback(
                name,
                size,
                cert_box,
                horizon=cert_horizon,
                every=cert_every,
                config=ReachConfig(n_samples=cert_samples, progress=False),
                properties=cert_props,
                nuisance=nuisance,
                verbose=1,
            )
        )
    model.learn(total_timesteps=total, callback=callbacks)

    # LOGGING
    env = with_options(gym.make(f"certgym/{GYM_ID[name]}", image_size=size, nuisance=nuisance))
    returns = []
    for k in range(int(cfg.train.eval_episodes)):
        obs, _ = env.reset(seed=int(cfg.seed) + 1000 + k)
        done, ret = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = env.step(action)
            ret += float(r)
            done = term or trunc
        returns.append(ret)
    report = {
        "env": name,
        "image_size": size,
        "timesteps": total,
        "preset": cfg.policy.preset,
        "activation": kwargs["activation_fn"].__name__,
        "pixel_scale": float(kwargs["features_extractor_kwargs"]["scale"][0]),
        "eval_return_mean": float(np.mean(returns)) if returns else None,
        "eval_return_std": float(np.std(returns)) if returns else None,
        "eval_episodes": len(returns),
        "reset_options": reset_options,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if len(callbacks) > 1:
        report["cert"] = callbacks[1].results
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
            f"{name} {size}px: mean return {report['eval_return_mean']:.1f} +- "
            f"{report['eval_return_std']:.1f} over {len(returns)} episodes"
        )
    return report
