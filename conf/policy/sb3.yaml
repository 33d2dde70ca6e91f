# SB3's default MlpPolicy actor: two hidden layers of 64, tanh.
# preset and activation shape the actor for training; verification reads only `path`
# (the architecture comes from the .zip).
preset: sb3
activation: null
path: results/policies/${env.name}_${image_size}px.zip
