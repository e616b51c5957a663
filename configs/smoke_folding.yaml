# Tiny folding profile for tests and CI: the smoke profile on the folding task, with enough data
# and MM training that its closed loop reaches a goal fold (ACE-LSR, seed 0: 20 % of the trials,
# fold 5 both times; measured 2026-12-20), so the folding flow test asserts a real success.
extends: smoke
name: smoke_folding
task: folding

dataset:
  n_pairs: 240
  n_holdout: 40

vae:
  batch_size: 32
  steps_reference_pairs: 600    # 19 batches an epoch, as the toy profile
  max_epochs: 10
  min_epochs: 5
  beta_max_epoch: 5

roadmap:
  directed: true

execution: {fold_trials: 2}

ace:
  lpm: {reliability_factor: 1.5}
  sm: {group_by: pick}
  explore: {n_steps: 10}
