# (c) The paper-scale setting, for a GPU farm: GoogLeNet (ImageNet weights), 224 x 224 crops,
# batch 64, 500k iterations, 2-3 km, the paper's hint noise, 8 generator processes (one
# replica core streams about 2,600 224 x 224 crops/s, see benchmarks/README.md; whether 8 keep
# a GPU busy has not been measured: no GPU was lent). Point generator.scenes.tiles/region at a region
# from sentinel-fetch.
#   hinted-experiment run experiments/paper.yaml --out runs/paper
name: paper
description: the paper's aerial setting (GoogLeNet, 224 x 224, batch 64, 500k steps, 2-3 km)
generator:
  width: 224
  height: 224
  batch_size: 64
  altitude: default
generators: 8
backbone: googlenet
pretrained: true
steps: 500000
lr: 0.0001
seeds: [0, 1, 2]
eval_count: 2000
eval_every: 10000
max_iter: 50
informed_sigma: 300
informed_heading: 30
timeout: 1800
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: Hinted Embedding, kind: hinted_embedding}
  - {label: Hinted Residual, kind: hinted_residual}
  - {label: PoseNet2 (three-layer head), kind: posenet2_deep}
sweep_steps: 200000
