# The paper's terrestrial experiment on 7-Scenes Chess (README, "Posed images"):
# PoseNet2 and the two hinted networks, GoogLeNet with ImageNet weights, Adam at 1e-4,
# batch 64, 50,000 steps, 224 x 224 crops of images resized to 256, training hints
# with noise 0.3 on every whitened axis, refinement from a unit-normal first hint, the
# whole test split. For a GPU: on a 2-core CPU one row would take days (not run here; the
# datasets cannot be downloaded on this project's machines). With the scene unpacked in
# data/chess:
#   hinted-experiment run experiments/terrestrial-chess.yaml --out runs/terrestrial-chess
# (in pieces: --max-minutes M, exit 3 while steps remain, the same command goes on).
# The reference rows are the paper's published medians, shown beside the measured ones.
name: terrestrial-chess
description: 7-Scenes Chess, the paper's terrestrial setting (50,000 steps)
dataset:
  path: sevenscenes:data/chess
  batch_size: 64
  image_size: 224
  resize: 256
  workers: 4
  train_eval_count: 1000
  counts: {train: 4000, test: 2000}  # the paper's: another count is warned of
backbone: googlenet
pretrained: true
precision: auto
steps: 50000
lr: 0.0001
seeds: [0]
# every test image (a split holds at most a few thousand)
eval_count: 100000
eval_every: 5000
max_iter: 30
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: Hinted Embedding, kind: hinted_embedding, hint_sigma: [0.3, 0.3, 0.3, 0.3, 0.3]}
  - {label: Hinted Residual, kind: hinted_residual, hint_sigma: [0.3, 0.3, 0.3, 0.3, 0.3]}
# the paper's terrestrial table (Lamy-Poirier & Xu): median position and orientation errors;
# PoseNet2 with its learned loss as its authors published it (Kendall & Cipolla 2017, as the
# paper quotes it), PoseNet2 as the paper trained it (its baseline), and the two hinted networks
reference:
  - {label: "PoseNet2, learned loss (published)", source: "Kendall & Cipolla 2017, as Lamy-Poirier & Xu's terrestrial table quotes it, Chess", median: {position_m: 0.14, orientation_deg: 4.5}}
  - {label: "PoseNet2 (the paper's)", source: "Lamy-Poirier & Xu, terrestrial table, Chess", median: {position_m: 0.134, orientation_deg: 5.96}, steps: 50000}
  - {label: "Hinted Embedding (the paper's)", source: "Lamy-Poirier & Xu, terrestrial table, Chess", median: {position_m: 0.153, orientation_deg: 7.13}, steps: 50000}
  - {label: "Hinted Residual (the paper's)", source: "Lamy-Poirier & Xu, terrestrial table, Chess", median: {position_m: 0.115, orientation_deg: 5.04}, steps: 50000}
