# Acrobot-v1 seen through the two-link scene.
name: acrobot
# The verify and train apps build this built-in env by name; a user's env names a factory
# instead (see conf/env/custom.yaml).
factory: null
# The paper's box: theta1 in [45, 50] degrees, theta2 in [10, 13] degrees, at rest.
initial_box:
  theta1: [0.7853981633974483, 0.8726646259971648]
  theta2: [0.17453292519943295, 0.22689280275926285]
  dtheta1: [0.0, 0.0]
  dtheta2: [0.0, 0.0]
nuisance: null
properties:
  theta1: [-1.5707963267948966, 1.5707963267948966]  # the first link stays below horizontal
  dtheta1: [-12.566370614359172, 12.566370614359172]  # Gymnasium's speed limit (4 pi)
# Options passed to every training reset() (certgym.wrappers.ResetOptions), e.g.
# {x_init: 0.5, y_init: 0.5} for Pendulum or {low: -0.05, high: 0.05}; null = Gymnasium's.
reset_options: null
# PPO hyper-parameters (after rl-baselines3-zoo's for Acrobot-v1, without VecNormalize, whose
# statistics would live outside the policy that is verified; more epochs and some entropy,
# which pixel inputs need).
ppo:
  n_envs: 8
  n_steps: 256
  batch_size: 256
  gae_lambda: 0.94
  gamma: 0.99
  n_epochs: 10
  ent_coef: 0.01
  learning_rate: 0.001
  clip_range: 0.2
total_timesteps: 300000
# The actor's activation for this env (null: the policy preset's).
activation: tanh
