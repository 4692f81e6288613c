# Issue 36's half-turn remedy at the full budget: the setup of experiments/lookalikes-low.yaml
# (1-2 km, 10,000 steps, seed 0, the same evaluation poses), the Hinted Residual with half of
# its training hints' headings turned a half turn (hint_flip), which at 3,000 steps removed the
# opposite-heading cluster (results/diagnosis-flip), beside PoseNet2, three seeds (issue 36's
# part 3; seed 0 of PoseNet2 is lookalikes-low's row again, a check that a seed reproduces).
# Its rows compare with lookalikes-low's at equal steps:
#   hinted-experiment run experiments/flip-low.yaml --out results/flip-low --max-minutes 60
name: flip-low
description: lookalikes-low's Hinted Residual with half of the training hints turned a half turn
generator:
  filter: exact  # as lookalikes-low, whose rows these compare with
  synthetic_size: 1024
  synthetic_lookalike_px: 400
  width: 64
  height: 64
  hfov_deg: 40
  batch_size: 64
  altitude: [1000, 2000]
generators: 2
backbone: small
precision: auto
steps: 10000
lr: 0.0003
seeds: [0, 1, 2]
eval_count: 500
train_eval_seed: 12345  # its results drew the training dates' poses as the test set's (before issue 36)
eval_every: 2500
max_iter: 30
informed_sigma: 1280
informed_heading: 30
informed_more: [2560]
multi_hints: 16
multi_choose: [consensus]
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: "Hinted Residual (hint noise 0.5, half turned)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5], hint_flip: 0.5}
