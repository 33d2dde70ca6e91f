# The paper's algorithm: one box per step (no cells, no splitting), the policy's actions
# concretised to an interval before the dynamics, and the pixel bounds taken in the
# transformation parameters and composed with bounds on them (the paper's DeepG route).
defaults:
  - default
  - _self_
mode: paper
max_cells: 1
split_depth: 0
fine_cells: 0
partitions: 1
observation_mode: paper
