name: synthetic-selfhint
description: built-in synthetic region, 2-3 km; inference-matched hints, P and K,
  2,000 steps
generator:
  width: 64
  height: 64
  batch_size: 64
  altitude: default
  filter: exact
generators: 2
backbone: small
pretrained: false
precision: bfloat16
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
  precision: null
- label: Hinted Residual (hint noise 1, self P 0.25 K 1)
  kind: hinted_residual
  hint_sigma:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  hint_mixture: null
  hint_self: 0.25
  hint_self_steps: 1
  lr: null
  precision: null
- label: Hinted Residual (hint noise 1, self P 0.25 K 3)
  kind: hinted_residual
  hint_sigma:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  hint_mixture: null
  hint_self: 0.25
  hint_self_steps: 3
  lr: null
  precision: null
- label: Hinted Residual (hint noise 1, self P 0.5 K 1)
  kind: hinted_residual
  hint_sigma:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  hint_mixture: null
  hint_self: 0.5
  hint_self_steps: 1
  lr: null
  precision: null
- label: Hinted Residual (hint noise 1, self P 0.5 K 3)
  kind: hinted_residual
  hint_sigma:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  hint_mixture: null
  hint_self: 0.5
  hint_self_steps: 3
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
