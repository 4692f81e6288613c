"""Inference: hints and refinement, the choice rules, evaluation, many-valued truth (modes),
per-sample predictions, and localizing a user's frame. Stands on the networks' room and the
trainer's ground, never on the training loop."""
