# Issue 36, "too few samples" and "seeds": the wide setup (1-5 km) on 300 many-valued samples,
# three seeds, PoseNet2 beside the Hinted Residual with half of its training hints turned a
# half turn (the row lookalikes-high-300 and lookalikes-low-300 keep), as at the other two
# setups. Uninformed, and from a fix half the copy spacing off (2,560 m), 16 hints by
# consensus and by prior:
#   hinted-experiment run experiments/lookalikes-wide-300.yaml --out results/lookalikes-wide-300 --max-minutes 60
name: lookalikes-wide-300
description: the wide setup on 300 many-valued samples, three seeds, PoseNet2 and the half-turned Hinted Residual
generator:
  filter: exact  # as lookalikes-wide, the high and low setups' 300-sample runs
  synthetic_size: 1024
  synthetic_lookalike_px: 400
  width: 64
  height: 64
  hfov_deg: 40
  batch_size: 64
  altitude: [1000, 5000]
generators: 2
backbone: small
precision: auto
steps: 10000
lr: 0.0003
seeds: [0, 1, 2]
eval_count: 500
ambiguous_count: 300  # the test set drawn on until 300 of its samples are many-valued (lookalikes-wide's holds 58)
train_eval_seed: 12345  # lookalikes-wide's training-date poses, to compare
eval_every: 2500
max_iter: 30
informed_sigma: 2560
informed_heading: 30
multi_hints: 16
multi_choose: [consensus, prior]
models:
  - {label: PoseNet2, kind: posenet2}
  - {label: "Hinted Residual (hint noise 0.5, half turned)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5], hint_flip: 0.5}
