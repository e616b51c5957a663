# The public V2 schedule of the Mapping Module (reference section 2.2): 500+ epochs.
# Meant for a GPU; on 2 CPU cores one training on T_100 takes hours.
extends: default
name: faithful

vae:
  lr_schedule: [[0, 1.0e-3], [20, 1.0e-4], [300, 1.0e-5]]
  beta_max_epoch: 400
  beta_steps: 100
  dm_step: 0.1
  dm_every: 5
  dm_always_grow: false
  steps_reference_pairs: null   # V2: an epoch is one pass over the data
  max_epochs: 1000
  min_epochs: 501
  patience: 300

ace:
  update: {mm: retrain}   # a new MM on the augmented set with the full public schedule
