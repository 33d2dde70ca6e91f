# @package _global_
# The three-env, three-size benchmark sweep (the one results/sweep_speed.md times under each
# launcher): each env at 25, 50 and 100 px, the quick verifier setting, a short horizon. 9 jobs.
#   python verify/benchmark.py -m experiment=sweep [hydra/launcher=joblib]
bench:
  kind: reach
  experiment: sweep
horizon: 4
verify:
  n_samples: 200
hydra:
  sweep:
    dir: multirun/${bench.experiment}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      # the longest jobs first (Acrobot, 100 px), so that a parallel launcher's last job is
      # a short one (longest-processing-time order); a serial run is unaffected
      env: acrobot,cartpole,pendulum
      image_size: 100,50,25
