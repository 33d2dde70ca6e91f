"""The benchmark app's jobs: `run_job` (one job per env, image size, policy and verifier
setting, recorded in its `job.json`), `check_bench` (the torch-free checks of the `bench`
section), and the constants the tables share (`PAPER_OBS_SECONDS`, the paper's Table)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from certgym.apps import (
    AppError,
    check_verify,
    env_parts,
    env_spec,
    reach_config,
    verify,
    write_job_record,
)
from certgym.apps.config import _box_from, _int

KINDS = ("observation", "reach")
# The paper's Table (i9 CPU + RTX 4090): seconds per observation bound, by env and image size.
PAPER_OBS_SECONDS = {
    "pendulum": {10: 0.12, 25: 0.36, 50: 1.13, 100: 4.32},
    "cartpole": {10: 2.48, 25: 4.83, 50: 5.96, 100: 17.28},
    "acrobot": {10: 2.34, 25: 4.92, 50: 6.03, 100: 26.20},
}
# the pair of state variables each env's reach panels show
PANEL_PAIR = {
    "cartpole": ("x", "theta"),
    "pendulum": ("theta", "theta_dot"),
    "acrobot": ("theta1", "theta2"),
}
ENV_LABEL = {"cartpole": "CartPole", "pendulum": "Pendulum", "acrobot": "Acrobot"}


def check_bench(cfg: DictConfig) -> dict:
    """The `bench` section, checked (torch-free)."""
    b = cfg.get("bench")
    if b is None:
        raise AppError("the benchmark app needs a bench section (conf/benchmark_app.yaml)")
    if b.kind not in KINDS:
        raise AppError(f"bench.kind must be one of {KINDS}, got {b.kind!r}")
    return {
        "kind": b.kind,
        "experiment": b.get("experiment") or "adhoc",
        "repeat": _int(b.get("repeat", 3), "bench.repeat"),
        "width_samples": _int(b.get("width_samples", 500), "bench.width_samples"),
        "figure": bool(b.get("figure", True)),
        "untrained_fallback": bool(b.get("untrained_fallback", True)),
    }


def _setting(cfg) -> str:
    """The verifier setting's name: the `verify` config group option the job ran with."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        choice = HydraConfig.get().runtime.choices.get("verify")
        if choice:
            return str(choice)
    return str(cfg.verify.get("mode"))


# ---------------------------------------------------------------------------------- the jobs


def run_job(cfg: DictConfig, run_dir: Path) -> dict:
    """One benchmark job; writes `run_dir/job.json` (its record) and returns the record."""
    started = time.time()
    bench = check_bench(cfg)
    if bench["kind"] == "observation":
        rec = _observation_job(cfg, run_dir, bench)
    else:
        rec = _reach_job(cfg, run_dir, bench)
    import torch

    record = {
        "app": "benchmark",
        "status": "ok",
        "experiment": bench["experiment"],
        "kind": bench["kind"],
        **rec,
        "threads": torch.get_num_threads(),
        "started": started,
        "finished": time.time(),
    }
    write_job_record(run_dir, record)
    return record


def _observation_job(cfg, run_dir: Path, bench: dict) -> dict:
    from certgym.apps.config import _threads

    spec = env_spec(cfg)
    rcfg = reach_config(cfg.verify, "verify")
    if spec.state_names is not None:
        box = _box_from(cfg.env.initial_box, spec.state_names)
    _threads(cfg)
    import torch

    from certgym.bounds import Box
    from certgym.perception import observation_bounds
    from certgym.scene import render
    from certgym.utils import timed

    scene = env_parts(spec).scene
    if spec.state_names is None:
        box = _box_from(cfg.env.initial_box, scene.state_names)
    lo, hi = list(box[:, 0]), list(box[:, 1])
    for n in scene.nuisance_names:
        lo.append(scene.nuisance[n][0])
        hi.append(scene.nuisance[n][1])
    zbox = Box(lo, hi)
    mode, cells = rcfg.observation_mode, rcfg.cells

    def bound():
        return observation_bounds(scene, zbox, mode=mode, cells=cells)

    seconds = timed(bound, repeat=bench["repeat"])
    b = bound()
    z = zbox.sample(bench["width_samples"], generator=torch.Generator().manual_seed(0))
    widths = []
    for k in range(0, z.shape[1], 250):
        blo, bhi = b.evaluate(z[:, k : k + 250])
        widths.append(float((bhi - blo).mean()))
    ns = len(scene.state_names)
    img = render(scene, z[0, :, :ns], z[0, :, ns:] if scene.nuisance_names else None).image
    sampled = float((img.amax(0) - img.amin(0)).mean())
    if bench["figure"]:
        from certgym.plotting import observation_bounds_figure, save_figure

        label = ENV_LABEL.get(spec.name, spec.name)
        fig = observation_bounds_figure(
            b,
            zbox.centre[0],
            title=f"{label} at {scene.size} px: bounds at the box centre (mode {mode})",
        )
        save_figure(fig, run_dir / "observation_bounds.png")
    paper = PAPER_OBS_SECONDS.get(spec.name, {}).get(spec.image_size)
    return {
        "env": spec.name,
        "px": spec.image_size,
        "observation_mode": mode,
        "cells": cells,
        "seconds": seconds,
        "mean_width": float(np.mean(widths)),
        "sampled_range": sampled,
        "paper_seconds": paper,
        "speedup": (paper / seconds) if paper else None,
    }


def _stand_in(cfg, parts, path: Path) -> None:
    """An untrained PPO with the paper's six-layer actor (the env's activation): the stand-in
    where no policy is shipped (reported as `untrained`)."""
    from stable_baselines3 import PPO

    from certgym.policy.sb3 import policy_kwargs, ship_model

    kwargs = policy_kwargs("paper6", cfg.env.get("activation"), center=parts.env)
    ship_model(PPO("MlpPolicy", parts.env, seed=0, device="cpu", policy_kwargs=kwargs), path)


def _reach_job(cfg, run_dir: Path, bench: dict) -> dict:
    from certgym.apps.config import _threads

    job = check_verify(cfg, need_policy=not bench["untrained_fallback"])
    _threads(cfg)
    policy = "given"
    if job.policy is None:
        run_dir.mkdir(parents=True, exist_ok=True)
        path = run_dir / "untrained_policy.zip"
        _stand_in(cfg, env_parts(job.spec), path)
        job = job._replace(policy=path)
        policy = "untrained"
    elif job.policy.parent.name == "policies" and job.policy.parent.parent.name == "results":
        policy = "shipped"
    res = verify(cfg, run_dir, job=job)
    T = max(res.horizon_done, 1)
    t = res.timings_s
    b = np.asarray(res.boxes)
    angles = job.spec.angles or ()
    return {
        "env": job.spec.name,
        "px": job.spec.image_size,
        "setting": _setting(cfg),
        "mode": res.mode,
        "max_cells": job.reach.max_cells,
        "split_depth": job.reach.split_depth,
        "observation_mode": job.reach.observation_mode,
        "policy": policy,
        "T": res.horizon_done,
        "horizon": job.horizon,
        "stopped": res.stopped or None,  # why the run ended before its horizon (a time budget)
        "escapes": res.escapes,
        "n_samples": res.n_samples,
        "observation_s": t.get("observation", 0.0) / T,
        "policy_s": t.get("policy", 0.0) / T,
        "dynamics_s": t.get("dynamics", 0.0) / T,
        "step_s": t.get("total", 0.0) / T,
        "sampling_s": t.get("sampling", 0.0),
        "final_cells": (res.cells_per_step or [None])[-1],
        "slack_upper_T": res.slackness_upper[-1],
        "slack_lower_T": res.slackness_lower[-1],
        "properties": {p["variable"]: _verdict(p) for p in res.properties},
        "state_names": list(res.state_names),
        "angles": list(angles),
        "final_box": b[-1].tolist(),
        "slackness_upper": list(res.slackness_upper),
        "slackness_lower": list(res.slackness_lower),
        "cells_per_step": list(res.cells_per_step),
    }


def _verdict(p: dict) -> str:
    """A property record in a word: its status, where the box left it (`@k`) or, for a run
    a time budget stopped, the step it held to."""
    s = p["status"]
    if s == "unknown" and "lost_at" in p:
        return f"{s}@{p['lost_at']}"
    if "verified_until" in p:
        return f"{s} (in to step {p['verified_until']})"
    return s


def _steps(r) -> str:
    """The T column: the steps done, and the horizon when a time budget stopped the run."""
    if r.get("stopped"):
        return f"{r['T']} of {r.get('horizon', '?')} (stopped)"
    return str(r["T"])
