# python verify/verify.py env=pendulum image_size=25 horizon=10 policy.path=PATH.zip hydra.run.dir=DIR
# python verify/verify.py -m env=pendulum,cartpole,acrobot hydra/launcher=joblib   (a multirun)
# (the defaults below verify the shipped 25 px CartPole controller for 10 steps)
defaults:
  - env: cartpole
  - policy: paper6
  - verify: default
  - override hydra/job_logging: plain
  - _self_

image_size: 25
horizon: 10
# Torch threads for each job: an integer, auto (what the launcher gives a job: joblib and
# Ray set OMP_NUM_THREADS in their workers, submitit has cpus_per_task) or null (torch's own).
threads: auto
# The initial box, the nuisance box and the safety properties live in the env config
# (conf/env/<env>.yaml); override them on the command line, e.g.
#   env.initial_box.theta=[0.7,0.75]   env.nuisance={camera_dx:[-1,1]}   env.properties={}

hydra:
  callbacks:
    # at the end of a multirun: summary.md and summary.json over the jobs, in the sweep dir
    summary:
      _target_: certgym.sweep.SweepSummary
