# Full training run: the env's timesteps and PPO hyper-parameters.
total_timesteps: ${env.total_timesteps}
eval_episodes: 10
# Where to put a copy of the final model (stripped for shipping: actor kept, critic and
# optimizer state zeroed); null = only the run directory's model.zip.
out: null
tensorboard: true
# Domain randomisation of the env's nuisance box during training.
randomize: false
# Verify the policy during training (certgym.callbacks.CertCallback) every `every` steps;
# 0 turns it off. Logged to TensorBoard as cert/... (escapes, widths, slackness, properties).
cert:
  every: 0
  horizon: 5
  n_samples: 200
