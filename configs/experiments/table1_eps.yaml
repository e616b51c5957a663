# Table I with the eps-LSR roadmap of the ACE paper (single linkage; roadmap.method=epsilon):
# 7 frameworks, T_50, 3 MM seeds. `table1` runs the default roadmap (LSR-v2).
sweep:
  name: table1_eps
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [roadmap.method=epsilon]
