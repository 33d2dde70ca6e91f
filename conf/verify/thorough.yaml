# Box cells, 512 per step, undecided cells split up to 8 times per step (the most variable
# first), no finer-grid try: slower than the default (minutes, not a minute), for runs
# without a time limit. It keeps Acrobot's boxes below pi wide for 10 steps and verifies
# |theta1| <= 90 degrees (README).
defaults:
  - default
  - _self_
mode: tight
max_cells: 512
split_depth: 8
fine_cells: 0
cut_order: score         # the order Acrobot's goal was verified with (README)
