name: oscd-pisa-precision
description: OSCD pisa, 300-600 m, 2,000 steps, float32 against a bfloat16 autocast
generator:
  tiles: ../shared/data/sentinel2-oscd
  region: pisa
  width: 64
  height: 64
  batch_size: 64
  altitude:
  - 300
  - 600
  filter: exact
generators: 2
backbone: small
pretrained: false
precision: auto
steps: 2000
lr: 0.0003
seeds:
- 0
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
multi_hints: 0
multi_choose:
- consensus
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
  hint_self: 0.0
  hint_self_steps: 3
  lr: null
  precision: float32
- label: PoseNet2 (bfloat16)
  kind: posenet2
  hint_sigma:
  - 0.2
  - 0.2
  - 0.2
  - 0.5
  - 0.5
  hint_mixture: null
  hint_self: 0.0
  hint_self_steps: 3
  lr: null
  precision: bfloat16
- label: Hinted Residual (hint noise 1)
  kind: hinted_residual
  hint_sigma:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  hint_mixture: null
  hint_self: 0.0
  hint_self_steps: 3
  lr: null
  precision: float32
- label: Hinted Residual (hint noise 1, bfloat16)
  kind: hinted_residual
  hint_sigma:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  hint_mixture: null
  hint_self: 0.0
  hint_self_steps: 3
  lr: null
  precision: bfloat16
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
