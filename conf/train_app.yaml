# python train/train.py env=cartpole image_size=25 [policy=paper6] [train=quick]
defaults:
  - env: pendulum
  - policy: paper6
  - train: default
  - _self_

image_size: 25
seed: 0
device: cpu
