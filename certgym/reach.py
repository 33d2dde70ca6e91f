"""Closed-loop reachability: the paper's Algorithm verify iterated over T steps (DESIGN §3.6).

Holds `ReachConfig`, `reach` (boxes that provably contain every state reachable after 1..T
steps from an initial box, under a nuisance box), `ReachResult` (per-step union boxes, per-cell
boxes, timings, slackness, the soundness check, properties; JSON-serialisable), `simulate`
(the real closed loop: the wrapper's renderer, the actual policy and Gymnasium's own `step`),
`slackness` (the paper's Eq. slack) and `partition_box`.

One step for a batch of cells Z (state box x nuisance box): observation bounds (linear in z)
-> CROWN through the actor (outputs linear in z) -> the dynamics on LinearBounds -> concretise
to the next box. Discrete actions: an action is impossible on a cell when CROWN proves some
other logit larger everywhere on it (logit differences are bounded directly); in `tight` mode
the dynamics are bounded once per possible action and the boxes joined, in `paper` mode the
possible inputs are joined into one interval first. Continuous actions: `tight` keeps the
action linear in z, `paper` concretises it to an interval first, as the paper does.

Partitioning (the paper's stated future work): the initial box is cut into cells, uniformly or
by repeatedly halving the cell whose final box is widest; all cells run as one batch, every
cell's box is intersected with its parent's (the whole box's, for uniform cuts) at every step,
so a partition is never looser than no partition, and each step's result is the union of its
cells' boxes.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from certgym.bounds import DTYPE, Box, LinearBounds
from certgym.dynamics import System, get_system
from certgym.perception import flat_observation, observation_bounds
from certgym.policy import CrownConfig, Network, action_kind, crown, extract_actor
from certgym.scene.scene import Scene
from certgym.utils import progress

REACH_MODES = ("tight", "paper")

__all__ = [
    "REACH_MODES",
    "ReachConfig",
    "ReachResult",
    "partition_box",
    "reach",
    "simulate",
    "slackness",
]


@dataclass
class ReachConfig:
    """Options of `reach`.

    mode: "tight" (actions stay linear in the state) or "paper" (actions concretised first).
    partitions: number of cells the initial box is cut into; partition: "uniform" or "refine".
    observation_mode, cells: passed to `observation_bounds`.
    alpha: alpha-CROWN for the policy outputs.
    n_samples: sampled initial states (all corners first) for slackness and soundness.
    float32_margin: the deployed actor runs in float32 while CROWN bounds the real-valued
        network; its outputs are widened by this much (times 1 + |bound|), and a discrete action
        is ruled out only when another logit is larger by more than it times 1 + the largest
        |logit|. An engineering margin for float32 evaluation, not a proof of it.
    """

    mode: str = "tight"
    partitions: int = 1
    partition: str = "uniform"
    observation_mode: str = "state"
    cells: int = 32
    alpha: bool = False
    n_samples: int = 2000
    seed: int = 0
    float32_margin: float = 1e-4
    progress: bool = True


@dataclass
class ReachResult:
    """Everything a reach run found; `to_json()` gives the reach.json record (DESIGN §5)."""

    env: str
    image_size: int
    horizon: int
    state_names: tuple[str, ...]
    initial_box: np.ndarray  # (n_x, 2)
    boxes: np.ndarray  # (T + 1, n_x, 2); step 0 is the initial box
    cell_boxes: np.ndarray  # (T + 1, K, n_x, 2)
    cells_initial: np.ndarray  # (K, n_x, 2)
    timings_s: dict
    mode: str
    partitions: int
    nuisance: dict | None
    samples: np.ndarray  # (T + 1, N, n_x) sampled closed-loop states (unwrapped)
    escapes: int
    n_samples: int
    slackness_upper: list
    slackness_lower: list
    width_ratio: list
    properties: list
    # mean number of possible discrete actions per cell, one entry per verified step computed
    # (with partitions: per step of each batch of cells)
    possible_actions: list = field(default_factory=list)
    policy: str | None = None
    config: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "env": self.env,
            "image_size": self.image_size,
            "horizon": self.horizon,
            "state_names": list(self.state_names),
            "initial_box": self.initial_box.tolist(),
            "boxes": self.boxes.tolist(),
            "cell_boxes": self.cell_boxes.tolist(),
            "cells_initial": self.cells_initial.tolist(),
            "timings_s": self.timings_s,
            "mode": self.mode,
            "partitions": self.partitions,
            "nuisance": self.nuisance,
            "policy": self.policy,
            "escapes": self.escapes,
            "n_samples": self.n_samples,
            "slackness_upper": self.slackness_upper,
            "slackness_lower": self.slackness_lower,
            "width_ratio": self.width_ratio,
            "properties": self.properties,
            "possible_actions": self.possible_actions,
            "config": self.config,
        }


# ------------------------------------------------------------------------------ policies


class _Policy:
    """The deployed policy two ways: the module CROWN bounds, and the function the real
    closed loop calls (SB3's predict, or the module itself in float32)."""

    def __init__(self, policy, action: str | None):
        if hasattr(policy, "predict") and hasattr(policy, "policy"):
            self.module = extract_actor(policy)
            self.kind = action_kind(policy)
            self._model = policy
        elif isinstance(policy, nn.Module):
            if action not in ("box", "discrete"):
                raise ValueError(
                    f"reach: a torch policy needs action='box' or action='discrete', got {action!r}"
                )
            self.module = policy.eval()
            self.kind = action
            self._model = None
        else:
            raise TypeError(
                f"reach: policy must be an SB3 model or a torch module, got {type(policy).__name__}"
            )

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self._model is not None:
            return self._model.predict(obs, deterministic=True)[0]
        with torch.no_grad():
            out = self.module(torch.as_tensor(obs, dtype=torch.float32))
        return out.argmax(-1).numpy() if self.kind == "discrete" else out.numpy()


# ------------------------------------------------------------------------------ the loop


def partition_box(lo: np.ndarray, hi: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Cut a box into at most k equal cells, refining the non-degenerate variables in turn.
    Returns (K, n) lower and upper corners."""
    n = lo.shape[0]
    counts = [1] * n
    live = [j for j in range(n) if hi[j] > lo[j]]
    while live:
        j = min(live, key=lambda i: (counts[i], i))
        prod = math.prod(counts)
        if prod // counts[j] * (counts[j] + 1) > k:
            break
        counts[j] += 1
    axes = [np.linspace(lo[j], hi[j], counts[j] + 1) for j in range(n)]
    grids = np.meshgrid(*[np.arange(c) for c in counts], indexing="ij")
    idx = np.stack([g.reshape(-1) for g in grids], 1)
    clo = np.stack([axes[j][idx[:, j]] for j in range(n)], 1)
    chi = np.stack([axes[j][idx[:, j] + 1] for j in range(n)], 1)
    return clo, chi


class _Stepper:
    """One verified closed-loop step for a batch of cells."""

    def __init__(self, pol: _Policy, scene: Scene, system: System, env, cfg: ReachConfig):
        self.pol, self.scene, self.system, self.cfg = pol, scene, system, cfg
        self.velocities = env.velocities
        self.net = Network(pol.module, tuple(env.observation_space.shape))
        self.n_x = len(scene.state_names)
        nuis = scene.nuisance
        self.nlo = torch.tensor([nuis[k][0] for k in scene.nuisance_names], dtype=DTYPE)
        self.nhi = torch.tensor([nuis[k][1] for k in scene.nuisance_names], dtype=DTYPE)
        self.crown_cfg = CrownConfig(alpha=cfg.alpha)
        if pol.kind == "discrete":
            n = len(system.inputs)
            # the logits themselves (for the margin's scale), then every difference e_i - e_j
            rows = [(i, j) for i in range(n) for j in range(n) if i != j]
            C = torch.zeros(n + len(rows), n, dtype=DTYPE)
            C[:n] = torch.eye(n, dtype=DTYPE)
            for r, (i, j) in enumerate(rows):
                C[n + r, i], C[n + r, j] = 1.0, -1.0
            self.C, self.pairs = C, rows
        self.t_obs = self.t_pol = self.t_dyn = 0.0
        self.t_first = None  # the three stages of the first call (the step from the root box)
        self.possible: list[float] = []

    def __call__(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B = lo.shape[0]
        Z = Box(
            torch.cat([lo, self.nlo.expand(B, -1)], 1),
            torch.cat([hi, self.nhi.expand(B, -1)], 1),
            names=self.scene.variables,
        )
        t0 = time.perf_counter()
        img = observation_bounds(
            self.scene, Z, mode=self.cfg.observation_mode, cells=self.cfg.cells, deployed=True
        )
        obs = flat_observation(img, self.velocities)
        t1 = time.perf_counter()
        m = self.cfg.float32_margin
        if self.pol.kind == "discrete":
            out = crown(self.net, obs, C=self.C, config=self.crown_cfg)
            n = len(self.system.inputs)
            scale = torch.maximum(out.lower()[:, :n].abs(), out.upper()[:, :n].abs()).amax(1)
            margin = m * (1.0 + scale)  # float32 errors grow with the logits' magnitude
            possible = torch.ones(B, n, dtype=torch.bool)
            for r, (_, j) in enumerate(self.pairs):
                possible[:, j] &= ~(out.lower()[:, n + r] > margin)
            possible[~possible.any(1)] = True  # (never happens for a sound bound; stay safe)
            self.possible.append(float(possible.sum(1).double().mean()))
        else:
            out = crown(self.net, obs, config=self.crown_cfg)
            pad_l = m * (1.0 + out.lower().abs())
            pad_u = m * (1.0 + out.upper().abs())
            u = LinearBounds(
                out.lA, out.lb - pad_l, out.uA, out.ub + pad_u, Z, out.lo - pad_l, out.hi + pad_u
            )
        t2 = time.perf_counter()
        nlo, nhi = self._dynamics(Z, possible if self.pol.kind == "discrete" else u)
        t3 = time.perf_counter()
        self.t_obs += t1 - t0
        self.t_pol += t2 - t1
        self.t_dyn += t3 - t2
        if self.t_first is None:
            self.t_first = t3 - t0
        return nlo, nhi

    def _dynamics(self, Z: Box, act) -> tuple[torch.Tensor, torch.Tensor]:
        """The next-state box of each cell from its possible actions (discrete: (B, n) mask)
        or its action bounds (box: LinearBounds (B, 1))."""
        B = Z.batch
        if self.pol.kind == "discrete":
            possible = act
            inputs = torch.tensor(self.system.inputs, dtype=DTYPE)
            if self.cfg.mode == "tight":
                # one batch of every possible (cell, action) pair; the union over the actions
                cell, action = possible.nonzero(as_tuple=True)
                Zp = Box(Z.lo[cell], Z.hi[cell], names=Z.names)
                nb = self.system.step(self._state(Zp), inputs[action])
                idx = cell[:, None].expand(-1, self.n_x)
                nlo = torch.full((B, self.n_x), math.inf, dtype=DTYPE)
                nhi = torch.full((B, self.n_x), -math.inf, dtype=DTYPE)
                nlo = nlo.scatter_reduce(0, idx, nb.lower(), "amin")
                nhi = nhi.scatter_reduce(0, idx, nb.upper(), "amax")
            else:
                u_lo = torch.where(possible, inputs, math.inf).amin(1)
                u_hi = torch.where(possible, inputs, -math.inf).amax(1)
                u = LinearBounds.from_interval(u_lo, u_hi, Z)
                nb = self.system.step(self._state(Z), u)
                nlo, nhi = nb.lower(), nb.upper()
        else:
            u0 = act[:, 0]
            if self.cfg.mode == "paper":
                u0 = LinearBounds.from_interval(u0.lower(), u0.upper(), Z)
            nb = self.system.step(self._state(Z), u0)
            nlo, nhi = nb.lower(), nb.upper()
        return nlo, nhi

    def _state(self, Z: Box) -> LinearBounds:
        """The state variables (the first n_x of the box) as exact linear bounds."""
        return LinearBounds.variables(Z)[:, : self.n_x]


def _run(stepper: _Stepper, lo, hi, horizon: int, parents=None, root_first=False, desc="reach"):
    """T steps for cells (B, n_x); returns (T + 1, B, n_x) lower and upper corners. Each step
    intersects with `parents` (T + 1, B, n_x, 2) when given, or with cell 0's box (the whole
    initial box) when `root_first`."""
    los, his = [lo], [hi]
    steps = range(1, horizon + 1)
    for t in progress(steps, desc=desc, enabled=stepper.cfg.progress):
        nlo, nhi = stepper(los[-1], his[-1])
        if parents is not None:
            nlo = torch.maximum(nlo, parents[t, :, :, 0])
            nhi = torch.minimum(nhi, parents[t, :, :, 1])
        if root_first and nlo.shape[0] > 1:
            nlo[1:] = torch.maximum(nlo[1:], nlo[:1])
            nhi[1:] = torch.minimum(nhi[1:], nhi[:1])
        los.append(nlo)
        his.append(nhi)
    return torch.stack(los), torch.stack(his)


# ------------------------------------------------------------------------------ simulation


def simulate(pol, system: System, wrapper, x0: np.ndarray, horizon: int, rng: np.random.Generator):
    """Roll states x0 (N, n_x) through the real closed loop: the wrapper's renderer (with fresh
    nuisance draws at every step), the policy, and Gymnasium's own `step`. Returns the
    unwrapped states (T + 1, N, n_x)."""
    import gymnasium as gym

    pol = pol if isinstance(pol, _Policy) else _Policy(pol, None)
    env = gym.make(system.gym_id).unwrapped
    env.reset(seed=0)
    scene = wrapper.scene
    N = x0.shape[0]
    xs = [x0.astype(np.float64)]
    for _ in range(horizon):
        x = xs[-1]
        nuis = None
        if scene.nuisance_names:
            lo = np.array([scene.nuisance[k][0] for k in scene.nuisance_names])
            hi = np.array([scene.nuisance[k][1] for k in scene.nuisance_names])
            nuis = lo + rng.random((N, lo.size)) * (hi - lo)
        actions = pol.act(wrapper.observe(x, nuis))
        nxt = np.empty_like(x)
        for i in range(N):
            env.state = x[i].copy()
            if hasattr(env, "steps_beyond_terminated"):
                env.steps_beyond_terminated = None
            env.step(actions[i] if system.action == "box" else int(actions[i]))
            nxt[i] = np.asarray(env.state, dtype=np.float64)
        if system.wrapped:
            # undo Gymnasium's wrapping: our own step from the unwrapped state agrees with it
            # to 1e-9 modulo 2 pi (tests/dynamics), so the nearest representative is exact
            if system.action == "discrete":
                u = torch.tensor([system.inputs[int(a)] for a in actions], dtype=DTYPE)
            else:
                u = torch.as_tensor(np.asarray(actions, dtype=np.float64).reshape(N, -1)[:, 0])
            pred = system.step(torch.as_tensor(x, dtype=DTYPE), u).numpy()
            for k in system.wrapped:
                nxt[:, k] += 2 * np.pi * np.round((pred[:, k] - nxt[:, k]) / (2 * np.pi))
        xs.append(nxt)
    return np.stack(xs)


def slackness(boxes: np.ndarray, samples: np.ndarray) -> tuple[list, list, list]:
    """The paper's Eq. slack per step, and the width ratio per step and variable.

    boxes (T + 1, n_x, 2), samples (T + 1, N, n_x). Upper slackness at step t is
    sum_k min_samples (hi[t, k] - x[t, k]); lower likewise with x - lo. The width ratio is the
    box's width over the samples' range (None where the samples do not spread).
    """
    upper, lower, ratio = [], [], []
    for t in range(boxes.shape[0]):
        upper.append(float(np.sum(np.min(boxes[t, :, 1][None] - samples[t], axis=0))))
        lower.append(float(np.sum(np.min(samples[t] - boxes[t, :, 0][None], axis=0))))
        spread = samples[t].max(0) - samples[t].min(0)
        width = boxes[t, :, 1] - boxes[t, :, 0]
        ratio.append([float(w / r) if r > 0 else None for w, r in zip(width, spread, strict=True)])
    return upper, lower, ratio


def _initial_samples(lo: np.ndarray, hi: np.ndarray, n: int, rng) -> np.ndarray:
    """The distinct corners of the box first, then uniform points; n in all (at least the
    corners)."""
    d = lo.shape[0]
    live = [j for j in range(d) if hi[j] > lo[j]]
    corners = []
    for bits in range(2 ** len(live)):
        c = lo.copy()
        for k, j in enumerate(live):
            if bits >> k & 1:
                c[j] = hi[j]
        corners.append(c)
    corners = np.array(corners)
    rest = max(n - len(corners), 0)
    return np.concatenate([corners, lo + rng.random((rest, d)) * (hi - lo)])[: max(n, len(corners))]


# ------------------------------------------------------------------------------ entry point


def reach(
    policy,
    scene: Scene,
    horizon: int,
    initial_box,
    nuisance: dict | None = None,
    config: ReachConfig | None = None,
    properties: dict | None = None,
    action: str | None = None,
    system: System | None = None,
    env=None,
    policy_path: str | None = None,
) -> ReachResult:
    """Reachable boxes of the closed loop `x' = f(x, pi(o(x)))` for 1..T steps.

    Args:
        policy: an SB3 PPO/A2C model (verified through `extract_actor`; the soundness check
            calls its `predict(deterministic=True)`), or a torch module with `action` given.
        scene: the scene the policy sees (a built-in one, or your own with `system` and `env`).
        horizon: T >= 1.
        initial_box: (n_x, 2) [lo, hi] per state variable (or a dict name -> [lo, hi]).
        nuisance: a perception nuisance box {name: (lo, hi)} replacing the scene's.
        config: `ReachConfig`.
        properties: {state name: (lo, hi)} safety properties, reported as verified, violated
            (with a sampled counterexample) or unknown.
        system, env: the dynamics and the `EntityLayerObservation` to simulate with (built
            from the scene's name for the built-in environments).
    """
    cfg = config or ReachConfig()
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"reach: horizon must be an integer >= 1, got {horizon!r}")
    if cfg.mode not in REACH_MODES:
        raise ValueError(f"reach: unknown mode {cfg.mode!r}; choose one of {REACH_MODES}")
    if cfg.partition not in ("uniform", "refine"):
        raise ValueError(
            f"reach: unknown partition {cfg.partition!r}; choose 'uniform' or 'refine'"
        )
    if not isinstance(cfg.partitions, int) or cfg.partitions < 1:
        raise ValueError(f"reach: partitions must be a positive integer, got {cfg.partitions!r}")
    if nuisance is not None:
        scene = scene.with_nuisance(nuisance)
    names = scene.state_names
    if isinstance(initial_box, dict):
        missing = [n for n in names if n not in initial_box]
        unknown = [n for n in initial_box if n not in names]
        if missing or unknown:
            raise ValueError(
                f"reach: initial box needs {names}; missing {missing}, unknown {unknown}"
            )
        initial_box = [initial_box[n] for n in names]
    ib = np.asarray(initial_box, dtype=np.float64)
    if ib.shape != (len(names), 2):
        raise ValueError(
            f"reach: initial box must be ({len(names)}, 2) for {names}, got {ib.shape}"
        )
    Box(ib[:, 0], ib[:, 1], names=names)  # validates: finite, lo <= hi
    system = system or get_system(scene.name)
    pol = _Policy(policy, action)
    if env is None:
        from certgym.envs import make_env

        env = make_env(system.name, image_size=scene.size, nuisance=scene.nuisance or None)
    if pol.kind != system.action:
        raise ValueError(
            f"reach: the policy has {pol.kind} actions but {system.gym_id} has {system.action} ones"
        )
    expected = int(np.prod(env.observation_space.shape))
    first = next(m for m in pol.module.modules() if isinstance(m, (nn.Linear, nn.Conv2d)))
    got = first.in_features if isinstance(first, nn.Linear) else None
    if got is not None and got != expected:
        raise ValueError(
            f"reach: the policy takes observations of {got} features but {system.gym_id} at "
            f"{scene.size} px gives {expected} (3 x {scene.size}^2 pixels + velocities "
            f"{env.velocities}); was it trained at another image size?"
        )
    stepper = _Stepper(pol, scene, system, env, cfg)
    lo0 = torch.as_tensor(ib[:, 0], dtype=DTYPE)[None]
    hi0 = torch.as_tensor(ib[:, 1], dtype=DTYPE)[None]
    t_start = time.perf_counter()
    if cfg.partitions == 1:
        los, his = _run(stepper, lo0, hi0, horizon)
        cells = np.stack([ib[:, 0], ib[:, 1]], -1)[None]
        cell_lo, cell_hi = los, his
    elif cfg.partition == "uniform":
        clo, chi = partition_box(ib[:, 0], ib[:, 1], cfg.partitions)
        lo = torch.cat([lo0, torch.as_tensor(clo, dtype=DTYPE)])
        hi = torch.cat([hi0, torch.as_tensor(chi, dtype=DTYPE)])
        los, his = _run(stepper, lo, hi, horizon, root_first=True)
        cell_lo, cell_hi = los[:, 1:], his[:, 1:]
        cells = np.stack([clo, chi], -1)
    else:
        cell_lo, cell_hi, cells = _refine(stepper, lo0, hi0, horizon, cfg.partitions)
    union_lo = cell_lo.amin(1)
    union_hi = cell_hi.amax(1)
    total = time.perf_counter() - t_start
    timings = {
        "observation": stepper.t_obs,
        "policy": stepper.t_pol,
        "dynamics": stepper.t_dyn,
        "total": total,
        "per_step": total / horizon,
        "first_step": stepper.t_first,
    }

    # the soundness check and slackness on the real closed loop
    rng = np.random.default_rng(cfg.seed)
    t_s = time.perf_counter()
    x0 = _initial_samples(ib[:, 0], ib[:, 1], cfg.n_samples, rng)
    samples = simulate(pol, system, env, x0, horizon, rng)
    timings["sampling"] = time.perf_counter() - t_s
    boxes = torch.stack([union_lo, union_hi], -1).numpy()  # (T + 1, n_x, 2)
    tol = 1e-9
    out = (samples < boxes[:, None, :, 0] - tol) | (samples > boxes[:, None, :, 1] + tol)
    escapes = int(out.any(axis=(0, 2)).sum())
    slack_u, slack_l, ratio = slackness(boxes, samples)
    props = _properties(properties or {}, names, boxes, samples, x0)
    return ReachResult(
        env=system.gym_id,
        image_size=scene.size,
        horizon=horizon,
        state_names=names,
        initial_box=ib,
        boxes=boxes,
        cell_boxes=torch.stack([cell_lo, cell_hi], -1).numpy(),
        cells_initial=cells,
        timings_s=timings,
        mode=cfg.mode,
        partitions=int(cells.shape[0]),
        nuisance={k: list(v) for k, v in scene.nuisance.items()} or None,
        samples=samples,
        escapes=escapes,
        n_samples=int(x0.shape[0]),
        slackness_upper=slack_u,
        slackness_lower=slack_l,
        width_ratio=ratio,
        properties=props,
        possible_actions=stepper.possible,
        policy=policy_path,
        config=asdict(cfg),
    )


def _refine(stepper: _Stepper, lo0, hi0, horizon: int, k: int):
    """Repeatedly halve the leaf cell whose final box is widest (relative to the whole box's
    final widths), along its widest initial variable (relative to the initial box)."""
    root_lo, root_hi = _run(stepper, lo0, hi0, horizon, desc="reach (whole box)")
    leaves = [(lo0[0], hi0[0], root_lo[:, 0], root_hi[:, 0])]
    w0 = (hi0[0] - lo0[0]).clamp(min=1e-300)
    wT = (root_hi[-1, 0] - root_lo[-1, 0]).clamp(min=1e-12)
    for _ in progress(range(k - 1), desc="refine", enabled=stepper.cfg.progress):
        score = [float(((h[-1] - l[-1]) / wT).sum()) for _, _, l, h in leaves]
        i = int(np.argmax(score))
        clo, chi, plo, phi = leaves.pop(i)
        rel = (chi - clo) / w0
        if float(rel.max()) <= 0:
            leaves.insert(i, (clo, chi, plo, phi))
            break
        j = int(rel.argmax())
        mid = 0.5 * (clo[j] + chi[j])
        a_hi, b_lo = chi.clone(), clo.clone()
        a_hi[j], b_lo[j] = mid, mid
        lo = torch.stack([clo, b_lo])
        hi = torch.stack([a_hi, chi])
        parents = torch.stack([plo, phi], -1)[:, None].expand(-1, 2, -1, -1)
        stepper.cfg.progress, keep = False, stepper.cfg.progress
        los, his = _run(stepper, lo, hi, horizon, parents=parents)
        stepper.cfg.progress = keep
        leaves += [(lo[0], hi[0], los[:, 0], his[:, 0]), (lo[1], hi[1], los[:, 1], his[:, 1])]
    cell_lo = torch.stack([l for _, _, l, _ in leaves], 1)
    cell_hi = torch.stack([h for _, _, _, h in leaves], 1)
    cells = np.stack([np.stack([c.numpy(), d.numpy()], -1) for c, d, _, _ in leaves])
    return cell_lo, cell_hi, cells


def _properties(props: dict, names, boxes: np.ndarray, samples: np.ndarray, x0: np.ndarray) -> list:
    out = []
    for name, (lo, hi) in props.items():
        if name not in names:
            raise ValueError(
                f"reach: property on unknown state variable {name!r}; variables are {names}"
            )
        k = names.index(name)
        inside = bool(((boxes[:, k, 0] >= lo) & (boxes[:, k, 1] <= hi)).all())  # steps 0..T
        bad = (samples[:, :, k] < lo) | (samples[:, :, k] > hi)
        rec = {"variable": name, "bounds": [float(lo), float(hi)]}
        if inside:
            rec["status"] = "verified"
        elif bad.any():
            t, i = map(int, np.argwhere(bad)[0])
            rec["status"] = "violated"
            rec["counterexample"] = {
                "initial_state": x0[i].tolist(),
                "step": t,
                "value": float(samples[t, i, k]),
            }
        else:
            rec["status"] = "unknown"
        out.append(rec)
    return out
