# (a) The built-in synthetic region (41 km square, eight dates, two per season; the test
# scenes are the other date of each season), at the paper's 2-3 km altitudes, in miniature:
# small CNN, 64 x 64 crops, 2,000 steps of 64 per model. One seed of the three models takes
# about 12 minutes on a 2-core CPU, all five rows about 22 (measured, see RESULTS.md).
#   hinted-experiment run experiments/synthetic.yaml                 # seeds 0, 1, 2
#   hinted-experiment run experiments/synthetic.yaml --seeds 0 --models PoseNet2,"Hinted Embedding","Hinted Residual"
#   hinted-experiment sweep experiments/synthetic.yaml --seeds 0     # the hint-scale figure
name: synthetic
description: built-in synthetic region, 2-3 km, small CNN at 64 x 64
generator:
  filter: fast  # its committed results were rendered with it (the only render before issue 15)
  width: 64
  height: 64
  batch_size: 64
  altitude: default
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
  # the paper's capacity control: PoseNet2 with the hinted networks' 1024/2048/1024 head
  - {label: PoseNet2 (three-layer head), kind: posenet2_deep}
  # a tuned option, its own row: training hints from a mixture of noise scales, so that
  # the network also sees the far-off hints an uninformed start gives
  - {label: Hinted Residual (hint mixture 0.2/1/3), kind: hinted_residual, hint_sigma: [1, 1, 1, 1, 1], hint_mixture: [0.2, 1.0, 3.0]}
sweep_kind: hinted_residual
sweep_scales: [0.05, 0.1, 0.2, 0.5, 1.0]
sweep_mixture: [0.05, 0.2, 1.0]
sweep_steps: 1500
