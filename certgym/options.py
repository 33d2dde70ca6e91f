"""The choices of certgym's string options and size limits, in one torch-free module.

The apps check a configuration against these before anything heavy is imported, so a bad value
is reported at once; the modules that implement each option import its tuple from here.
"""

OBSERVATION_MODES = ("state", "paper", "joint", "ibp")  # certgym.perception.observation_bounds
REACH_MODES = ("symbolic", "tight", "paper")  # certgym.reach.ReachConfig.mode
PARTITIONS = ("uniform", "refine")  # ReachConfig.partition
CUT_ORDERS = ("samples", "score")  # ReachConfig.cut_order
ALPHA_MODES = ("off", "final", "full")  # ReachConfig.alpha
WORKERS = ("none", "joblib", "ray")  # ReachConfig.workers

# Image sides in pixels (certgym.scene.check_size): a 2 x 2 bilinear stencil needs 8 px to hold
# a sprite at all; at 4096 px one float32 observation is already 192 MiB, and a larger side
# would exhaust memory before it showed anything
IMAGE_SIZE_MIN, IMAGE_SIZE_MAX = 8, 4096
