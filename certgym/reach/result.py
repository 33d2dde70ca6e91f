"""`ReachResult`: everything a reach run found, and its JSON record (reach.json, DESIGN §5)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ReachResult:
    """Everything a reach run found; `to_json()` gives the reach.json record.

    boxes: (t + 1, n_x, 2) the union box of every step (step 0 is the initial box), t being
        `horizon_done` (the horizon unless a time budget stopped the run); wrapped angles are
        arcs [lo, hi] with lo in [-pi, pi) (hi passes pi when the arc does).
    cell_boxes: per step, the (K_t, n_x, 2) boxes of that step's cells.
    cells_initial: (k, n_x, 2) the initial partition.
    cells_per_step, splits, merges: per step, how many cells the reach set has, how many cells
        were bisected before the step, and how many pairs were merged after it.
    samples: (t + 1, N, n_x) sampled closed-loop states, in the environment's coordinates.
    escapes: sampled trajectories that leave every cell of some step (0 when sound).
    slackness_upper, slackness_lower, width_ratio: per step (the paper's Eq. slack).
    properties: per property: variable, bounds, status, and `lost_at` (the first step whose
        box leaves it) when not verified.
    """

    env: str
    image_size: int
    horizon: int
    horizon_done: int
    state_names: tuple[str, ...]
    wrapped: tuple[str, ...]
    initial_box: np.ndarray
    boxes: np.ndarray
    cell_boxes: list
    cells_initial: np.ndarray
    timings_s: dict
    mode: str
    partitions: int
    nuisance: dict | None
    samples: np.ndarray
    escapes: int
    n_samples: int
    slackness_upper: list
    slackness_lower: list
    width_ratio: list
    properties: list
    cells_per_step: list = field(default_factory=list)
    splits: list = field(default_factory=list)
    merges: list = field(default_factory=list)
    # mean number of possible discrete actions per cell, per step
    possible_actions: list = field(default_factory=list)
    stopped: str = ""
    policy: str | None = None
    config: dict = field(default_factory=dict)

    def property(self, variable: str) -> dict:
        """The record of the property on `variable`."""
        for p in self.properties:
            if p["variable"] == variable:
                return p
        raise KeyError(
            f"no property on {variable!r}; properties: {[p['variable'] for p in self.properties]}"
        )

    def to_json(self) -> dict:
        return {
            "env": self.env,
            "image_size": self.image_size,
            "horizon": self.horizon,
            "horizon_done": self.horizon_done,
            "state_names": list(self.state_names),
            "wrapped": list(self.wrapped),
            "initial_box": self.initial_box.tolist(),
            "boxes": self.boxes.tolist(),
            "cell_boxes": [np.asarray(c).tolist() for c in self.cell_boxes],
            "cells_initial": self.cells_initial.tolist(),
            "cells_per_step": self.cells_per_step,
            "splits": self.splits,
            "merges": self.merges,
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
            "stopped": self.stopped,
            "config": self.config,
        }
