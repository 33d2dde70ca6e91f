# python verify/verify.py env=pendulum image_size=25 horizon=10 policy.path=PATH.zip hydra.run.dir=DIR
defaults:
  - env: pendulum
  - policy: paper6
  - verify: default
  - _self_

image_size: 25
horizon: 10
# The initial box and the safety properties come from the env config; override them here, e.g.
# initial_box.theta=[0.7,0.75]
initial_box: ${env.initial_box}
properties: ${env.properties}
nuisance: ${env.nuisance}
