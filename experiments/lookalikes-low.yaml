# Issue 26's altitude setups (the paper's Montreal low 1-2 km, high 3-5 km, wide 1-5 km) on
# the many-valued region of experiments/lookalikes.yaml: the synthetic region at 10 km with
# three exact 4 km copies of one patch, their centres 5.12 km apart. A 40 degree field of
# view keeps a low crop's footprint (0.7-1.5 km wide) inside a copy for many samples and a
# high one's (2.2-3.6 km) mostly not, so the truth is many-valued most often low down,
# where the paper reports hints help most. PoseNet2 against the Hinted Residual at the
# hint noise that did best on experiments/lookalikes.yaml (0.5 of 0.2, 0.5 and 1), at equal steps (10,000 a row,
# one seed), in resumable pieces:
#   hinted-experiment run experiments/lookalikes-low.yaml --out results/lookalikes-low --max-minutes 60
name: lookalikes-low
description: synthetic region 10 km with three 4 km look-alike copies, 1-2 km, 40 degrees, small CNN at 64 x 64
generator:
  filter: exact  # its committed results were rendered with it (the default before issue 37)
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
seeds: [0]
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
  - {label: Hinted Residual (hint noise 0.5), kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5]}
