# certgym's cells within a small budget: each cell linear in its initial states (symbolic),
# cells whose action is undecided split up to 3 times per step, at most 16 cells per step.
# (The default, conf/verify/default.yaml, allows 256 cells and 12 splits, and tries a finer pixel
# grid on near-decided cells: heavier.)
defaults:
  - default
  - _self_
mode: symbolic
max_cells: 16
split_depth: 3
fine_cells: 0
