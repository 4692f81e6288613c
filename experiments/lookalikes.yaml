# Issue 26's first many-valued experiment: the synthetic region at 10 km (1024 px) with three
# exact copies of one 4 km patch, terrain and all, their centres 5.12 km apart (about 1.7
# whitened units of x or y); at 300-600 m 148 of the 500 test samples' footprints lie inside
# a copy, so their truth has three modes (trainer/infer/modes.py; the tables' "Many-valued truth"
# part). (A first try at 20 km, 2048 px, with 8 km copies: PoseNet2's median test error was
# still 6.9 km at step 1,000, so the region was made smaller to be learnable in this budget.)
# PoseNet2 against the Hinted Residual at the paper's hint noise (0.2) and at 0.5 and 1, all
# below the copies' spacing (a short sweep), 3,000 steps a row, one seed; the informed starts are fixes a quarter
# and a half of the spacing off (1.28 and 2.56 km); every hinted row also from 16 first hints (consensus).
#   hinted-experiment run experiments/lookalikes.yaml --out results/lookalikes
name: lookalikes
description: synthetic region 10 km with three 4 km look-alike copies, 300-600 m, small CNN at 64 x 64
generator:
  filter: exact  # its committed results were rendered with it (the default before issue 37)
  synthetic_size: 1024
  synthetic_lookalike_px: 400
  width: 64
  height: 64
  batch_size: 64
  altitude: [300, 600]
generators: 2
backbone: small
precision: auto
steps: 3000
lr: 0.0003
seeds: [0]
eval_count: 500
train_eval_seed: 12345  # its results drew the training dates' poses as the test set's (before issue 36)
eval_every: 1000
max_iter: 30
informed_sigma: 1280
informed_heading: 30
# priors a quarter (informed_sigma) and a half of the copies' spacing off, each its own table
informed_more: [2560]
multi_hints: 16
multi_choose: [consensus]
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: Hinted Residual (hint noise 0.2), kind: hinted_residual, hint_sigma: [0.2, 0.2, 0.2, 0.2, 0.2]}
  - {label: Hinted Residual (hint noise 0.5), kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5]}
  - {label: Hinted Residual (hint noise 1), kind: hinted_residual, hint_sigma: [1.0, 1.0, 1.0, 1.0, 1.0]}
