# The paper's ratio figure: % any of eps-LSR and ACE-LSR from T_30 to T_100, 3 MM seeds.
sweep:
  name: ratio_sweep
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [0.3, 0.4, 0.5, 0.6, 0.75, 0.8, 1.0]
  seeds: [0, 1, 2]
