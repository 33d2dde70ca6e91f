"""The benchmark app (`verify/benchmark.py`): one job per (env, image size, policy, verifier
setting), and the tables and figures joined from a sweep's job records.

- `jobs`: `run_job` (one job: `bench.kind=observation` times the observation bounds of the
  env's initial box and draws the observation-set figure; `bench.kind=reach` runs the verify
  app's whole verification and keeps its reach.json, reach.png and samples.npz), `check_bench`
  (the torch-free checks of the `bench` section) and `PAPER_OBS_SECONDS` (the paper's Table);
- `tables`: `collect` (a sweep's records joined into the experiment's tables and figures:
  `runtime`, `observation_sets`, `reach_sets`, `slackness`, `image_sizes`, `sweep`; see
  conf/experiment/) and `read_collect_dir`.

Each job writes `job.json`, its record; `certgym.sweep.SweepSummary` calls `collect` at the
end of a multirun, and `python verify/benchmark.py collect=DIR` calls it on a finished sweep
(one that ran on SLURM, say).
"""

from certgym.benchmark.jobs import PAPER_OBS_SECONDS, check_bench, run_job
from certgym.benchmark.tables import collect, read_collect_dir

__all__ = ["PAPER_OBS_SECONDS", "check_bench", "collect", "read_collect_dir", "run_job"]
