# Issue 13's long runs: the OSCD area "pisa" (../shared/data/sentinel2-oscd; the first date
# trains, the second tests) at 20,000 steps a row, one seed, everything else as oscd-pisa.yaml.
# About 30 minutes a row on a 2-core CPU: run it in pieces, each of which stops cleanly and the
# next resumes exactly (the convergence curves run from step 0 to the end across pieces):
#   hinted-experiment run experiments/oscd-pisa-long.yaml --out runs/long-pisa --max-minutes 30
#   (exit 3: steps remain; run the same command again)
name: oscd-pisa-long
description: OSCD pisa, 20,000 steps a row, train on the first date, test on the second, 300-600 m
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
  # inference-matched hints: the P and K that oscd-pisa-selfhint.yaml (and the Dubai sweep)
  # picked at 2,000 steps; precision auto: bfloat16 where the CPU does it natively (1.3x the
  # rate where it is native; where RESULTS.md's run of this row trained in bfloat16 after the
  # float32 rows above, as accurate at 2,000 steps: oscd-pisa-precision.yaml), else float32
  - {label: "Hinted Residual (hint noise 1, self P 0.5 K 3)", kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_self: 0.5, hint_self_steps: 3, precision: auto}
