# Tiny folding profile for tests and CI: the smoke profile on the folding task, with enough data
# and MM training that its closed loop reaches a goal fold, so the folding flow test asserts a real
# success. With 240 pairs and 2 trials a goal, ACE-LSR seed 0 reached 20 % on an AMD EPYC with
# AVX-512 (2026-12-20) and 0 % on one with AVX2 only (2026-12-21: fp32 kernels differ by CPU), so
# it has 400 pairs and 4 trials a goal: 30 % of 20 trials on the AVX2 CPU (folds 1, 2 and 5).
extends: smoke
name: smoke_folding
task: folding

dataset:
  n_pairs: 400
  n_holdout: 40

vae:
  batch_size: 32
  steps_reference_pairs: 600    # 19 batches an epoch, as the toy profile
  max_epochs: 10
  min_epochs: 5
  beta_max_epoch: 5

roadmap:
  directed: true

execution: {fold_trials: 4}

ace:
  lpm: {reliability_factor: 1.5}
  sm: {group_by: pick}
  explore: {n_steps: 10}
