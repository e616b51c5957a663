# The toy task (sim/toy/): a token on a ring of 10 cells, flat colours, 32-px images and a tiny
# MM. Its plans succeed (eps-LSR and ACE-LSR plan most test pairs, with plans of 2-3 actions), so
# the flow, sweep and cache tests assert real scores on it in seconds. Nothing here is tuned to
# the paper; the numbers it gives say that the pipeline works, not how well ACE does.
extends: default
name: toy
task: toy

sim:
  image_size: 32

dataset:
  n_pairs: 300
  n_holdout: 60
  ratios: [1.0, 0.5]

vae:
  latent_dim: 4
  base_channels: 8
  fc_dim: 32
  batch_size: 32
  steps_reference_pairs: 600    # an epoch: as many steps as one pass over 600 pairs (19 batches)
  max_epochs: 10
  min_epochs: 5
  patience: 5
  lr_schedule: [[0, 2.0e-3]]
  beta_max_epoch: 5
  beta_steps: 3

eval:
  n_test_pairs: 60
  n_val_pairs: 20
  n_plan_images: 2

execution:
  n_pairs: 10

mlflow:
  experiment: ace-lsr-toy

ace:
  lpm: {epochs: 40}
  sm: {epochs: 4, max_pairs: 300, min_cluster_size: 3}
  explore: {n_steps: 20}
  update: {mm_epochs: 3}
