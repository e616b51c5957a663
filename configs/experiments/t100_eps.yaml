# eps-LSR and ACE-LSR on the full data (T_100), 3 MM seeds, with the eps-LSR roadmap (single linkage).
sweep:
  name: t100_eps
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [1.0]
  seeds: [0, 1, 2]
  overrides: [roadmap.method=epsilon]
