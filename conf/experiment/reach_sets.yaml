# @package _global_
# The paper's reachable-set figure: the three envs at 100 px (the shipped policies; Pendulum
# has none at 100 px, so an untrained actor stands in, marked), from each env's initial box,
# with the paper's algorithm (verify=paper) beside certgym's box (tight) and cells (split) on
# the same policies. 9 jobs; the horizon and samples keep it to minutes on 2 cores.
#   python verify/benchmark.py -m experiment=reach_sets
bench:
  kind: reach
  experiment: reach_sets
image_size: 100
horizon: 6
verify:
  n_samples: 300
out: results/paper
hydra:
  sweep:
    dir: multirun/${bench.experiment}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      env: pendulum,cartpole,acrobot
      verify: paper,tight,split
