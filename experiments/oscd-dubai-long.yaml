# Issue 13's long runs: the OSCD area "dubai" (../shared/data/sentinel2-oscd; the first date
# trains, the second tests) at 20,000 steps a row, one seed, in bfloat16, everything else as
# oscd-dubai.yaml.
# About 24 minutes for PoseNet2 and 35 for each hinted row on a 2-core CPU (bfloat16;
# results/oscd-dubai-long, RESULTS.md): run it in pieces, each of which stops cleanly and the
# next resumes exactly (the convergence curves run from step 0 to the end across pieces):
#   hinted-experiment run experiments/oscd-dubai-long.yaml --out runs/long-dubai --max-minutes 30
#   (exit 3: steps remain; run the same command again)
name: oscd-dubai-long
description: OSCD dubai, 20,000 steps a row, train on the first date, test on the second, 300-600 m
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
steps: 20000
lr: 0.0003
seeds: [0]
eval_count: 500
train_eval_seed: 12345  # its results drew the training dates' poses as the test set's (before issue 36)
eval_every: 2500
max_iter: 30
informed_sigma: 300
informed_heading: 30
# each hinted row also from 16 first hints per image, one answer by each rule (hinted-eval --hints)
multi_hints: 16
multi_choose: [consensus, residual, mean]
models:
  - {label: PoseNet2, kind: posenet2}
  # today's best hinted row at 2,000 and 4,000 steps (the hint-scale sweep's pick)
  - {label: Hinted Residual (hint noise 1), kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1]}
  # inference-matched hints: the P and K that oscd-dubai-selfhint.yaml picked at 2,000 steps
  - {label: "Hinted Residual (hint noise 1, self P 0.5 K 3)", kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_self: 0.5, hint_self_steps: 3}
