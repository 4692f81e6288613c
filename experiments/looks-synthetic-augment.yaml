# Issue 42: another day, another sky, on the built-in synthetic region across its seasons: its
# summer and autumn training dates (2021-07-06 and 2021-11-03) train, its winter test date
# (2022-02-09, snow above 520 m) tests: the paper's Winter setup turned round, a season the
# network never saw. 2-3 km, 64 px, the ladder filter, PoseNet2 and the Hinted Residual with
# hint noise 1, 10,000 steps a row, WITH photometric and cloud augmentation (with two training
# dates the colour transfer takes the other date's colours for half the crops), against
# looks-synthetic.yaml (the same without) at equal steps.
# Besides the usual row sets, the test set and the training dates' held-out set again under
# synthetic clouds (0-10 % and 10-30 % cover; the same samples). 8-10 minutes a row alone on
# a 2-core CPU (454 s PoseNet2, 577 s the Hinted Residual, measured alone); in pieces:
#   hinted-experiment run experiments/looks-synthetic-augment.yaml --out results/looks-synthetic-augment --max-minutes 60
name: looks-synthetic-augment
description: built-in synthetic region, summer and autumn train, winter tests, 2-3 km, 10,000 steps, photometric and cloud augmentation
generator:
  filter: ladder
  train_seasons: [summer, autumn]
  test_seasons: [winter]
  width: 64
  height: 64
  batch_size: 64
  altitude: default
  augment: true  # photometric augmentation of every training crop (the augment_* defaults, the transfer too)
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
