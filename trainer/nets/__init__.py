"""The networks: backbones and heads, the loss, the pose whitening, the arithmetic a step
runs in, and a checkpoint read back as a model. Stands on the trainer's ground (config,
errors, settings) only."""
