# @package _global_
# The paper's varying-image-size figure: Acrobot's reachable sets at 25, 50 and 100 px (one
# shipped policy per size) from the same initial box, with the paper's algorithm beside
# certgym's box (tight) and cells (split). 9 jobs.
#   python verify/benchmark.py -m experiment=image_sizes
defaults:
  - override /env: acrobot
bench:
  kind: reach
  experiment: image_sizes
horizon: 6
verify:
  n_samples: 300
out: results/paper
hydra:
  sweep:
    dir: multirun/${bench.experiment}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      image_size: 25,50,100
      verify: paper,tight,split
