# Issue 36: does the half-turn remedy keep the hinted row where hints already worked? The setup
# of experiments/lookalikes-high.yaml (3-5 km, 10,000 steps, seed 0, the same evaluation poses),
# the Hinted Residual with half of its training hints' headings turned a half turn (hint_flip),
# whose low-altitude runs are experiments/flip-low.yaml. Its row compares with lookalikes-high's
# PoseNet2 and Hinted Residual (seed 0) at equal steps:
#   hinted-experiment run experiments/flip-high.yaml --out results/flip-high
name: flip-high
description: lookalikes-high's Hinted Residual with half of the training hints turned a half turn
generator:
  filter: exact  # as lookalikes-high, whose rows this compares with
  synthetic_size: 1024
  synthetic_lookalike_px: 400
  width: 64
  height: 64
  hfov_deg: 40
  batch_size: 64
  altitude: [3000, 5000]
generators: 2
backbone: small
precision: auto
steps: 10000
lr: 0.0003
seeds: [0]
eval_count: 500
train_eval_seed: 12345  # lookalikes-high's training-date poses (the test set's), to compare
eval_every: 2500
max_iter: 30
informed_sigma: 1280
informed_heading: 30
informed_more: [2560]
multi_hints: 16
multi_choose: [consensus]
models:
  - {label: "Hinted Residual (hint noise 0.5, half turned)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5], hint_flip: 0.5}
