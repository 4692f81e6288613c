# Issue 36's remedy for the half-turn ambiguity the low setup's diagnosis found: the setup of
# experiments/diagnosis-low.yaml (3,000 steps, one seed), the Hinted Residual with half of its
# training hints' headings turned a half turn before the noise (hint_flip), so that the hint
# cannot settle between a heading and its opposite and the image must.
#   hinted-experiment run experiments/diagnosis-flip.yaml --out results/diagnosis-flip
name: diagnosis-flip
description: diagnosis-low with half of the training hints turned a half turn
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
  - {label: "Hinted Residual (hint noise 0.5, half turned)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5], hint_flip: 0.5}
