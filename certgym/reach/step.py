"""One verified closed-loop step for a batch of cells: the policy's decision, then the dynamics.

Holds `Decision` (what the policy bounds say on each cell: the possible
discrete actions, or the continuous action's linear bounds, and where a cell is best cut when
its action is undecided), `Bounder` (the bound computations on one batch of cells, small
enough to send to worker processes) and `Stepper` (`decide` and `successors` for any number of
cells, in batches, here or on workers), and `tie_margin`. The deployed policy itself,
`Deployed`, is in `certgym.reach.deployed`.

On a batch of cells, with z the step's variables (each cell's root variables, then the
nuisance):
1. the pixel bounds are gridded over each cell's concrete state box and are linear in the
   state x and the nuisance w;
2. CROWN bounds the actor's outputs from them (a bisected cell's halves from their parent's
   activation bounds on, `Decision.pre`), and substitutes the cell's linear bounds of x in
   z at the very end of every backward pass (so a symbolic cell's outputs are linear in its
   initial states, with the signs of the summed coefficients, which is tighter than composing
   pixel by pixel);
3. a discrete action is impossible on a cell when another logit is provably larger by more than
   `tie_margin` (logit differences are bounded directly); the dynamics then run once per (cell,
   possible action) pair, all pairs in one batch, each pair a successor cell of its own, from
   the part of the cell where the bounds' linear functions still allow that action (the `paper`
   mode joins the possible inputs into one interval instead). A continuous action stays linear
   in z (`paper`: concretised first);
4. the nuisance variables of the step are eliminated from the next state's linear bounds (the
   next step draws the nuisance anew).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from certgym.bounds import DTYPE, Box, LinearBounds, rounding
from certgym.perception import flat_observation, observation_bounds
from certgym.policy import CrownConfig, Network, crown
from certgym.reach.cells import Cells, halfspace_box, with_root
from certgym.reach.config import ReachConfig
from certgym.reach.deployed import Deployed

_EPS = 2.0**-52


@dataclass
class Decision:
    """The policy bounds on a batch of cells.

    out: the policy bounds as tensors (lA, lb, uA, ub, lo, hi) over the step's variables, each
        (B, c, ...): the logits and then their differences (discrete: the rows of `Stepper.C`),
        or the action widened by `float32_margin` (continuous; 0 by default). A half of a
        bisected cell inherits them: concretised over the half's smaller box they may
        already decide it.
    possible: (B, n_a) discrete actions that may be taken (None for continuous actions);
    undecided: (B,) more than one action possible, or the action's bound wider than the
        tolerance; score (B,): how much the undecided quantity's bound varies over the cell
        (the sum of the variables' cut scores, see `Bounder.judge`); dim (B,): the variable
        to bisect (root variables, then nuisance).
    near: (B,) discrete actions: how far the cell is from ruling out one more action, as a
        fraction of that logit difference's bound width (over the rows e_i - e_j whose j is
        still possible, the least (margin - lower) / (upper - lower)); 0 where decided, inf
        for continuous actions.
    fresh: (B,) whether CROWN ran on this very cell (else the bounds are its parent's).
    pre: bounds of the actor's activation inputs on each cell, (lo, hi) each (B, N)
        (`crown`'s `keep`: the cell's own where CROWN ran on it, else its parent's, which hold
        on it too); a bisected cell's halves inherit them, and their CROWN passes start from
        them (`crown`'s `prior`). None for a whole Decision made without them.
    """

    out: tuple
    possible: Tensor | None
    undecided: Tensor
    score: Tensor
    dim: Tensor
    near: Tensor
    fresh: Tensor
    pre: tuple | None = None

    def __getitem__(self, key) -> Decision:
        def take(v):
            if v is None:
                return None
            if isinstance(v, tuple):
                return tuple(t[key] for t in v)
            return v[key]

        return Decision(**{f.name: take(getattr(self, f.name)) for f in fields(self)})

    @staticmethod
    def cat(items: list[Decision]) -> Decision:
        def join(vs):
            if vs[0] is None:
                return None
            if isinstance(vs[0], tuple):
                return tuple(torch.cat([v[k] for v in vs]) for k in range(len(vs[0])))
            return torch.cat(vs)

        return Decision(
            **{f.name: join([getattr(d, f.name) for d in items]) for f in fields(Decision)}
        )

    def twice(self) -> Decision:
        """Each row twice, in the order `bisect` gives halves (all first halves, then all
        second halves)."""
        return Decision.cat([self, self])


def tie_margin(scale: Tensor, n: int) -> Tensor:
    """How much larger than logit j (float32 logits of magnitudes at most `scale`, n of them)
    logit i must be for SB3's `predict` never to pick j: it takes the argmax of torch's float32
    `Categorical(logits=l).probs`, that is softmax(l - logsumexp(l)), and a tie goes to the
    first index. Each subtraction rounds relative to magnitudes under 2 (2 scale + ln n + 1),
    and exp (within 4 ulps) and the division (one rounding, monotone) move the ratio of two
    probabilities by under 12 u32: a gap of u32 (12 scale + 6 ln n + 20) keeps p_i > p_j
    after rounding, and this is at least twice that. (A Discrete action's torch module takes the
    argmax of the logits themselves: any gap > 0 is enough.)"""
    return 32 * 2.0**-24 * (4.0 + scale + math.log(n))


def hull_widths(box: Box) -> Tensor:
    """(d,) the widths of the hull of a batch of boxes: what the cut scores are relative to."""
    return box.hi.amax(0) - box.lo.amin(0)


def _drop_nuisance(A: Tensor, b: Tensor, n: int, w_lo: Tensor, w_hi: Tensor, lower: bool):
    """Eliminate the nuisance columns (after the first n) of a linear bound A z + b: its worst
    value over the nuisance box goes into the offset, rounded outward."""
    Aw = A[..., n:]
    if Aw.shape[-1] == 0:
        return A, b
    lo, hi = w_lo[:, None], w_hi[:, None]
    ext = torch.minimum(Aw * lo, Aw * hi) if lower else torch.maximum(Aw * lo, Aw * hi)
    s = ext.sum(-1)
    pad = (Aw.shape[-1] + 2) * _EPS * (b.abs() + ext.abs().sum(-1)) + 1e-300
    return A[..., :n], (b + s - pad) if lower else (b + s + pad)


class Bounder:
    """The bound computations of a step on one batch of cells: what a worker process needs
    (the network, the scene, the system and the options; not the SB3 model or the env), so
    that `Stepper` can send batches out (`ReachConfig.workers`)."""

    def __init__(self, net: Network, kind: str, scene, system, velocities, cfg: ReachConfig):
        self.net, self.kind, self.scene, self.system, self.cfg = net, kind, scene, system, cfg
        self.velocities = tuple(velocities)
        self.n_x = len(scene.state_names)
        nuis = scene.nuisance
        self.w_lo = torch.tensor([nuis[k][0] for k in scene.nuisance_names], dtype=DTYPE)
        self.w_hi = torch.tensor([nuis[k][1] for k in scene.nuisance_names], dtype=DTYPE)
        self.crown_cfg = CrownConfig(alpha=cfg.alpha == "final", alpha_steps=cfg.alpha_steps)
        self.full_cfg = CrownConfig(
            alpha="full", alpha_steps=max(cfg.alpha_steps, 30), alpha_lr=0.05
        )
        self.C = self.pairs = None
        if kind == "discrete":
            n = len(system.inputs)
            # the logits themselves (for the margin's scale), then every difference e_i - e_j
            rows = [(i, j) for i in range(n) for j in range(n) if i != j]
            C = torch.zeros(n + len(rows), n, dtype=DTYPE)
            C[:n] = torch.eye(n, dtype=DTYPE)
            for r, (i, j) in enumerate(rows):
                C[n + r, i], C[n + r, j] = 1.0, -1.0
            self.C, self.pairs = C, rows

    def state(self, cells: Cells, Z: Box) -> LinearBounds:
        """The cells' states as LinearBounds (B, n_x) over the step's variables Z."""
        pad = torch.zeros(cells.batch, self.n_x, Z.dim - cells.lA.shape[2], dtype=DTYPE)
        return LinearBounds(
            torch.cat([cells.lA, pad], 2),
            cells.lb,
            torch.cat([cells.uA, pad], 2),
            cells.ub,
            Z,
            cells.lo,
            cells.hi,
        )

    def _outer(self, cells: Cells, Z: Box) -> LinearBounds | None:
        """The pixel bounds' variables (state, nuisance) as LinearBounds in Z: None when every
        cell is a box cell (then they are Z itself)."""
        if self.cfg.mode != "symbolic":
            return None
        x = self.state(cells, Z)
        w = LinearBounds.variables(Z)[:, cells.root_lo.shape[1] :]
        return LinearBounds.cat([x, w], 1)

    def crown(self, job) -> tuple[Decision, float, float]:
        """job = (cells, full_alpha, grid, ref, prior): the observation bounds (on a pixel grid
        of `grid` cells per entity) and CROWN on one batch (from the activations' bounds
        `prior`, valid on these cells, or None), judged with widths `ref` (see `judge`);
        returns the decision and the seconds of both stages."""
        cells, full_alpha, grid, ref, prior = job
        t0 = time.perf_counter()
        Z = cells.variables_box()
        img = observation_bounds(
            self.scene,
            cells.state_box(self.scene.variables),
            mode=self.cfg.observation_mode,
            cells=grid,
            deployed=True,
        )
        obs = flat_observation(img, self.velocities)
        t1 = time.perf_counter()
        outer = self._outer(cells, Z)
        cfg = self.full_cfg if full_alpha else self.crown_cfg
        if self.kind == "discrete":
            out, pre = crown(self.net, obs, self.C, cfg, outer, prior, keep=True)
            raw = (out.lA, out.lb, out.uA, out.ub, out.lo, out.hi)
        else:
            out, pre = crown(self.net, obs, None, cfg, outer, prior, keep=True)
            m = self.cfg.float32_margin
            pad_l = m * (1.0 + out.lower().abs())
            pad_u = m * (1.0 + out.upper().abs())
            raw = (out.lA, out.lb - pad_l, out.uA, out.ub + pad_u, out.lo - pad_l, out.hi + pad_u)
        dec = self.judge(raw, Z, ref)
        dec.fresh = torch.ones_like(dec.undecided)
        dec.pre = pre
        return dec, t1 - t0, time.perf_counter() - t1

    def judge(self, raw: tuple, Z: Box, ref: Tensor | None = None) -> Decision:
        """The decision that policy bounds `raw` give over the boxes Z.

        Where a cell is undecided, the variable to cut is the one that moves its bound most:
        each variable's coefficient times its width, plus a share of the bound's width that
        the coefficients leave unexplained (the relaxations' slack, which shrinking any
        variable that moves the image may cut), shared out in proportion to each variable's
        width relative to `ref` (d,), the widths of the step's whole set (default: the hull
        of Z). Without that share, a bound whose coefficients are all 0, as CROWN's often are
        on a cell with a wide angle, would be cut along variable 0 forever."""
        L = LinearBounds(*raw[:4], Z, raw[4], raw[5])
        raw = (L.lA, L.lb, L.uA, L.ub, L.lo, L.hi)
        B = Z.batch
        width = (Z.hi - Z.lo)[:, None]  # (B, 1, d)
        if ref is None:
            ref = hull_widths(Z)
        live = ref > 0
        rel = torch.where(live, width[:, 0] / torch.where(live, ref, 1.0), 0.0)
        share = rel / rel.sum(1, keepdim=True).clamp(min=1e-300)  # (B, d)
        low = L.lo

        def pick(var, spread):  # var (B, R, d), spread (B, R): the cut's score per variable
            slack = (spread - var.sum(-1)).clamp(0.0, 1e300).nan_to_num(1e300)
            return var + slack[..., None] * share[:, None]

        if self.kind == "discrete":
            n = len(self.system.inputs)
            scale = torch.maximum(low[:, :n].abs(), L.hi[:, :n].abs()).amax(1)
            margin = tie_margin(scale, n) + self.cfg.float32_margin * (1.0 + scale)
            possible = torch.ones(B, n, dtype=torch.bool)
            for r, (_, j) in enumerate(self.pairs):
                possible[:, j] &= ~(low[:, n + r] > margin)
            possible[~possible.any(1)] = True  # (never happens for a sound bound; stay safe)
            # an undecided pair (i, j): both possible; what moves its lower bound is its
            # coefficients times the cell's widths, and its share of the rest (`pick`)
            both = torch.stack([possible[:, i] & possible[:, j] for i, j in self.pairs], 1)
            var = pick(L.lA[:, n:].abs() * width, L.hi[:, n:] - low[:, n:])  # (B, R, d)
            var = torch.where(both[..., None], var, 0.0).amax(1)  # (B, d)
            undecided = possible.sum(1) > 1
            # how near each row e_i - e_j is to ruling out a possible j (whatever i's status)
            rows = low[:, n:]
            spread = (L.hi[:, n:] - rows).clamp(min=1e-300)
            near = ((margin[:, None] - rows) / spread).clamp(min=0.0)
            open_j = torch.stack([possible[:, j] for _, j in self.pairs], 1)
            near = torch.where(open_j, near, math.inf).amin(1)
            near = torch.where(undecided, near, 0.0)
            return Decision(raw, possible, undecided, var.sum(1), var.argmax(1), near, undecided)
        gap = (L.hi - L.lo).amax(1)
        var = pick(torch.maximum(L.lA.abs(), L.uA.abs()) * width, L.hi - L.lo).amax(1)  # (B, d)
        undecided = gap > self.cfg.action_tol
        near = torch.full_like(gap, math.inf)
        return Decision(raw, None, undecided, gap, var.argmax(1), near, undecided)

    def advance(self, job) -> tuple[Cells, float]:
        """job = (cells, input): step the cells' states through the dynamics; `input` is
        ("const", u (B,)), ("interval", lo, hi) or ("linear", lA, lb, uA, ub, lo, hi) over the
        step's variables. The result is linear in each cell's root variables (the step's
        nuisance eliminated)."""
        cells, spec = job
        t0 = time.perf_counter()
        Z = cells.variables_box()
        if spec[0] == "const":
            u = spec[1]
        elif spec[0] == "interval":
            u = LinearBounds.from_interval(spec[1], spec[2], Z)
        else:
            u = LinearBounds(*spec[1:5], Z, spec[5], spec[6])
        nb = self.system.step(self.state(cells, Z), u)
        B = cells.batch
        if not isinstance(nb, LinearBounds) or tuple(nb.lb.shape) != (B, self.n_x):
            got = type(nb).__name__
            shape = getattr(getattr(nb, "lb", nb), "shape", None)
            raise ValueError(
                f"System {self.system.name!r}: step(x, u) must return the next states, "
                f"({B}, {self.n_x}) for {B} cells of {self.system.state_names}, computed from "
                f"x and u with certgym.bounds.ops and arithmetic (ops.stack(..., -1) to put "
                f"them together); it returned {got}" + ("" if shape is None else f" {tuple(shape)}")
            )
        n = cells.root_lo.shape[1]
        lA, lb = _drop_nuisance(nb.lA, nb.lb, n, cells.w_lo, cells.w_hi, lower=True)
        uA, ub = _drop_nuisance(nb.uA, nb.ub, n, cells.w_lo, cells.w_hi, lower=False)
        out = Cells(
            cells.root_lo,
            cells.root_hi,
            lA,
            lb,
            uA,
            ub,
            nb.lower(),
            nb.upper(),
            self.w_lo.expand(B, -1).clone(),
            self.w_hi.expand(B, -1).clone(),
            cells.leaf,
        )
        return out, time.perf_counter() - t0


# image pixels times pixel-grid cells (`ReachConfig.cells`) per batch of cells
GRID_PIXELS_PER_BATCH = 5_120_000
# cells per batch of the dynamics in this process
DYNAMICS_BATCH = 4096


class Stepper:
    """Verified steps of the closed loop for batches of cells: the decisions (with splitting
    handled by the loop) and the successors, in batches of `batch_cells`, in this process or
    on `certgym.parallel.Workers` (`ReachConfig.workers`). Stage seconds add up each batch's
    own time (with workers: their time, not the wall clock)."""

    def __init__(self, pol: Deployed, scene, system, env, cfg: ReachConfig):
        self.pol, self.scene, self.system, self.cfg = pol, scene, system, cfg
        # the deployed float32 forward pass, not the real-valued network
        net = Network(pol.module, tuple(env.observation_space.shape), float32=True)
        self.bounder = Bounder(net, pol.kind, scene, system, getattr(env, "velocities", ()), cfg)
        self.w_lo, self.w_hi = self.bounder.w_lo, self.bounder.w_hi
        self.n_x = self.bounder.n_x
        self.t_obs = self.t_pol = self.t_dyn = 0.0
        self.pool = None
        if cfg.workers != "none":
            from certgym.parallel import Workers

            self.pool = Workers(cfg.workers, cfg.n_workers)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None

    def _map(self, fn, jobs: list) -> list:
        if self.pool is None or len(jobs) < 2:
            return [fn(j) for j in jobs]
        return self.pool.map(fn, jobs)

    def _chunks(self, n: int, grid: int | None = None):
        # A cell's pixel bounds take memory in proportion to the image, to the pixel grid and
        # to how much of the image the cell's box sweeps: Acrobot's cells that cover every
        # angle at 25 px with a grid of 64 took 11 GB in batches of 64 (and were killed for
        # memory in batches of 256). So a batch holds at most GRID_PIXELS_PER_BATCH image
        # pixels times grid cells (with the default grid of 32: 256 cells at 25 px, 64 at
        # 50 px, 16 at 100 px, as before), and at most `batch_cells` (default 64: CartPole
        # 25 px, 256 cells, took 1.6 to 1.9 s in batches of 64, 2.1 s in one; at 100 px,
        # batches of 4 ran about 1.5 times slower than batches of 16). How a cell's bounds
        # depend on its batch: `ReachConfig.batch_cells`.
        per_cell = self.scene.size**2 * (grid or self.cfg.cells)
        k = min(self.cfg.batch_cells, max(1, GRID_PIXELS_PER_BATCH // per_cell))
        return [slice(s, min(n, s + k)) for s in range(0, n, k)]

    def _dynamics_chunks(self, n: int):
        # The dynamics' bounds take a few numbers per cell and are computed row by row, so
        # in this process every cell goes in one batch (its Python overhead paid once: on
        # the 50 px CartPole run, batches of 64 spent 5 s of 63 in the dynamics); workers
        # get the policy's batches, to share them out
        if self.pool is not None:
            return self._chunks(n)
        return [slice(s, min(n, s + DYNAMICS_BATCH)) for s in range(0, n, DYNAMICS_BATCH)]

    # ------------------------------------------------------------------ the policy
    def decide(
        self,
        cells: Cells,
        inherit: Decision | None = None,
        full_alpha: bool = False,
        grid: int | None = None,
        ref: Tensor | None = None,
    ) -> Decision:
        """The policy bounds on every cell, from pixel bounds on a grid of `grid` cells per
        entity (default `cfg.cells`). With `inherit` (earlier decisions, one row per cell:
        the parents', or the same cells' own), the inherited bounds are tried first over each
        cell's own box, and CROWN runs only where they leave the action undecided, starting
        from the inherited activation bounds (`Decision.pre`: a part's states are its
        parent's, so its parent's bounds hold on it, and a neuron they show stable needs no
        pass); then the tighter of the two counts. `ref`: the widths the cuts are judged
        against (see `Bounder.judge`; default: the hull of these cells)."""
        grid = grid or self.cfg.cells
        Z = cells.variables_box()
        if ref is None:
            ref = hull_widths(Z)
        if inherit is None:
            return self._fresh(cells, full_alpha, grid, ref)
        dec = self.bounder.judge(inherit.out, Z, ref)
        dec.fresh = torch.zeros_like(dec.undecided)
        dec.pre = inherit.pre  # (a part's states are its parent's: their bounds hold)
        redo = dec.undecided.nonzero()[:, 0]
        if not len(redo):
            return dec
        prior = None if dec.pre is None else tuple(t[redo] for t in dec.pre)
        new = self._fresh(cells[redo], full_alpha, grid, ref, prior)
        old = tuple(t[redo] for t in dec.out)
        both = new.out[:4] + (torch.maximum(new.out[4], old[4]), torch.minimum(new.out[5], old[5]))
        pre = new.pre
        new = self.bounder.judge(both, cells[redo].variables_box(), ref)
        new.fresh = torch.ones_like(new.undecided)
        new.pre = pre
        return _replace(dec, redo, new)

    def _fresh(self, cells: Cells, full_alpha: bool, grid: int, ref: Tensor, prior=None):
        """CROWN on every cell, in batches (from the activations' bounds `prior`, one row per
        cell, or None)."""
        chunks = self._chunks(cells.batch, grid)
        order = None
        if len(chunks) > 1:
            # alike cells batched together: a batch's CROWN passes take as many rows per cell
            # as its neediest cell has neurons left unstable (by `prior`, else by IBP, which
            # grows with the cell), and its pixel bounds as many pixels as its widest
            # footprint has
            if prior is None:
                w = cells.hi - cells.lo
                key = (w / (w.amax(0) + 1e-300)).sum(1)
            else:  # (neurons whose input may have either sign: a ReLU network's unstable ones)
                key = ((prior[0] < 0) & (prior[1] > 0)).sum(1).to(DTYPE)
            order = torch.argsort(key, stable=True)
            cells = cells[order]
            prior = None if prior is None else tuple(t[order] for t in prior)
        # (copies: a slice is a view, and a worker would be sent its whole storage)
        priors = [None if prior is None else tuple(t[s].clone() for t in prior) for s in chunks]
        jobs = [(cells[s], full_alpha, grid, ref, q) for s, q in zip(chunks, priors, strict=True)]
        parts = self._map(self.bounder.crown, jobs)
        self.t_obs += sum(p[1] for p in parts)
        self.t_pol += sum(p[2] for p in parts)
        dec = Decision.cat([p[0] for p in parts])
        return dec if order is None else dec[torch.argsort(order)]

    # ------------------------------------------------------------------ the dynamics
    def _per_action(self) -> bool:
        return self.pol.kind == "discrete" and self.cfg.mode != "paper"

    def owners(self, dec: Decision) -> Tensor:
        """Which cell each of `successors(cells, dec)`'s cells comes from, in its order."""
        if self._per_action():
            return dec.possible.nonzero(as_tuple=True)[0]
        return torch.arange(dec.undecided.shape[0])

    def successors(self, cells: Cells, dec: Decision) -> Cells:
        """The next step's cells: one per (cell, possible action) for discrete actions (one per
        cell in `paper` mode), one per cell for continuous ones; in batches."""
        if self._per_action():
            cell, action = dec.possible.nonzero(as_tuple=True)
            inputs = torch.tensor(self.system.inputs, dtype=DTYPE)[action]
            pairs = self.where_possible(cells[cell], dec[cell], action)
            jobs = [(pairs[s], ("const", inputs[s])) for s in self._dynamics_chunks(len(cell))]
        else:
            jobs = [(cells[s], self._input_of(dec[s])) for s in self._dynamics_chunks(cells.batch)]
        if not jobs:
            return cells[:0]
        parts = self._map(self.bounder.advance, jobs)
        self.t_dyn += sum(p[1] for p in parts)
        return Cells.cat([p[0] for p in parts])

    def where_possible(self, cells: Cells, dec: Decision, action: Tensor) -> Cells:
        """Each cell cut down to where its `action` (B,) may be taken by the policy bounds
        `dec` (one row per cell). `judge` rules action j out on a whole cell when a row
        e_i - e_j has its lower bound above its margin (`tie_margin`, plus `float32_margin`);
        the same test holds point by point, so j is taken only where every such row's lower
        function a . z + b is at most the margin: the root is cut to the bounding box of that
        set (`halfspace_box`), and the state box follows (`with_root`). No bound is computed;
        each pair's cell lies inside its cell's box (where the cut leaves no state, it is that
        whole box: `with_root`)."""
        lA, lb, _, _, low, high = dec.out
        n_a = len(self.system.inputs)
        scale = torch.maximum(low[:, :n_a].abs(), high[:, :n_a].abs()).amax(1)
        c_all = tie_margin(scale, n_a) + self.cfg.float32_margin * (1.0 + scale)
        Z = cells.variables_box()
        lo, hi = Z.lo, Z.hi
        for r, (_, j) in enumerate(self.bounder.pairs):
            on = action == j
            if not bool(on.any()):
                continue
            # margin - b, rounded up: the set only grows
            c = rounding.up(c_all[on] - lb[on, n_a + r])
            l2, h2 = halfspace_box(lo[on], hi[on], lA[on, n_a + r], c, cells.root_lo.shape[1])
            lo, hi = lo.clone(), hi.clone()
            lo[on], hi[on] = l2, h2
        n = cells.root_lo.shape[1]
        return with_root(cells, lo[:, :n], hi[:, :n])

    def _input_of(self, dec: Decision) -> tuple:
        """The dynamics input of each cell, as data for `Bounder.advance`."""
        if self.pol.kind == "discrete":  # paper mode: the possible inputs joined
            inputs = torch.tensor(self.system.inputs, dtype=DTYPE)
            u_lo = torch.where(dec.possible, inputs, math.inf).amin(1)
            u_hi = torch.where(dec.possible, inputs, -math.inf).amax(1)
            return ("interval", u_lo, u_hi)
        lA, lb, uA, ub, lo, hi = dec.out
        if self.cfg.mode == "paper":
            return ("interval", lo[:, 0], hi[:, 0])
        return ("linear", lA[:, 0], lb[:, 0], uA[:, 0], ub[:, 0], lo[:, 0], hi[:, 0])


def _replace(dec: Decision, idx: Tensor, new: Decision) -> Decision:
    """dec with rows idx replaced by new's rows."""
    out = dec[torch.arange(dec.undecided.shape[0])]  # a copy
    for f in fields(Decision):
        a, b = getattr(out, f.name), getattr(new, f.name)
        if a is None:
            continue
        if isinstance(a, tuple):
            for x, y in zip(a, b, strict=True):
                x[idx] = y
        else:
            a[idx] = b
    return out
