# certgym's cells within a small budget: each cell linear in its initial states (symbolic),
# cells whose action is undecided split up to 3 times per step, at most 16 cells per step.
# (The default, conf/verify/default.yaml, allows 256 cells and 12 splits: heavier.)
defaults:
  - default
  - _self_
mode: symbolic
max_cells: 16
split_depth: 3
