# python train/train.py env=cartpole image_size=25 [policy=paper6] [train=quick]
defaults:
  - env: pendulum
  - policy: paper6
  - train: default
  - override hydra/job_logging: plain
  - _self_

image_size: 25
seed: 0
device: cpu
# Torch threads for each job: an integer, auto (what the launcher gives a job) or null.
threads: auto

hydra:
  callbacks:
    summary:
      _target_: certgym.sweep.SweepSummary
