"""`ProgressCallback`: training progress on stderr."""

from __future__ import annotations

import sys
import time

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback


class ProgressCallback(BaseCallback):
    """Print `steps/total  rate  mean return` every `every` environment steps, and once when
    the run reaches `total` (PPO then finishes its rollout past `total`, with no more lines).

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
        self._n0 = 0
        self._ended = False

    def _init_callback(self) -> None:
        self._t0 = time.perf_counter()
        # a resumed run starts at its checkpoint's count: the rate counts this run's steps
        self._n0 = int(self.model.num_timesteps)
        self._next = (self._n0 // self.every + 1) * self.every
        self._ended = False

    def _on_step(self) -> bool:
        end = self.num_timesteps >= self.total
        if (self.num_timesteps >= self._next or end) and not self._ended:
            self._next += self.every
            self._ended = end
            if self.verbose >= 1:
                rate = (self.num_timesteps - self._n0) / max(time.perf_counter() - self._t0, 1e-9)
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
