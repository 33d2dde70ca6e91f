"""Stable-Baselines3 callbacks for certgym training runs.

Holds `CertCallback`, which runs the whole verification pipeline (observation bounds, CROWN,
dynamics, T steps, the sampled soundness check) on the policy being trained at regular
intervals and logs `cert/...` metrics and the reachable-set figure (TensorBoard), and
`ProgressCallback`, which prints training progress.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Figure

from certgym.reach import ReachConfig, reach
from certgym.scene.builtin import STATE_NAMES, canonical_name, make_scene


class CertCallback(BaseCallback):
    """Verify the policy every `every` environment steps during training.

    Logged (namespace `cert/`): `escapes` (sampled trajectories leaving a box; 0 when sound),
    `seconds` (verification time), `width/<var>` (final box width per state variable),
    `slackness_upper` and `slackness_lower` (Eq. slack at the final step), `undecided` (mean
    number of possible discrete actions per cell and step), `property/<var>` (1 verified,
    0 unknown, -1 violated) and, when `figure`, the reachable-set figure `cert/reach`.
    Every run is also kept in `self.results` as a dict.

    Args:
        env: built-in environment name ("pendulum", "cartpole", "acrobot" or a Gymnasium id).
        image_size: the observation size the policy trains on.
        initial_box: {state variable: (lo, hi)}.
        horizon: T.
        every: interval in environment steps (the first run happens after `every` steps).
        config: the `ReachConfig` (fewer samples than a final verification by default).
        properties, nuisance: as in `certgym.reach.reach`.
    """

    def __init__(
        self,
        env: str,
        image_size: int,
        initial_box: dict,
        horizon: int = 5,
        every: int = 10_000,
        config: ReachConfig | None = None,
        properties: dict | None = None,
        nuisance: dict | None = None,
        figure: bool = True,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if every < 1:
            raise ValueError(f"CertCallback: every must be a positive number of steps, got {every}")
        if horizon < 1:
            raise ValueError(f"CertCallback: horizon must be >= 1, got {horizon}")
        self.env_name = canonical_name(env)
        names = STATE_NAMES[self.env_name]
        unknown = [k for k in initial_box if k not in names]
        if unknown or len(initial_box) != len(names):
            raise ValueError(f"CertCallback: initial_box needs {names}, got {sorted(initial_box)}")
        self.image_size, self.initial_box, self.horizon, self.every = (
            image_size,
            initial_box,
            horizon,
            every,
        )
        self.config = config or ReachConfig(n_samples=200, progress=False)
        self.properties, self.nuisance, self.figure = properties, nuisance, figure
        self.results: list[dict] = []
        self._next = every

    def _init_callback(self) -> None:
        self.scene = make_scene(self.env_name, self.image_size, self.nuisance)
        self._next = self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next += self.every
            self._certify()
        return True

    def _certify(self) -> None:
        t0 = time.perf_counter()
        r = reach(
            self.model,
            self.scene,
            self.horizon,
            self.initial_box,
            config=self.config,
            properties=self.properties,
        )
        seconds = time.perf_counter() - t0
        rec = {
            "timesteps": self.num_timesteps,
            "escapes": r.escapes,
            "seconds": seconds,
            "slackness_upper": r.slackness_upper[-1],
            "slackness_lower": r.slackness_lower[-1],
            "final_box": r.boxes[-1].tolist(),
            "properties": r.properties,
        }
        self.results.append(rec)
        log = self.logger.record
        log("cert/escapes", r.escapes)
        log("cert/seconds", seconds)
        log("cert/slackness_upper", r.slackness_upper[-1])
        log("cert/slackness_lower", r.slackness_lower[-1])
        for k, name in enumerate(r.state_names):
            log(f"cert/width/{name}", float(r.boxes[-1, k, 1] - r.boxes[-1, k, 0]))
        if r.possible_actions:
            log("cert/undecided", float(np.mean(r.possible_actions)))
        for p in r.properties:
            log(
                f"cert/property/{p['variable']}",
                {"verified": 1, "unknown": 0, "violated": -1}[p["status"]],
            )
        if self.figure:
            from certgym.plotting import reach_figure

            fig = reach_figure(r, title=f"{r.env} at {self.num_timesteps} steps")
            log("cert/reach", Figure(fig, close=True), exclude=("stdout", "log", "json", "csv"))
        if self.verbose >= 1:
            print(
                f"cert at {self.num_timesteps}: {r.escapes} escapes, final widths "
                f"{np.round(r.boxes[-1, :, 1] - r.boxes[-1, :, 0], 4).tolist()} ({seconds:.1f} s)",
                file=sys.stderr,
            )


class ProgressCallback(BaseCallback):
    """Print `steps/total  rate  mean return` every `every` environment steps.

    Args:
        total: total timesteps of the run (for the percentage).
        every: print interval in environment steps.
    """

    def __init__(self, total: int, every: int = 10_000, verbose: int = 1):
        super().__init__(verbose)
        if every < 1:
            raise ValueError(f"ProgressCallback: every must be positive, got {every}")
        self.total, self.every = total, every
        self._next = every
        self._t0 = 0.0

    def _init_callback(self) -> None:
        self._t0 = time.perf_counter()
        self._next = self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next or self.num_timesteps >= self.total:
            self._next += self.every
            if self.verbose >= 1:
                rate = self.num_timesteps / max(time.perf_counter() - self._t0, 1e-9)
                buf = self.model.ep_info_buffer
                ret = f"{np.mean([e['r'] for e in buf]):8.1f}" if buf else "     n/a"
                pct = 100.0 * self.num_timesteps / max(self.total, 1)
                print(
                    f"  {self.num_timesteps:>9d}/{self.total} ({pct:5.1f}%)  {rate:7.0f} steps/s  "
                    f"mean return {ret}",
                    file=sys.stderr,
                    flush=True,
                )
        return True
