# certgym's box: one box per step as in the paper, but the actions kept linear in the state
# through the dynamics, and pixel bounds directly in the state variables.
defaults:
  - default
  - _self_
mode: tight
max_cells: 1
split_depth: 0
fine_cells: 0
partitions: 1
observation_mode: state
