# The paper's terrestrial experiment on Cambridge Landmarks Old Hospital (README, "Posed images"):
# PoseNet2 and the two hinted networks, GoogLeNet with ImageNet weights, Adam at 1e-4,
# batch 64, 100,000 steps, 224 x 224 crops of images resized to 256, training hints
# with noise 0.3 on every whitened axis, refinement from a unit-normal first hint, the
# whole test split. For a GPU: on a 2-core CPU one row would take days (not run here; the
# datasets cannot be downloaded on this project's machines). With the scene unpacked in
# data/OldHospital:
#   hinted-experiment run experiments/terrestrial-oldhospital.yaml --out runs/terrestrial-oldhospital
# (in pieces: --max-minutes M, exit 3 while steps remain, the same command goes on).
# No reference row: the paper's table for this scene is not transcribed here (add its
# PoseNet2 and Hinted Residual medians as in terrestrial-chess.yaml).
name: terrestrial-oldhospital
description: Cambridge Landmarks Old Hospital, the paper's terrestrial setting (100,000 steps)
dataset:
  path: cambridge:data/OldHospital
  batch_size: 64
  image_size: 224
  resize: 256
  workers: 4
  train_eval_count: 1000
  counts: {train: 895, test: 182}  # the paper's: another count is warned of
backbone: googlenet
pretrained: true
precision: auto
steps: 100000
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
  - {label: "PoseNet2, learned loss (published)", source: "Kendall & Cipolla 2017, as Lamy-Poirier & Xu's terrestrial table quotes it, Old Hospital", median: {position_m: 2.17, orientation_deg: 2.94}}
  - {label: "PoseNet2 (the paper's)", source: "Lamy-Poirier & Xu, terrestrial table, Old Hospital", median: {position_m: 2.29, orientation_deg: 3.72}, steps: 100000}
  - {label: "Hinted Embedding (the paper's)", source: "Lamy-Poirier & Xu, terrestrial table, Old Hospital", median: {position_m: 2.41, orientation_deg: 4.95}, steps: 100000}
  - {label: "Hinted Residual (the paper's)", source: "Lamy-Poirier & Xu, terrestrial table, Old Hospital", median: {position_m: 2.02, orientation_deg: 3.03}, steps: 100000}
