# A small actor for tests and quick runs.
# preset, activation and pixel_scale shape the actor for training; verification reads only `path`
# (the architecture comes from the .zip).
preset: tiny
activation: null
pixel_scale: null  # CenteredExtractor's pixel factor; null: min(1, (25 / image_size)^2)
path: results/policies/${env.name}_${image_size}px.zip
