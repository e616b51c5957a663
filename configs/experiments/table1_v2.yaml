# Table I with the LSR-v2 roadmap (average linkage; roadmap.method=v2): 7 frameworks, T_50, 3 MM seeds.
sweep:
  name: table1_v2
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [roadmap.method=v2]
