# Pendulum-v1 seen through the pendulum scene.
name: pendulum
# The verify and train apps build this built-in env by name; a user's env names a factory
# instead (see conf/env/custom.yaml).
factory: null
# The paper's box: theta in [40, 45] degrees, at rest.
initial_box:
  theta: [0.6981317007977318, 0.7853981633974483]
  theta_dot: [0.0, 0.0]
# Perception nuisance (camera_dx, camera_dy, camera_rot, brightness, contrast): null = none.
nuisance: null
# Safety properties checked over the horizon: {name: [lo, hi]} per state variable.
properties:
  theta: [-3.141592653589793, 3.141592653589793]    # does not swing past the bottom
  theta_dot: [-8.0, 8.0]                            # Gymnasium's speed limit
# Options passed to every training reset() (certgym.wrappers.ResetOptions), e.g.
# {x_init: 0.5, y_init: 0.5} for Pendulum or {low: -0.05, high: 0.05}; null = Gymnasium's.
reset_options: null
# PPO hyper-parameters (rl-baselines3-zoo's for Pendulum-v1, with gSDE).
ppo:
  n_envs: 4
  n_steps: 1024
  batch_size: 64
  gae_lambda: 0.95
  gamma: 0.9
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: 0.001
  clip_range: 0.2
  use_sde: true
  sde_sample_freq: 4
  norm_reward: true  # rewards only (VecNormalize): the actor, and so the verified policy, is unchanged
total_timesteps: 300000
# The actor's activation for this env (null: the policy preset's).
activation: null
