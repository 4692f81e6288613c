# Issue 13's short sweep of inference-matched training hints on the OSCD area "dubai":
# the fraction P of each batch hinted with the network's own answer (hinted-train --hint-self P)
# after 0..K refinement steps (--hint-self-steps K), beside today's best hinted row, at 2,000
# steps, one seed, in bfloat16, everything else as the area's own config. Its pick, the P and
# K with the lowest median lateral error from uninformed starts on held-out poses of the
# training date (the one set every area's rows learn), is the long runs' inference-matched row.
# About 15 minutes on a 2-core CPU:
#   hinted-experiment run experiments/oscd-dubai-selfhint.yaml --out results/oscd-dubai-selfhint
# PoseNet2 (the ratio at equal steps, in the same run) and P 0.75 and 1 (K 3) were added to the
# first five rows later (the rows, not the settings, may differ between runs of one --out):
#   hinted-experiment run experiments/oscd-dubai-selfhint.yaml --out results/oscd-dubai-selfhint \
#     --models "PoseNet2,Hinted Residual (hint noise 1, self P 0.75 K 3),Hinted Residual (hint noise 1, self P 1 K 3)"
name: oscd-dubai-selfhint
description: OSCD dubai, train on the first date, test on the second, 300-600 m; inference-matched hints, P and K, 2,000 steps
generator:
  filter: exact  # its committed results were rendered with it (the default before issue 37)
  tiles: ../shared/data/sentinel2-oscd
  region: dubai
  width: 64
  height: 64
  batch_size: 64
  altitude: [300, 600]
generators: 2
backbone: small
# auto: a bfloat16 autocast where the CPU or GPU does it natively (AMX, AVX512-BF16: about
# 1.3x float32's rate on a CPU that has it, as accurate at 2,000 steps: oscd-pisa-precision.yaml),
# float32 elsewhere (emulated bfloat16 ran about 25x slower on an AMD EPYC); RESULTS.md's
# runs of this config trained in bfloat16 on a CPU that has it
precision: auto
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
  - {label: PoseNet2, kind: posenet2}
  - {label: Hinted Residual (hint noise 1), kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1]}
  - {label: "Hinted Residual (hint noise 1, self P 0.25 K 1)", kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_self: 0.25, hint_self_steps: 1}
  - {label: "Hinted Residual (hint noise 1, self P 0.25 K 3)", kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_self: 0.25, hint_self_steps: 3}
  - {label: "Hinted Residual (hint noise 1, self P 0.5 K 1)", kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_self: 0.5, hint_self_steps: 1}
  - {label: "Hinted Residual (hint noise 1, self P 0.5 K 3)", kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_self: 0.5, hint_self_steps: 3}
  - {label: "Hinted Residual (hint noise 1, self P 0.75 K 3)", kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_self: 0.75, hint_self_steps: 3}
  - {label: "Hinted Residual (hint noise 1, self P 1 K 3)", kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_self: 1.0, hint_self_steps: 3}
