# @package _global_
# The paper's slackness figure: upper and lower slackness (its Eq. slack) against the step,
# for Pendulum and Acrobot at 25, 50 and 100 px, with the paper's algorithm beside certgym's
# cells. (Pendulum has a shipped policy at 25 px only; untrained actors stand in at 50 and
# 100 px, marked.) 12 jobs.
#   python verify/benchmark.py -m experiment=slackness
bench:
  kind: reach
  experiment: slackness
horizon: 6
verify:
  n_samples: 300
out: results/paper
hydra:
  sweep:
    dir: multirun/${bench.experiment}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      env: pendulum,acrobot
      image_size: 25,50,100
      verify: paper,split
