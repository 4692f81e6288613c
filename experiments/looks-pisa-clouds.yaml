# Issue 42: another day, another sky. The OSCD area "pisa" (../shared/data/sentinel2-oscd; the
# first date, summer, trains; the second, winter, tests) at 300-600 m, 10,000 steps a row,
# PoseNet2 and today's best hinted row, with synthetic CLOUDS ONLY (on half the training crops,
# as looks-pisa-augment.yaml has them) and no photometric look: what the clouds alone cost on
# the training date, against looks-pisa.yaml (neither) and looks-pisa-augment.yaml (both), at
# equal steps. Besides the usual row sets, the test set and the training date's held-out set
# again under synthetic clouds (0-10 % and 10-30 % cover; the same samples). Results:
# results/looks-pisa-clouds. 576 s PoseNet2 and 680 s the Hinted Residual alone on a 2-core CPU
# (two runs at once are several times slower each); in pieces:
#   hinted-experiment run experiments/looks-pisa-clouds.yaml --out results/looks-pisa-clouds --max-minutes 60
name: looks-pisa-clouds
description: OSCD pisa, summer trains, winter tests, 300-600 m, 10,000 steps, synthetic clouds on half the crops, no photometric look
generator:
  filter: ladder
  tiles: ../shared/data/sentinel2-oscd
  region: pisa
  width: 64
  height: 64
  batch_size: 64
  altitude: [300, 600]
  augment: false  # no photometric look: the clouds alone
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
