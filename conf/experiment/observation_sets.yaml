# @package _global_
# The paper's observation-set figure, for all three envs at 100 px: upper and lower bound
# images of every entity layer and of the blended scene at the box centre, in certgym's mode
# (state) and the paper's (paper). 6 jobs.
#   python verify/benchmark.py -m experiment=observation_sets
bench:
  kind: observation
  experiment: observation_sets
  figure: true
  repeat: 1
image_size: 100
out: results/paper
hydra:
  sweep:
    dir: multirun/${bench.experiment}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      env: pendulum,cartpole,acrobot
      verify.observation_mode: state,paper
