name: looks-pisa-augment
description: OSCD pisa, summer trains, winter tests, 300-600 m, 10,000 steps, photometric
  and cloud augmentation
generator:
  filter: ladder
  tiles: ../shared/data/sentinel2-oscd
  region: pisa
  width: 64
  height: 64
  batch_size: 64
  altitude:
  - 300
  - 600
  augment: true
  clouds: 0.5
generators: 2
dataset: null
reference: []
backbone: small
pretrained: false
precision: auto
steps: 10000
lr: 0.0003
seeds:
- 0
eval_count: 500
eval_seed: 12345
train_eval_seed: 1
eval_every: 2500
max_iter: 30
tol: 0.001
informed_sigma: 300.0
informed_heading: 30.0
informed_more: []
ambiguous_count: 0
cloudy:
- - 0.0
  - 0.1
- - 0.1
  - 0.3
device: null
timeout: 600.0
whitening_poses: 10000
multi_hints: 0
multi_choose:
- consensus
models:
- hidden: null
  hint_self: 0.0
  hint_self_steps: 3
  hint_sigma:
  - 0.2
  - 0.2
  - 0.2
  - 0.5
  - 0.5
  hint_mixture: null
  hint_flip: 0.0
  label: PoseNet2
  kind: posenet2
  lr: null
  precision: null
- hidden: null
  hint_self: 0.0
  hint_self_steps: 3
  hint_sigma:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  hint_mixture: null
  hint_flip: 0.0
  label: Hinted Residual (hint noise 1)
  kind: hinted_residual
  lr: null
  precision: null
sweep_kind: hinted_residual
sweep_scales:
- 0.05
- 0.1
- 0.2
- 0.5
- 1.0
sweep_mixture:
- 0.05
- 0.2
- 1.0
sweep_steps: null
