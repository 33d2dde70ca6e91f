"""Stable-Baselines3 callbacks for certgym training runs.

- `cert`: `CertCallback`, which verifies the policy being trained at regular intervals (the
  whole pipeline: observation bounds, CROWN, the dynamics over T steps, the sampled soundness
  check), for a built-in environment or for any scene with its `System` and wrapper, in the
  training process or in a background process, and logs `cert/...` metrics and the
  reachable-set figure; `CertError`, raised with `raise_errors=True` for a failure in a
  background run;
- `run`: one verification run as the record the callback logs (where it runs: here or in the
  worker), and the job it needs besides the policy;
- `worker`: the background process, its pipe and its shutdown;
- `progress`: `ProgressCallback`, which prints training progress.
"""

from certgym.callbacks.cert import CertCallback, CertError
from certgym.callbacks.progress import ProgressCallback

__all__ = ["CertCallback", "CertError", "ProgressCallback"]
