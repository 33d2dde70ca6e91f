# @package _global_
# The paper's runtime Table: seconds per observation bound at 10, 25, 50 and 100 px for the
# three envs, certgym's bounds in the state (observation_mode=state) beside the paper's route
# (bounds in the transformation parameters, observation_mode=paper), next to the paper's
# numbers. 24 jobs of a few seconds each (most of it the import).
#   python verify/benchmark.py -m experiment=runtime
bench:
  kind: observation
  experiment: runtime
  figure: false
  repeat: 5
  width_samples: 1000
out: results/paper
hydra:
  sweep:
    dir: multirun/${bench.experiment}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      env: pendulum,cartpole,acrobot
      image_size: 10,25,50,100
      verify.observation_mode: state,paper
