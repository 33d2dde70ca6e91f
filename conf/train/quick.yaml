# A few hundred steps: for tests and smoke runs.
total_timesteps: 512
eval_episodes: 1
out: null
# Save the whole model to the run directory's checkpoints/model_<steps>_steps.zip every
# this many steps (0: off; taken during the rollout, before that rollout's update), so that a
# long run stopped early still leaves a policy.
checkpoint_every: 0
# Go on from such a checkpoint (its .zip; the reward statistics beside it too, where the env
# normalises rewards) to total_timesteps in all; null = a fresh run.
resume: null
# The learning rate of a resumed run (for a gentler fine-tune); null = the checkpoint's.
resume_learning_rate: null
tensorboard: false
randomize: false
# Verify the policy during training (certgym.callbacks.CertCallback) every `every` steps;
# 0 turns it off. Logged to TensorBoard as cert/... (escapes, widths, slackness, properties).
cert:
  every: 0
  horizon: 5
  n_samples: 200
  mode: symbolic
  max_cells: 8
  split_depth: 2
  fine_cells: 0
  budget_s: null
  background: false
