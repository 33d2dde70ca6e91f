# The paper's controller: a six-layer fully connected actor (certgym.policy.NET_ARCH["paper6"]).
# preset, activation and pixel_scale shape the actor for training; verification reads only `path`
# (the architecture comes from the .zip).
preset: paper6
activation: null   # null: env.activation, else the preset's (ReLU); or relu, tanh, sigmoid, leaky_relu
pixel_scale: null  # CenteredExtractor's pixel factor; null: min(1, (25 / image_size)^2)
# The SB3 .zip the verify app checks; by default the shipped one for this env and size.
path: results/policies/${env.name}_${image_size}px.zip
