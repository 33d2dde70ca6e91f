# python verify/verify.py env=pendulum image_size=25 horizon=10 policy.path=PATH.zip hydra.run.dir=DIR
# (the defaults below verify the shipped 25 px CartPole controller for 10 steps)
defaults:
  - env: cartpole
  - policy: paper6
  - verify: default
  - _self_

image_size: 25
horizon: 10
# The initial box, the nuisance box and the safety properties live in the env config
# (conf/env/<env>.yaml); override them on the command line, e.g.
#   env.initial_box.theta=[0.7,0.75]   env.nuisance={camera_dx:[-1,1]}   env.properties={}
