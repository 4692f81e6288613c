# Issue 36, part 6, "real look-alikes", the copies alike without being equal: the OSCD area
# "dubai" repeated 2 x 2 with repeat_dates, each copy one of its two dates, the same in every
# scene (copies 1 and 3, down the left, December; 2 and 4 March): a December crop of a place
# is exact in the other December copy and alike, not equal, in the two March ones. Each split
# needs two dates and the shared area has one in each, so experiments/tiles/dubai-dates puts
# both dates in both splits (its region.yaml says how to copy the images in): the test set is
# held-out poses of the same two dates, not another day. The low setup (1-2 km, 40 degrees,
# 64 px), PoseNet2 beside the half-turned Hinted Residual, one seed, 10,000 steps, as
# lookalikes-dubai-low.yaml (the exact copies); uninformed and from a fix half the east-west
# copy spacing off (3,080 m), 16 hints by consensus and by prior, 300 many-valued samples
# beside the 500 test poses.
#   hinted-experiment run experiments/lookalikes-dubai-dates-low.yaml --out results/lookalikes-dubai-dates-low --max-minutes 60
name: lookalikes-dubai-dates-low
description: OSCD dubai repeated 2 x 2, each copy one of its two dates, the low setup, PoseNet2 and the half-turned Hinted Residual, one seed
generator:
  filter: ladder
  tiles: experiments/tiles
  region: dubai-dates
  repeat: [2, 2]
  repeat_dates: true
  width: 64
  height: 64
  hfov_deg: 40
  batch_size: 64
  altitude: [1000, 2000]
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
