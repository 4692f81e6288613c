# Issue 36's direct test of the lattice reading: the low setup of experiments/diagnosis-low.yaml
# (the same camera, filter, rate and 3,000 steps, one seed) on the synthetic region with its
# fields as irregular Voronoi cells instead of a lattice of rectangles (synthetic_fields), so
# that no crop of farmland looks the same turned a half turn. If the hinted row's headings
# still fall near the truth and near its opposite, the lattice is not why.
#   hinted-experiment run experiments/diagnosis-voronoi.yaml --out results/diagnosis-voronoi
name: diagnosis-voronoi
description: diagnosis-low on Voronoi fields (no half-turn symmetry of the farmland)
generator:
  synthetic_size: 1024
  synthetic_lookalike_px: 400
  width: 64
  height: 64
  hfov_deg: 40
  batch_size: 64
  altitude: [1000, 2000]
  filter: exact
  synthetic_fields: voronoi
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
