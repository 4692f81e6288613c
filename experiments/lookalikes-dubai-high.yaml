# Issue 36, part 6, "real look-alikes": the OSCD area "dubai" (../shared/data/sentinel2-oscd;
# December trains, March tests: the area whose networks carry across its two dates) repeated
# 2 x 2 as exact copies (the generator's repeat setting; no manifest of its own), the high
# setup (3-5 km, 40 degrees, 64 px), PoseNet2 beside the half-turned Hinted Residual, one
# seed, 10,000 steps. Uninformed and from a fix half the east-west copy spacing off (3,080 m),
# 16 hints by consensus and by prior, on 300 many-valued samples beside the 500 test poses.
# repeat_dates (each copy another date of the training split) needs two dates in each split;
# the OSCD areas have one in each (the generator refuses repeat_dates there), so the copies
# here are exact.
#   hinted-experiment run experiments/lookalikes-dubai-high.yaml --out results/lookalikes-dubai-high --max-minutes 60
name: lookalikes-dubai-high
description: OSCD dubai repeated 2 x 2, the high setup, PoseNet2 and the half-turned Hinted Residual, one seed
generator:
  filter: ladder
  tiles: ../shared/data/sentinel2-oscd
  region: dubai
  repeat: [2, 2]
  repeat_dates: false
  width: 64
  height: 64
  hfov_deg: 40
  batch_size: 64
  altitude: [3000, 5000]
  augment: false
  clouds: 0
generators: 2
backbone: small
precision: auto
steps: 10000
lr: 0.0003
seeds: [0]
eval_count: 500
ambiguous_count: 300  # the test set drawn on until 300 of its samples are many-valued
train_eval_seed: 1  # the training date's held-out poses from a seed of their own
eval_every: 2500
max_iter: 30
informed_sigma: 3080
informed_heading: 30
multi_hints: 16
multi_choose: [consensus, prior]
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: "Hinted Residual (hint noise 0.5, half turned)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5], hint_flip: 0.5}
