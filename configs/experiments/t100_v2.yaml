# eps-LSR and ACE-LSR on the full data (T_100), 3 MM seeds, with the LSR-v2 roadmap.
sweep:
  name: t100_v2
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [1.0]
  seeds: [0, 1, 2]
  overrides: [roadmap.method=v2]
