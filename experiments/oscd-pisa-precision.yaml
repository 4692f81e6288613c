# Issue 13's precision check: does a bfloat16 autocast on the CPU (hinted-train --precision
# bfloat16; AMX or AVX512-BF16 make it about 1.7x the float32 step here, benchmarks/README.md)
# train as well as float32? PoseNet2 and today's best hinted row, each both ways, on the OSCD
# area "pisa" at 2,000 steps, one seed, everything else as oscd-pisa.yaml; the table's
# training times are the rate in the experiment's own setting (its 2 local generators on the
# same cores). About 13 minutes on a 2-core CPU:
#   hinted-experiment run experiments/oscd-pisa-precision.yaml --out results/oscd-pisa-precision
name: oscd-pisa-precision
description: OSCD pisa, 300-600 m, 2,000 steps, float32 against a bfloat16 autocast
generator:
  filter: exact  # its committed results were rendered with it (the default before issue 37)
  tiles: ../shared/data/sentinel2-oscd
  region: pisa
  width: 64
  height: 64
  batch_size: 64
  altitude: [300, 600]
generators: 2
backbone: small
steps: 2000
lr: 0.0003
seeds: [0]
eval_count: 500
train_eval_seed: 12345  # its results drew the training dates' poses as the test set's (before issue 36)
eval_every: 500
max_iter: 30
informed_sigma: 300
informed_heading: 30
models:
  - {label: PoseNet2, kind: posenet2, precision: float32}
  - {label: PoseNet2 (bfloat16), kind: posenet2, precision: bfloat16}
  - {label: Hinted Residual (hint noise 1), kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], precision: float32}
  - {label: "Hinted Residual (hint noise 1, bfloat16)", kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], precision: bfloat16}
