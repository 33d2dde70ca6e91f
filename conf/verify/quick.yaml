# Small settings for tests, smoke runs and quick multiruns: few cells, shallow splitting,
# 100 sampled trajectories.
defaults:
  - default
  - _self_
max_cells: 8
split_depth: 2
fine_cells: 0
n_samples: 100
