# Issue 36's short diagnosis of the low setup's failure (experiments/lookalikes-low.yaml, the
# same region, camera, filter and rate, 3,000 steps, one seed): does the Hinted Residual learn
# heading uninformed with the paper's per-axis hint noise (0.2 spatial, 0.5 angular), with a
# broader angular noise, or with a quarter of its training hints drawn as at inference
# (hint_self with 0 refinement steps: the first hint itself, a unit-normal draw)? PoseNet2 at
# the same steps is the reference.
#   hinted-experiment run experiments/diagnosis-low.yaml --out results/diagnosis-low
name: diagnosis-low
description: lookalikes-low at 3,000 steps; hint noise per axis, broad angular, uninformed hints
generator:
  synthetic_size: 1024
  synthetic_lookalike_px: 400
  width: 64
  height: 64
  hfov_deg: 40
  batch_size: 64
  altitude: [1000, 2000]
  filter: exact
generators: 2
backbone: small
precision: auto
steps: 3000
lr: 0.0003
seeds: [0]
eval_count: 500
train_eval_seed: 12345  # its results drew the training dates' poses as the test set's (before issue 36)
eval_every: 3000
max_iter: 30
informed_sigma: 1280
informed_heading: 30
multi_hints: 16
multi_choose: [consensus]
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: "Hinted Residual (hint noise 0.5)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5]}
  - {label: "Hinted Residual (hint noise 0.2 spatial, 0.5 angular)", kind: hinted_residual, hint_sigma: [0.2, 0.2, 0.2, 0.5, 0.5]}
  - {label: "Hinted Residual (hint noise 0.5, angular 2)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 2, 2]}
  - {label: "Hinted Residual (hint noise 0.5, uninformed 0.25)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5], hint_self: 0.25, hint_self_steps: 0}
