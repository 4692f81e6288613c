# Issue 36, part 5: does a prior pick the copy better than the fix alone? flip-high.yaml's
# Hinted Residual (the high setup, 3-5 km, 10,000 steps, seed 0; the copies 5,120 m apart)
# evaluated again from position fixes a quarter (1,280 m), half (2,560 m) and whole (5,120 m)
# copy spacing off, each by 16 first hints drawn around one fix an image and chosen by the
# consensus rule (the best-supported answer) and by the prior rule (support times the fix's
# likelihood). The model is flip-high's own checkpoint: copy its runs/ into the --out folder
# (or train it again: the same config trains it first):
#   cp -r results-of-flip-high/runs results/prior-high/ && \
#   hinted-experiment run experiments/prior-high.yaml --out results/prior-high
name: prior-high
description: flip-high's Hinted Residual from fixes a quarter, half and whole copy spacing off, 16 hints by consensus and by prior
generator:
  filter: exact  # as flip-high, whose checkpoint it evaluates
  synthetic_size: 1024
  synthetic_lookalike_px: 400
  width: 64
  height: 64
  hfov_deg: 40
  batch_size: 64
  altitude: [3000, 5000]
generators: 2
backbone: small
precision: auto
steps: 10000
lr: 0.0003
seeds: [0]
eval_count: 500
ambiguous_count: 300  # the test set drawn on until 300 of its samples are many-valued (it holds 11)
train_eval_seed: 12345  # flip-high's (lookalikes-high's training-date poses)
eval_every: 2500
max_iter: 30
informed_sigma: 1280
informed_heading: 30
informed_more: [2560, 5120]
multi_hints: 16
multi_choose: [consensus, prior]
models:
  - {label: "Hinted Residual (hint noise 0.5, half turned)", kind: hinted_residual, hint_sigma: [0.5, 0.5, 0.5, 0.5, 0.5], hint_flip: 0.5}
