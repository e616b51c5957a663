# Tiny folding profile for tests and CI: the smoke profile on the folding task.
extends: smoke
name: smoke_folding
task: folding

dataset:
  n_pairs: 80
  n_holdout: 40

roadmap:
  directed: true

execution: {fold_trials: 2}

ace:
  lpm: {reliability_factor: 1.5}
  sm: {group_by: pick}
  explore: {n_steps: 10}
