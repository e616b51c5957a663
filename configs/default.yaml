# The default profile: the paper's box-stacking setting at the project's default image size.
# Every key is documented in configs/schema.py.
name: default

sim:
  image_size: 64          # calibrated by measurement (docs/calibration.md)
  supersample: 2
  box_size: 0.64
  jitter: 0.17            # paper: ~17% positional noise within a cell
  distinctness: 0.5       # the "hard" task: materials close to each other
  brightness: [0.75, 1.15]
  temperature: [-0.08, 0.12]
  gradient: 0.25
  shadow: [0.15, 0.35]
  noise_std: 0.02

dataset:
  n_pairs: 2500           # T_100 (paper)
  action_fraction: 0.65   # share of action pairs (reference 1.4: 64.6% in the IROS data)
  n_holdout: 2500         # paper
  ratios: [1.0, 0.8, 0.75, 0.6, 0.5, 0.4, 0.3]
  seed: 0
  subsample_seed: 1122

mlflow:
  experiment: ace-lsr
