# Full training run: the env's timesteps and PPO hyper-parameters.
total_timesteps: ${env.total_timesteps}
eval_episodes: 10
# Where to put a copy of the final model (stripped for shipping: actor kept, critic and
# optimizer state zeroed); null = only the run directory's model.zip.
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
tensorboard: true
# Domain randomisation of the env's nuisance box during training.
randomize: false
# Verify the policy during training (certgym.callbacks.CertCallback) every `every` steps;
# 0 turns it off. Logged to TensorBoard as cert/... (escapes, widths, slackness, properties).
cert:
  every: 0
  horizon: 5
  n_samples: 200
  # the verifier's settings for these runs (certgym.reach.ReachConfig keys, as in verify.*):
  # light enough to run during training
  mode: symbolic
  max_cells: 16
  split_depth: 3
  fine_cells: 0
  budget_s: null       # stop a run at the first step boundary after this many seconds
  background: false    # run in a worker process on a snapshot of the actor; training goes on
