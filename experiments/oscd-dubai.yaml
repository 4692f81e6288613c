# (b) The real OSCD area "dubai" in ../shared/data/sentinel2-oscd (about 6 x 9 km, two dates:
# the first trains, the second tests), at 300-600 m so that every rotated footprint fits.
# Sized like synthetic.yaml: one seed of the three models in about 12 minutes on a 2-core CPU.
#   hinted-experiment run experiments/oscd-dubai.yaml --seeds 0
name: oscd-dubai
description: OSCD dubai, train on the first date, test on the second, 300-600 m
generator:
  filter: fast  # its committed results were rendered with it (the only render before issue 15)
  tiles: ../shared/data/sentinel2-oscd
  region: dubai
  width: 64
  height: 64
  batch_size: 64
  altitude: [300, 600]
generators: 2
backbone: small
steps: 2000
lr: 0.0003
seeds: [0, 1, 2]
eval_count: 500
train_eval_seed: 12345  # its results drew the training dates' poses as the test set's (before issue 36)
eval_every: 500
max_iter: 30
informed_sigma: 300
informed_heading: 30
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: Hinted Embedding, kind: hinted_embedding}
  - {label: Hinted Residual, kind: hinted_residual}
  - {label: PoseNet2 (three-layer head), kind: posenet2_deep}
  - {label: Hinted Residual (hint mixture 0.2/1/3), kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_mixture: [0.2, 1.0, 3.0]}
sweep_steps: 1500
