# Issue 36's diagnosis at high altitude, beside experiments/diagnosis-low.yaml: the
# lookalikes-high setup (3-5 km, the same region, camera, filter and rate) at the same
# 3,000 steps, PoseNet2 and the Hinted Residual at hint noise 0.5, one seed; then
# `hinted-experiment diagnose` on both folders compares how far the hinted row follows its
# hint at low and at high altitude.
#   hinted-experiment run experiments/diagnosis-high.yaml --out results/diagnosis-high
name: diagnosis-high
description: lookalikes-high at 3,000 steps, the low diagnosis's high-altitude reference
generator:
  synthetic_size: 1024
  synthetic_lookalike_px: 400
  width: 64
  height: 64
  hfov_deg: 40
  batch_size: 64
  altitude: [3000, 5000]
  filter: exact
generators: 2
backbone: small
precision: auto
steps: 3000
lr: 0.0003
seeds: [0]
eval_count: 500
eval_every: 3000
max_iter: 30
informed_sigma: 1280
informed_heading: 30
multi_hints: 16
multi_choose: [consensus]
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: "Hinted Residual (hint noise 0.5)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5]}
