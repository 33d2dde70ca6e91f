# SB3's default MlpPolicy actor: two hidden layers of 64, tanh.
# preset, activation and pixel_scale shape the actor for training; verification reads only `path`
# (the architecture comes from the .zip).
preset: sb3
activation: null
pixel_scale: null  # CenteredExtractor's pixel factor; null: min(1, (25 / image_size)^2)
path: results/policies/${env.name}_${image_size}px.zip
