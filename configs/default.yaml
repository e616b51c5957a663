# The default profile: the paper's box-stacking setting at the project's default image size.
# Every key is documented in configs/schema.py.
name: default
framework: eps-lsr        # dataset | eps-lsr
ratio: 0.5                # train on T_50, the paper's Table I setting
seed: 0                   # model seed (the paper reports seeds 0, 1, 2)

sim:
  image_size: 64          # calibrated by measurement (docs/calibration.md)
  supersample: 2
  box_size: 0.64
  jitter: 0.17            # paper: ~17% positional noise within a cell
  distinctness: 1.0       # the hue palette of sim/render.py (earthy, each pair differs in hue)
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

vae:                      # the Mapping Module, compressed CPU schedule (faithful.yaml: public V2 schedule)
  latent_dim: 16          # paper
  base_channels: 32       # 16 left box identities confused (docs/calibration.md, probe 10)
  fc_dim: 256
  batch_size: 64
  lr_schedule: [[0, 1.0e-3], [40, 1.0e-4]]
  beta_max: 2.0
  beta_max_epoch: 40
  beta_steps: 20
  gamma: 100.0
  dm_step: 0.2
  dm_every: 1
  dm_always_grow: true    # d_m climbs as V2's does in practice (reference 7.9)
  rec_reference_size: 256 # keep V2's 256-px loss balance at 64 px
  steps_reference_pairs: 2500  # an epoch = the steps of one pass over T_100, for every subsample (probe 12)
  max_epochs: 60
  min_epochs: 45
  patience: 20
  val_fraction: 0.15
  split_seed: 1122

roadmap:
  w_grid: {start: -1.5, stop: 1.0, step: 0.1}   # our latent scale peaks near w = -0.9 (docs/calibration.md)
  directed: false
  max_components: 20

eval:
  n_test_pairs: 1000      # paper
  n_val_pairs: 300
  seed: 2610
  max_paths: 1000

mlflow:
  experiment: ace-lsr

ace:
  update:                 # Algorithm 4's "update models" for the MM after Augment
    mm: continue          # go on training the T_o MM on the augmented set (retrain: a new MM from scratch)
    mm_epochs: 15         # a third of the T_o schedule; measured against retrain in docs/performance.md (7)
