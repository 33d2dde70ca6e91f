# A small actor for tests and quick runs.
preset: tiny
activation: null
path: results/policies/${env.name}_${image_size}px.zip
