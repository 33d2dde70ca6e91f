# A few hundred steps: for tests and smoke runs.
total_timesteps: 512
eval_episodes: 1
out: null
tensorboard: false
randomize: false
