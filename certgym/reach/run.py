"""The entry point `reach`: check the inputs, run the loop, check the result on samples."""

from __future__ import annotations

import math
import time
from dataclasses import asdict

import numpy as np
import torch
from torch import nn

from certgym.bounds import DTYPE, Box
from certgym.reach import check
from certgym.reach.cells import Cells, partition_box
from certgym.reach.config import ReachConfig
from certgym.reach.loop import envelope, refine, run
from certgym.reach.result import ReachResult
from certgym.reach.step import Deployed, Stepper
from certgym.utils import kept_heap


def _pair(v, what: str) -> tuple[float, float]:
    try:
        lo, hi = (float(t) for t in v)
    except (TypeError, ValueError):
        raise ValueError(f"reach: {what} must be (lo, hi) of two numbers, got {v!r}") from None
    if math.isnan(lo) or math.isnan(hi) or lo > hi:
        raise ValueError(f"reach: {what} must be (lo, hi) with lo <= hi, not NaN; got {v!r}")
    return lo, hi


def _check_properties(properties, names) -> dict:
    props = {}
    for name, v in (properties or {}).items():
        if name not in names:
            raise ValueError(
                f"reach: property on unknown state variable {name!r}; variables are {names}"
            )
        props[name] = _pair(v, f"property {name!r}")
    return props


def _check_box(initial_box, names) -> np.ndarray:
    if isinstance(initial_box, dict):
        missing = [n for n in names if n not in initial_box]
        unknown = [n for n in initial_box if n not in names]
        if missing or unknown:
            raise ValueError(
                f"reach: initial box needs {names}; missing {missing}, unknown {unknown}"
            )
        initial_box = [initial_box[n] for n in names]
    try:
        ib = np.asarray(initial_box, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"reach: initial box must be numbers, got {initial_box!r}") from None
    if ib.shape != (len(names), 2):
        raise ValueError(
            f"reach: initial box must be ({len(names)}, 2) for {names}, got {ib.shape}"
        )
    Box(ib[:, 0], ib[:, 1], names=names)  # validates: finite, lo <= hi
    return ib


def reach(
    policy,
    scene,
    horizon: int,
    initial_box,
    nuisance: dict | None = None,
    config: ReachConfig | None = None,
    properties: dict | None = None,
    action: str | None = None,
    system=None,
    env=None,
    policy_path: str | None = None,
) -> ReachResult:
    """Reachable sets of the closed loop `x' = f(x, pi(o(x)))` for 1..T steps, as unions of
    cells, checked on sampled trajectories of the real closed loop.

    Args:
        policy: an SB3 PPO/A2C model (verified through `extract_actor`; the soundness check
            calls its `predict(deterministic=True)`), or a torch module with `action` given.
        scene: the scene the policy sees (a built-in one, or your own with `system` and `env`).
        horizon: T >= 1.
        initial_box: (n_x, 2) [lo, hi] per state variable (or a dict name -> [lo, hi]).
        nuisance: a perception nuisance box {name: (lo, hi)} replacing the scene's.
        config: `ReachConfig`.
        properties: {state name: (lo, hi)} safety properties, reported as verified, violated
            (with a sampled counterexample) or unknown (with the step the boxes left them).
        system: the `certgym.dynamics.System` (built from the scene's name for the built-in
            environments).
        env: the `EntityLayerObservation` whose renderer and inner environment the sampled
            check uses (built for the built-in environments); nothing needs a Gymnasium id.
        policy_path: recorded in the result.
    """
    # CHECKS: everything the user gave, before any bound is computed
    cfg = config or ReachConfig()
    if not isinstance(cfg, ReachConfig):
        raise TypeError(f"reach: config must be a ReachConfig, got {type(cfg).__name__}")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"reach: horizon must be an integer >= 1, got {horizon!r}")
    if nuisance is not None:
        scene = scene.with_nuisance(nuisance)
    names = scene.state_names
    ib = _check_box(initial_box, names)
    props = _check_properties(properties, names)
    if system is None:
        from certgym.dynamics import get_system

        try:
            system = get_system(scene.name)
        except (KeyError, ValueError):
            raise ValueError(
                f"reach: scene {scene.name!r} is not a built-in environment; pass "
                "system=certgym.dynamics.System(...) and env=EntityLayerObservation(...)"
            ) from None
    if tuple(system.state_names) != tuple(names):
        raise ValueError(
            f"reach: the system's state {system.state_names} differs from the scene's {names}"
        )
    if env is None:
        from certgym.envs import make_env

        env = make_env(system.name, image_size=scene.size, nuisance=scene.nuisance or None)
    elif getattr(env, "scene", None) is None or not hasattr(env, "observe"):
        raise TypeError(
            "reach: env must be the certgym EntityLayerObservation the policy observes, got "
            f"{type(env).__name__}"
        )
    if env.scene.size != scene.size:
        raise ValueError(
            f"reach: the env renders {env.scene.size} px but the scene is {scene.size} px"
        )
    pol = Deployed(policy, action)
    if pol.kind != system.action:
        raise ValueError(
            f"reach: the policy has {pol.kind} actions but {system.name} has {system.action} ones"
        )
    expected = int(np.prod(env.observation_space.shape))
    first = next(m for m in pol.module.modules() if isinstance(m, (nn.Linear, nn.Conv2d)))
    got = first.in_features if isinstance(first, nn.Linear) else None
    if got is not None and got != expected:
        raise ValueError(
            f"reach: the policy takes observations of {got} features but {system.name} at "
            f"{scene.size} px gives {expected} (3 x {scene.size}^2 pixels + velocities "
            f"{tuple(getattr(env, 'velocities', ()))}); was it trained at another image size?"
        )
    _check_actions(pol, system, env)
    _check_chain(env)
    # the sampled trajectories may be drawn from a wrapper whose scene has another nuisance box
    if env.scene.nuisance != scene.nuisance:
        env = _rewrapped(env, scene)

    # SET-UP and RUN, with freed memory kept in the process (see `kept_heap`)
    with kept_heap():
        return _set_up_and_run(pol, scene, system, env, cfg, ib, props, horizon, policy_path)


def _check_actions(pol, system, env) -> None:
    """The actor's outputs must be what the dynamics take: one logit per `System.inputs`
    entry (discrete), or one action component (box: `System.step` gets component 0 alone, so
    a second one would be dropped from the model while the real env uses it)."""
    with torch.no_grad():
        zero = torch.zeros((1, *env.observation_space.shape), dtype=torch.float32)
        n = int(pol.module(zero).reshape(1, -1).shape[1])
    if pol.kind == "discrete" and n != len(system.inputs):
        raise ValueError(
            f"reach: the policy has {n} discrete actions but {system.name}'s System has "
            f"{len(system.inputs)} inputs {tuple(system.inputs)}; give one input per action"
        )
    if pol.kind == "box" and n != 1:
        raise ValueError(
            f"reach: the policy's Box action has {n} components; the dynamics bounds take one "
            f"(System.step gets a single action input)"
        )


def _check_chain(env) -> None:
    """The sampled check steps the innermost env (`env.unwrapped`, set to each state through
    the System), which is what the System models; a wrapper between it and the observation
    wrapper that changes the action or the step would be in the real loop and in neither of
    them. So only wrappers known to pass the action and the state through unchanged may sit
    there (Gymnasium's bookkeeping ones and SB3's Monitor), and wrappers that leave `step`
    alone."""
    import gymnasium as gym
    from gymnasium.wrappers import (
        OrderEnforcing,
        PassiveEnvChecker,
        RecordEpisodeStatistics,
        TimeLimit,
    )
    from stable_baselines3.common.monitor import Monitor

    through = (TimeLimit, OrderEnforcing, PassiveEnvChecker, RecordEpisodeStatistics, Monitor)
    inner = getattr(env, "env", None)
    while isinstance(inner, gym.Wrapper):
        kind = type(inner)
        changes = isinstance(inner, gym.ActionWrapper) or kind.step is not gym.Wrapper.step
        if changes and not isinstance(inner, through):
            raise ValueError(
                f"reach: the env has the wrapper {kind.__name__} beneath its observation "
                "wrapper, which may change the action or the step; the System models "
                "env.unwrapped's step, so the verified loop would not be the deployed one: make "
                "the change part of the env itself (and of its System), or drop the wrapper "
                "(SB3 already clips a Box action to the action space)"
            )
        inner = inner.env


def _set_up_and_run(pol, scene, system, env, cfg, ib, props, horizon, policy_path):
    """`reach` once its inputs are checked: the cells' set-up, the sampled trajectories, the
    loop and its check."""
    names = scene.state_names
    stepper = Stepper(pol, scene, system, env, cfg)
    wrapped = system.wrapped_index
    lo0 = torch.as_tensor(ib[:, 0], dtype=DTYPE)
    hi0 = torch.as_tensor(ib[:, 1], dtype=DTYPE)
    W_lo, W_hi = stepper.w_lo[None], stepper.w_hi[None]

    def initial(clo, chi):
        k = clo.shape[0]
        return Cells.boxes(
            torch.as_tensor(clo, dtype=DTYPE),
            torch.as_tensor(chi, dtype=DTYPE),
            W_lo.expand(k, -1),
            W_hi.expand(k, -1),
            torch.arange(k),
        )

    single = (
        cfg.partitions == 1
        and cfg.split_depth == 0
        and cfg.max_cells == 1
        and cfg.mode != "symbolic"
    )
    rng = np.random.default_rng(cfg.seed)
    x0 = check.initial_samples(ib[:, 0], ib[:, 1], cfg.n_samples, rng)
    # the real closed loop's trajectories: the soundness check's, and (cut_order="samples")
    # the guide to which undecided cells are cut first; not part of the verification's time
    t_s = time.perf_counter()
    samples = check.simulate(pol, system, env, x0, horizon, rng, show=cfg.progress)
    t_samples = time.perf_counter() - t_s
    guide = np.stack([samples.min(1), samples.max(1)], -1) if cfg.cut_order == "samples" else None
    t_start = time.perf_counter()
    deadline = None if cfg.budget_s is None else t_start + cfg.budget_s

    # RUN (the workers, if any, are closed whatever happens)
    try:
        return _loop_and_check(**locals())
    finally:
        stepper.close()


def _loop_and_check(
    *,
    stepper,
    cfg,
    scene,
    system,
    env,
    pol,
    horizon,
    ib,
    props,
    x0,
    samples,
    t_samples,
    guide,
    initial,
    single,
    deadline,
    t_start,
    policy_path,
    lo0,
    hi0,
    names,
    wrapped,
    **_,
):
    """The reach loop from `reach`'s checked inputs, then the check of its cells on the sampled
    trajectories; the result."""
    env_boxes = None
    if not single:
        env_boxes = envelope(stepper, initial(ib[None, :, 0], ib[None, :, 1]), horizon, deadline)
    t_env = time.perf_counter() - t_start
    stopped = ""
    if cfg.partition == "refine" and cfg.partitions > 1:
        traces, leaves, stopped = refine(
            stepper, lo0, hi0, horizon, cfg.partitions, props, names, env_boxes, deadline, guide
        )
        steps = min(tr.steps for tr in traces)
        cell_list = [
            Cells.cat(
                [
                    Cells(**{**vars(tr.cells[t]), "leaf": torch.full_like(tr.cells[t].leaf, i)})
                    for i, tr in enumerate(traces)
                ]
            )
            for t in range(steps + 1)
        ]
        splits = [sum(tr.splits[t] for tr in traces) for t in range(steps)]
        step_s = [sum(tr.seconds[t] for tr in traces) for t in range(steps)]
        merges = [sum(tr.merges[t] for tr in traces) for t in range(steps)]
        possible = [
            float(np.mean([tr.possible[t] for tr in traces]))
            for t in range(steps)
            if all(len(tr.possible) > t for tr in traces)
        ]
        cells_initial = np.stack([np.stack([a, b], -1) for a, b in leaves])
    else:
        clo, chi = partition_box(ib[:, 0], ib[:, 1], cfg.partitions)
        tr = run(
            stepper,
            initial(clo, chi),
            horizon,
            mode=cfg.mode,
            max_cells=cfg.max_cells,
            split_depth=cfg.split_depth,
            envelope=env_boxes,
            guide=guide,
            deadline=deadline,
        )
        steps, cell_list = tr.steps, tr.cells
        splits, merges, possible, step_s = tr.splits, tr.merges, tr.possible, tr.seconds
        cells_initial = np.stack([clo, chi], -1)
    if steps < horizon:
        stopped = f"the time budget ({cfg.budget_s} s) after {steps} of {horizon} steps"
    cell_boxes = [torch.stack([c.lo, c.hi], -1).numpy() for c in cell_list]
    from certgym.reach.loop import Trace

    boxes = Trace(cell_list).union(wrapped)
    if env_boxes is not None:  # the union never exceeds the single box (cells are inside it)
        boxes = _meet(boxes, env_boxes[: steps + 1], wrapped)
    total = time.perf_counter() - t_start
    timings = {
        "observation": stepper.t_obs,
        "policy": stepper.t_pol,
        "dynamics": stepper.t_dyn,
        "envelope": t_env,
        "total": total,
        "per_step": total / max(steps, 1),
        "first_step": step_s[0] if step_s else 0.0,  # the step from the initial cells
        "steps": step_s,
    }

    # CHECK on the real closed loop (simulated before the loop; the first steps of the
    # nuisance draws are the same for any horizon)
    samples = samples[: steps + 1]
    timings["sampling"] = t_samples
    esc = int(check.escapes(cell_boxes, samples, wrapped).sum())
    slack_u, slack_l, ratio = check.slackness(boxes, samples, wrapped)
    return ReachResult(
        env=system.gym_id or system.name,
        image_size=scene.size,
        horizon=horizon,
        horizon_done=steps,
        state_names=names,
        wrapped=tuple(system.wrapped),
        initial_box=ib,
        boxes=boxes,
        cell_boxes=cell_boxes,
        cells_initial=cells_initial,
        timings_s=timings,
        mode=cfg.mode,
        partitions=int(cells_initial.shape[0]),
        nuisance={k: list(v) for k, v in scene.nuisance.items()} or None,
        samples=samples,
        escapes=esc,
        n_samples=int(x0.shape[0]),
        slackness_upper=slack_u,
        slackness_lower=slack_l,
        width_ratio=ratio,
        properties=check.properties(props, names, boxes, samples, x0, horizon, wrapped, esc),
        cells_per_step=[c.batch for c in cell_list],
        splits=splits,
        merges=merges,
        possible_actions=possible,
        stopped=stopped,
        policy=policy_path,
        config=asdict(cfg),
    )


def _meet(boxes: np.ndarray, env: np.ndarray, wrapped) -> np.ndarray:
    out = boxes.copy()
    lo, hi = np.maximum(boxes[..., 0], env[..., 0]), np.minimum(boxes[..., 1], env[..., 1])
    ok = lo <= hi
    out[..., 0] = np.where(ok, lo, boxes[..., 0])
    out[..., 1] = np.where(ok, hi, boxes[..., 1])
    for k in wrapped:  # arcs: keep the union's own arc (it lies inside the envelope's)
        out[:, k] = boxes[:, k]
    return out


def _rewrapped(env, scene):
    """The same wrapper over the same inner env, with the scene's nuisance box."""
    from certgym.wrappers import EntityLayerObservation

    return EntityLayerObservation(
        env.env, scene, velocities=env.velocities, flatten=env.flatten, state_fn=env.state_fn
    )
