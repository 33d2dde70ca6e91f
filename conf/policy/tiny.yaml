# A small actor for tests and quick runs.
# preset and activation shape the actor for training; verification reads only `path`
# (the architecture comes from the .zip).
preset: tiny
activation: null
path: results/policies/${env.name}_${image_size}px.zip
