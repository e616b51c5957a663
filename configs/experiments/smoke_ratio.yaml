# Tiny ratio sweep for tests and CI.
sweep:
  name: smoke_ratio
  profile: smoke
  frameworks: [eps-lsr, ace-lsr]
  ratios: [0.5, 1.0]
  seeds: [0]
