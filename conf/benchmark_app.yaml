# One benchmark job: one (env, image size, policy, verifier setting).
#   python verify/benchmark.py env=acrobot image_size=50 bench.kind=reach verify=split
# The paper's experiments are multiruns (conf/experiment/), each one command, e.g.
#   python verify/benchmark.py -m experiment=runtime [hydra/launcher=joblib]
# Join a finished sweep's records (one that ran on SLURM, or several sweeps) into its tables:
#   python verify/benchmark.py collect=multirun/runtime/2026-01-01_12-00-00 out=DIR
# Time the three-env, three-size sweep under several launchers, one after another:
#   python verify/benchmark.py sweep_speed=[serial,joblib,ray]
defaults:
  - env: cartpole
  - policy: paper6
  - verify: quick
  - _self_
  # after _self_: an experiment sets this file's values (its horizon, sweep and out)
  - experiment: null
  - override hydra/job_logging: plain

image_size: 25
horizon: 5
threads: auto
bench:
  kind: reach             # reach (one whole verification) | observation (the observation bound alone)
  experiment: null        # the experiment's name (set by conf/experiment/<name>.yaml): what collect makes
  repeat: 3               # observation: best of this many timed bounds, after a warm-up
  width_samples: 500      # observation: sampled states for the mean bound width
  figure: true            # the job's own figure (reach.png or observation_bounds.png)
  untrained_fallback: true  # reach: no shipped policy at this size -> an untrained stand-in (marked)
# Where the joined tables and figures go (null: the sweep directory).
out: null
# Set to a sweep directory to join its records instead of running a job.
collect: null
# A list of launchers (serial, joblib, ray) to time the `sweep` experiment with, one after
# another in this run; writes results/sweep_speed.md (or out/sweep_speed.md).
sweep_speed: null
# Extra overrides for each timed sweep (e.g. [horizon=2]).
sweep_args: []

hydra:
  callbacks:
    # at the end of a multirun: summary.md/json over the jobs, then the experiment's tables
    # and figures (certgym.benchmark.collect)
    summary:
      _target_: certgym.sweep.SweepSummary
      collect: true
