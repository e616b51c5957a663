# The paper's second task (Sec. VI) as a simulated stand-in: T-shirt folding by pick-and-place
# (sim/folding/task.py, docs/folding.md). F_100 = 1150 pairs, F_50 a nested random half.
# What differs from box stacking is listed here; everything else is the default profile.
extends: default
name: tshirt
task: folding

dataset:
  n_pairs: 1150           # F_100 (the IROS folding data)
  n_holdout: 1000
  ratios: [1.0, 0.5]      # F_100 and F_50

roadmap:
  directed: true          # a fold is not undone by swapping pick and place: plan on directed evidence

ace:
  lpm: {reliability_factor: 1.5}          # paper: raised to 1.5 for folding
  sm: {epochs: 200, group_by: pick}       # paper: 200 epochs, observations grouped by the pick only
  explore: {n_steps: 20}                  # paper: n_e = 20
