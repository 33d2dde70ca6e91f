# CartPole-v1 seen through the cart-pole scene.
name: cartpole
# The verify and train apps build this built-in env by name; a user's env names a factory
# instead (see conf/env/custom.yaml).
factory: null
# The paper's box: x in [-0.1, 0.1], theta in [-3, 3] degrees, velocities at rest.
initial_box:
  x: [-0.1, 0.1]
  x_dot: [0.0, 0.0]
  theta: [-0.05235987755982988, 0.05235987755982988]
  theta_dot: [0.0, 0.0]
nuisance: null
# The episode's own limits: |theta| <= 12 degrees and |x| <= 2.4.
properties:
  theta: [-0.20943951023931953, 0.20943951023931953]
  x: [-2.4, 2.4]
# Options passed to every training reset() (certgym.wrappers.ResetOptions), e.g.
# {x_init: 0.5, y_init: 0.5} for Pendulum or {low: -0.05, high: 0.05}; null = Gymnasium's.
reset_options: null
# PPO hyper-parameters (rl-baselines3-zoo's for CartPole-v1).
ppo:
  n_envs: 8
  n_steps: 32
  batch_size: 256
  gae_lambda: 0.8
  gamma: 0.98
  n_epochs: 20
  ent_coef: 0.0
  learning_rate: 0.001
  clip_range: 0.2
total_timesteps: 150000
# The actor's activation for this env (null: the policy preset's).
activation: null
