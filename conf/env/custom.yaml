# A user's environment, built by a Python factory (a Hydra `_target_`): nothing in certgym
# needs editing.
#   python verify/verify.py env=custom env.factory._target_=mypkg.make_env_parts \
#       'env.initial_box={pos:[-0.5,-0.45],vel:[0,0]}' policy.path=mine.zip
#   python train/train.py env=custom env.factory._target_=mypkg.make_env_parts \
#       env.max_episode_steps=200 image_size=25
# The factory is called with `image_size=` (and `nuisance=` and `randomize=` when set) and any
# keys given under env.factory (env.factory.gravity=9.8), and returns (scene, system, env): a
# certgym Scene, a certgym.dynamics.System and the EntityLayerObservation wrapping the env
# (a tuple, certgym.apps.EnvParts, or a dict with those keys). To keep a named config instead,
# put env/<name>.yaml (this file's keys) in your package's config folder and add
# `--config-dir=PATH env=<name>` (Hydra's search path) to the commands.
name: custom
factory:
  _target_: ???
initial_box: ???
nuisance: null
properties: null   # {variable: [lo, hi]}, e.g. env.properties={pos:[-1,1]}
# State variables shown in degrees beside radians (null: guessed from the names: theta,
# theta1, phi, angle, ...).
angles: null
# Training: the episode length (TimeLimit); null keeps the env's own.
max_episode_steps: null
reset_options: null
ppo:
  n_envs: 4
  n_steps: 256
  batch_size: 64
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: 0.0003
  clip_range: 0.2
total_timesteps: 100000
activation: null
