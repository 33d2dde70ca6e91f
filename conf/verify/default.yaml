# How the verifier works (see certgym.reach.ReachConfig).
mode: tight              # tight (actions linear in the state) | paper (actions as intervals)
partitions: 1            # cells the initial box is cut into
partition: uniform       # uniform | refine (halve the cell with the widest result)
observation_mode: state  # state | paper | joint | ibp (certgym.perception.observation_bounds)
cells: 32                # grid-cell budget per entity for the pixel bounds, shared over its variables
alpha_crown: false       # gradient-optimised relaxation slopes in the policy
n_samples: 2000          # sampled closed-loop trajectories (corners first) for the soundness check
float32_margin: 1.0e-4   # widening of the policy outputs for its float32 evaluation
seed: 0
