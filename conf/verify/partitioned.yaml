# Cut the initial box into 8 cells, refining the cell with the widest result.
defaults:
  - default
  - _self_
partitions: 8
partition: refine
