# Tiny profile for tests and CI: small images, a few dozen samples, 2 epochs.
extends: default
name: smoke

sim:
  image_size: 32

dataset:
  n_pairs: 40
  n_holdout: 30
  ratios: [1.0, 0.5]

vae:
  base_channels: 8
  fc_dim: 32
  batch_size: 8
  steps_reference_pairs: null   # one pass over the tiny data per epoch
  max_epochs: 2
  min_epochs: 1
  lr_schedule: [[0, 1.0e-3]]
  beta_max_epoch: 2
  beta_steps: 2

roadmap:
  w_grid: {start: -0.5, stop: 1.5, step: 0.5}
  v2_grid: {stop: 3.0, step: 1.0}

eval:
  n_test_pairs: 20
  n_val_pairs: 5
  n_plan_images: 2

mlflow:
  experiment: ace-lsr-smoke

ace:
  lpm: {epochs: 20}
  sm: {epochs: 3, max_pairs: 200, min_cluster_size: 3}
  explore: {n_steps: 20}
  update: {mm_epochs: 2}
