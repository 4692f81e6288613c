name: oscd-pisa
description: OSCD pisa, train on the first date, test on the second, 300-600 m
generator:
  tiles: ../shared/data/sentinel2-oscd
  region: pisa
  width: 64
  height: 64
  batch_size: 64
  altitude:
  - 300
  - 600
  filter: fast
generators: 2
backbone: small
pretrained: false
steps: 4000
lr: 0.0003
seeds:
- 0
- 1
- 2
eval_count: 500
eval_seed: 12345
eval_every: 500
max_iter: 30
tol: 0.001
informed_sigma_m: 300.0
informed_heading_deg: 30.0
device: null
timeout_s: 600.0
whitening_poses: 10000
models:
- label: PoseNet2
  kind: posenet2
  hint_sigma:
  - 0.2
  - 0.2
  - 0.2
  - 0.5
  - 0.5
  hint_mixture: null
  lr: null
- label: Hinted Embedding
  kind: hinted_embedding
  hint_sigma:
  - 0.2
  - 0.2
  - 0.2
  - 0.5
  - 0.5
  hint_mixture: null
  lr: null
- label: Hinted Residual
  kind: hinted_residual
  hint_sigma:
  - 0.2
  - 0.2
  - 0.2
  - 0.5
  - 0.5
  hint_mixture: null
  lr: null
- label: PoseNet2 (three-layer head)
  kind: posenet2_deep
  hint_sigma:
  - 0.2
  - 0.2
  - 0.2
  - 0.5
  - 0.5
  hint_mixture: null
  lr: null
- label: Hinted Residual (hint mixture 0.2/1/3)
  kind: hinted_residual
  hint_sigma:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  hint_mixture:
  - 0.2
  - 1.0
  - 3.0
  lr: null
- label: Hinted Residual (hint noise 1)
  kind: hinted_residual
  hint_sigma:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  hint_mixture: null
  lr: null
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
sweep_steps: 1500
