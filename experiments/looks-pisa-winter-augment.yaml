# Issue 42: another day, another sky. The OSCD area "pisa" (../shared/data/sentinel2-oscd; the
# second date, winter, trains; the first, summer, tests: split_seed 3 swaps the two) at
# 300-600 m, 10,000 steps a row, the reverse of looks-pisa*.yaml,
# PoseNet2 and today's best hinted row, WITH photometric and cloud augmentation, against
# looks-pisa-winter.yaml (the same without) at equal steps. Besides the usual row sets, the test set
# and the training date's held-out set again under synthetic clouds (0-10 % and 10-30 % cover;
# the same samples). Results: results/looks-pisa-winter-augment. 665 s PoseNet2 and 817 s the
# Hinted Residual alone on a 2-core CPU (two runs at once are several times slower each); in pieces:
#   hinted-experiment run experiments/looks-pisa-winter-augment.yaml --out results/looks-pisa-winter-augment --max-minutes 60
name: looks-pisa-winter-augment
description: OSCD pisa reversed, winter trains, summer tests, 300-600 m, 10,000 steps, photometric and cloud augmentation
generator:
  filter: ladder
  tiles: ../shared/data/sentinel2-oscd
  region: pisa
  split_seed: 3  # the two dates' split swapped: winter (2018-02-11) trains, summer (2015-07-04) tests
  width: 64
  height: 64
  batch_size: 64
  altitude: [300, 600]
  augment: true  # photometric augmentation of every training crop (the augment_* defaults)
  clouds: 0.5  # half the training crops under synthetic clouds (the clouds_* defaults: 0-30 % cover)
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
