# Issue 42: another day, another sky. The OSCD area "pisa" (../shared/data/sentinel2-oscd; the
# first date, summer, trains; the second, winter, tests) at 300-600 m, 10,000 steps a row,
# PoseNet2 and today's best hinted row, with the DEFAULT photometric ranges on HALF the
# training crops only (augment_probability 0.5: the other half as the scene is) and clouds on
# a quarter of them, against looks-pisa-gentle.yaml (half of each range on every crop, the same
# clouds): which way of softening the augmentation brings the training date's error back
# toward the unaugmented run's (looks-pisa.yaml, the goal 1.15x) while the winter date and
# the clouds keep their gain? At equal steps. Besides the usual row sets, the test set and the
# training date's held-out set again under synthetic clouds (0-10 % and 10-30 % cover; the
# same samples). Results: results/looks-pisa-half. 790 s PoseNet2 and 575 s the Hinted Residual
# alone on a 2-core CPU (two runs at once are several times slower each); in pieces:
#   hinted-experiment run experiments/looks-pisa-half.yaml --out results/looks-pisa-half --max-minutes 60
name: looks-pisa-half
description: OSCD pisa, summer trains, winter tests, 300-600 m, 10,000 steps, default photometric augmentation on half the crops, clouds on a quarter
generator:
  filter: ladder
  tiles: ../shared/data/sentinel2-oscd
  region: pisa
  width: 64
  height: 64
  batch_size: 64
  altitude: [300, 600]
  augment: true  # photometric augmentation at the augment_* defaults, for half the crops:
  augment_probability: 0.5  # the other half as the scene is (default 1: every crop)
  clouds: 0.25  # a quarter of the training crops under synthetic clouds (0-30 % cover), as gentle
generators: 2
backbone: small
steps: 10000
lr: 0.0003
seeds: [0]
eval_count: 500
train_eval_seed: 1  # the training dates' held-out poses from a seed of their own (not the test set's)
eval_every: 2500
max_iter: 30
informed_sigma: 300
informed_heading: 30
cloudy: [[0, 0.1], [0.1, 0.3]]
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: Hinted Residual (hint noise 1), kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1]}
