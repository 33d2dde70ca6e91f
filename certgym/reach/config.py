"""`ReachConfig`: the options of the reach loop, validated when built.

This module imports neither torch nor the rest of certgym (only `certgym.options`), so the apps
can check a configuration, and report a bad value in one line, before any heavy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from certgym.options import (
    ALPHA_MODES,
    CUT_ORDERS,
    OBSERVATION_MODES,
    PARTITIONS,
    REACH_MODES,
    WORKERS,
)

# `fine_cells` tries the finer grid where a logit difference's lower bound lies within this
# fraction of its width below deciding. On CartPole's step-1 cells a grid 4 times finer cuts
# the mean logit-difference width by about a quarter (results/decision_slack.md), so cells
# farther than this from deciding seldom turn decided, and the try costs about 2.7 cell
# bounds. (On the main command, 0.15 lost theta at step 10; 0.35, with split_evals=3, verified
# it but took 110 s against 82.)
FINE_NEAR = 0.25


@dataclass
class ReachConfig:
    """Options of `certgym.reach.reach`.

    How a step's reachable set is represented and propagated:
        mode: "tight" (each cell is a box at every step; actions stay linear in the state
            through the dynamics), "symbolic" (each cell's state stays linear in that cell's
            initial variables across steps, and is concretised to a box only for the pixel-bound
            grid and for reports) or "paper" (a box per cell, actions concretised to an interval
            first, as in the paper). With splitting, "tight" proves more on the shipped
            CartPole and Acrobot policies (README, "What to expect").
        max_cells: the cell budget K: at most this many cells per step. Above it, the pairs of
            cells whose hull grows least are merged (`certgym.reach.cells.merge`; in the
            symbolic mode a merged cell stays linear in its initial states).
        split_depth: how many times a step may bisect a cell whose action is undecided (more
            than one discrete action possible, or a continuous action's bound wider than
            `action_tol`) before it is propagated with every possible action; 0 turns splitting
            off.
        split_evals: the splitting's budget per step: at most split_evals * max_cells cell
            bounds (`cut_order` says which cells are cut first; the finer grid's tries come on
            top).
        cut_order: which undecided cells are cut first when the budget cannot cut them all:
            "samples" (by how far their successors, one per possible action, reach out of the
            hull of the sampled trajectories' states at the next step, in units of its widths:
            branches that no trajectory takes, which widen the reach set; plus their score
            relative to the largest) or "score" (those whose undecided quantity varies most).
            The samples are the soundness check's (`n_samples`, simulated before the loop).
            The order only chooses which cells are cut, so soundness never depends on it.
        fine_cells: discrete actions: a finer pixel grid (cells per entity) for one more try
            on each cell the splitting leaves undecided, when one of its logit differences is
            within `FINE_NEAR` of its bound's width from ruling an action out. 0, or a grid no
            finer than `cells`, turns it off. The pixel grid holds much of the policy bound's
            slack on small cells, and a cell it decides further goes on with one action fewer
            (results/decision_slack.md).
        action_tol: continuous actions: bound width below which a cell is not split.
        partitions, partition: cut the initial box into `partitions` cells, "uniform"ly (exactly
            that many: the count is factored over the box's non-degenerate variables) or by
            "refine" (repeatedly halve the initial cell whose reach is farthest from deciding the
            properties, or the widest without properties; stops early once all are decided).
    Policy and observation bounds:
        observation_mode, cells: passed to `certgym.perception.observation_bounds` (`cells` is
            its grid budget per entity, not the reach set's cells).
        alpha: "off" (CROWN), "final" (alpha-CROWN on the final pass) or "full" (alpha-CROWN on
            every layer's bounds, run only on cells whose action CROWN leaves undecided);
            True and False mean "final" and "off".
        alpha_steps: gradient steps of alpha-CROWN.
        float32_margin: an extra widening of the policy outputs (times 1 + |bound|), beyond
            what the float32 forward pass can move them (CROWN bounds that pass itself, see
            `certgym.policy.layers`; a discrete action is ruled out only when another logit is
            larger by more than float32's softmax can blur, `certgym.reach.step.tie_margin`,
            plus this margin times 1 + the largest |logit|). Default 0.
    The run:
        n_samples: sampled initial states (all corners first) for slackness and soundness.
        seed: of the samples and nuisance draws.
        budget_s: stop at the first step boundary after this many seconds (None: no budget);
            the result then holds the steps completed (`horizon_done`).
        batch_cells: at most this many cells per batched tensor computation (64: faster than
            256 at 25 px); fewer at large images and fine pixel grids, so that a batch covers
            at most 5 120 000 image pixels times grid cells (with the default grid of 32: 64
            cells at 25 and 50 px, 16 at 100 px; with a grid of 64, half that from 50 px),
            since one wide cell's pixel bounds can take 0.2 GB at 25 px.
            A batch's cells are alike (`Stepper.decide` sorts them by width, or by how many
            neurons their parents' bounds leave unstable), since a batch pays for its
            neediest cell's rows and widest footprint. A cell's bounds depend on its batch in
            two ways: the pixel grid shares its cells out among the pose parameters by the
            batch's widest cell (`certgym.perception.composite`; on 400 cells of the 50 px
            run, each alone decided 198 where batched 197), and flat features enter by their
            interval up to the batch's count (within 1e-4); CROWN itself only to float64
            rounding (alpha-CROWN's stopping rule looks at the batch's summed bound). The
            reach loop's discrete choices (cuts, merges) can turn such a difference into other
            boxes, not always slightly: on the main command, batch_cells=128 gave a step-10
            theta box 10.7 degrees wide, against 9.7 at 64 (both verified, 0 escapes).
            Compare settings at the same batch_cells.
        workers, n_workers: "none" (this process), "joblib" (local processes) or "ray" (Ray
            tasks) for the cells of a step, in batches of `batch_cells`.
        progress: progress bars on stderr.
    """

    mode: str = "tight"
    max_cells: int = 256
    split_depth: int = 12
    split_evals: int = 3
    cut_order: str = "samples"
    fine_cells: int = 128
    action_tol: float = 1e-3
    partitions: int = 1
    partition: str = "uniform"
    observation_mode: str = "state"
    cells: int = 32
    alpha: str = "off"
    alpha_steps: int = 30
    float32_margin: float = 0.0
    n_samples: int = 2000
    seed: int = 0
    budget_s: float | None = None
    batch_cells: int = 64
    workers: str = "none"
    n_workers: int = 2
    progress: bool = True

    def __post_init__(self):
        def choice(name, options):
            v = getattr(self, name)
            if v not in options:
                raise ValueError(f"ReachConfig: {name} must be one of {options}, got {v!r}")

        def integer(name, least):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise ValueError(f"ReachConfig: {name} must be an integer >= {least}, got {v!r}")

        def number(name, positive=False, optional=False):
            v = getattr(self, name)
            if optional and v is None:
                return
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or v < 0 or (positive and v == 0):
                kind = "positive" if positive else ">= 0"
                raise ValueError(f"ReachConfig: {name} must be a finite number {kind}, got {v!r}")

        if self.alpha is True or self.alpha is False:
            self.alpha = "final" if self.alpha else "off"
        choice("mode", REACH_MODES)
        choice("partition", PARTITIONS)
        choice("cut_order", CUT_ORDERS)
        choice("alpha", ALPHA_MODES)
        choice("workers", WORKERS)
        choice("observation_mode", OBSERVATION_MODES)
        integer("max_cells", 1)
        integer("split_depth", 0)
        integer("partitions", 1)
        integer("cells", 1)
        integer("split_evals", 1)
        integer("fine_cells", 0)
        integer("alpha_steps", 1)
        integer("n_samples", 1)
        integer("seed", 0)
        integer("batch_cells", 1)
        integer("n_workers", 1)
        number("action_tol")
        number("float32_margin")
        number("budget_s", positive=True, optional=True)
        if self.partitions > self.max_cells:
            raise ValueError(
                f"ReachConfig: partitions={self.partitions} exceeds the cell budget "
                f"max_cells={self.max_cells}; raise max_cells or lower partitions"
            )
        if not isinstance(self.progress, bool):
            raise ValueError(f"ReachConfig: progress must be true or false, got {self.progress!r}")

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))
