# Tiny profile for tests and CI: small images, a few dozen samples.
extends: default
name: smoke

sim:
  image_size: 32

dataset:
  n_pairs: 40
  n_holdout: 20
  ratios: [1.0, 0.5]

mlflow:
  experiment: ace-lsr-smoke
