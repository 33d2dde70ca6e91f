"""One verification run, as the record `CertCallback` keeps and logs: `certify(job, policy,
timesteps)` runs `certgym.reach.reach` on the `Job` (scene, System, env, horizon, box, config,
properties) and never raises unless told to; it runs in the training process (blocking) or in
the background worker, which then sends the record back (it pickles: numbers, lists, the
`ReachResult`, the figure as an image array).
"""

from __future__ import annotations

import dataclasses
import time
import traceback
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from certgym.reach import ReachConfig, reach

# the timers of `ReachResult.timings_s` logged as cert/seconds/<stage>
STAGES = ("observation", "policy", "dynamics", "sampling")


@dataclass
class Job:
    """What a verification run needs besides the policy. A forked worker inherits it as it is
    (pose maps and step functions are often lambdas); under spawn it is pickled, and a built-in
    environment (`builtin`: name, size, nuisance) is rebuilt in the worker."""

    scene: Any
    system: Any
    env: Any
    horizon: int
    initial_box: dict
    config: ReachConfig
    properties: dict | None
    action: str
    figure: bool
    builtin: tuple | None = None

    def portable(self) -> Job:
        if self.builtin is None:
            return self
        return dataclasses.replace(self, scene=None, system=None, env=None)

    def built(self) -> Job:
        if self.scene is not None:
            return self
        return dataclasses.replace(self, **builtin_parts(*self.builtin))


def builtin_parts(name: str, size: int, nuisance) -> dict:
    from certgym.dynamics import get_system
    from certgym.envs import make_env

    env = make_env(name, image_size=size, nuisance=nuisance)
    return {"scene": env.scene, "system": get_system(name), "env": env}


def one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    line = f"{type(err).__name__}: {text[0]}" if text else type(err).__name__
    return line if len(line) <= 300 else line[:297] + "..."


def failure(timesteps: int, err: BaseException, seconds: float) -> dict:
    return {
        "timesteps": timesteps,
        "failed": True,
        "error": one_line(err),
        "traceback": "".join(traceback.format_exception(type(err), err, err.__traceback__)),
        "seconds": seconds,
    }


def certify(job: Job, policy, timesteps: int, raise_errors: bool = False) -> dict:
    """One verification run of `policy` (the model, or the actor snapshot taken at
    `timesteps`), as the record `CertCallback` keeps and logs. A failure is a record too,
    unless `raise_errors`. Runs in the training process or in the worker."""
    t0 = time.perf_counter()
    try:
        r = reach(
            policy,
            job.scene,
            job.horizon,
            job.initial_box,
            config=job.config,
            properties=job.properties,
            action=job.action,
            system=job.system,
            env=job.env,
        )
    except Exception as err:
        if raise_errors:
            raise
        return failure(timesteps, err, time.perf_counter() - t0)
    names = r.state_names
    rec = {
        "timesteps": timesteps,
        "failed": False,
        "error": None,
        "escapes": r.escapes,
        "seconds": time.perf_counter() - t0,
        "seconds_by_stage": {s: float(r.timings_s[s]) for s in STAGES if s in r.timings_s},
        "horizon": r.horizon,
        "horizon_done": r.horizon_done,
        "stopped": r.stopped,
        "cells": r.cells_per_step[-1] if r.cells_per_step else None,
        "slackness_upper": r.slackness_upper[-1],
        "slackness_lower": r.slackness_lower[-1],
        "slackness_upper_per_step": list(r.slackness_upper),
        "slackness_lower_per_step": list(r.slackness_lower),
        "width": {n: float(r.boxes[-1, k, 1] - r.boxes[-1, k, 0]) for k, n in enumerate(names)},
        "width_ratio": dict(zip(names, r.width_ratio[-1], strict=True)),
        "final_box": r.boxes[-1].tolist(),
        "properties": r.properties,
        "undecided": float(np.mean(r.possible_actions)) if r.possible_actions else None,
        "result": r,
    }
    if job.figure:
        try:
            rec["images"] = {"cert/reach": reach_image(r, timesteps)}
        except Exception as err:  # noqa: BLE001 (the bounds stand without their picture)
            rec["figure_error"] = one_line(err)
    return rec


def reach_image(r, timesteps: int) -> np.ndarray:
    """The reachable-set figure as an (H, W, 3) uint8 image (drawn where the run ran)."""
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from certgym.plotting import reach_figure

    title = f"{r.env} at {timesteps} steps"
    if r.horizon_done < r.horizon:  # the figure draws `horizon` steps: the completed ones
        title += f" (time budget: {r.horizon_done} of {r.horizon} steps)"
        r = dataclasses.replace(r, horizon=r.horizon_done)
    fig = reach_figure(r, title=title)
    try:
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)


def snapshot(model) -> torch.nn.Module:
    """The deployed actor (`extract_actor`: copies of the weights), on the CPU."""
    from certgym.policy import extract_actor

    return extract_actor(model).cpu().eval()
