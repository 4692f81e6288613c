# Issue 42: another day, another sky. The OSCD area "pisa" (../shared/data/sentinel2-oscd; the
# first date, summer, trains; the second, winter, tests) at 300-600 m, 10,000 steps a row,
# PoseNet2 and today's best hinted row, with GENTLER photometric and cloud augmentation than
# looks-pisa-augment.yaml (about half of each default range, clouds on a quarter of the crops):
# does the training date's error come back toward the unaugmented run's (looks-pisa.yaml, the
# goal 1.15x) while the winter date and the clouds keep their gain? At equal steps. Besides
# the usual row sets, the test set and the training date's held-out set again under synthetic
# clouds (0-10 % and 10-30 % cover; the same samples). Results: results/looks-pisa-gentle. The
# Hinted Residual row took 842 s alone on a 2-core CPU (PoseNet2's 882 s shared the cores with
# other work: not comparable; two runs at once are several times slower each). A second seed:
# results/looks-pisa-gentle-seed1 (--seeds 1; 653 s PoseNet2 and 845 s the Hinted Residual alone).
# In pieces:
#   hinted-experiment run experiments/looks-pisa-gentle.yaml --out results/looks-pisa-gentle --max-minutes 60
name: looks-pisa-gentle
description: OSCD pisa, summer trains, winter tests, 300-600 m, 10,000 steps, gentler photometric and cloud augmentation
generator:
  filter: ladder
  tiles: ../shared/data/sentinel2-oscd
  region: pisa
  width: 64
  height: 64
  batch_size: 64
  altitude: [300, 600]
  augment: true  # photometric augmentation of every training crop, about half the default ranges:
  augment_brightness: [0.87, 1.15]  # default [0.75, 1.3]
  augment_contrast: [0.87, 1.15]  # default [0.75, 1.3]
  augment_gamma: [0.9, 1.11]  # default [0.8, 1.25]
  augment_saturation: [0.8, 1.2]  # default [0.6, 1.4]
  augment_haze: [0, 0.15]  # default [0, 0.3]
  augment_noise: [1, 2]  # default [1, 4]
  clouds: 0.25  # a quarter of the training crops under synthetic clouds (0-30 % cover; default here 0.5)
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
