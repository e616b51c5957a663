# eps-LSR and ACE-LSR on the full data (T_100), 3 MM seeds, with the default roadmap (LSR-v2).
sweep:
  name: t100
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [1.0]
  seeds: [0, 1, 2]
