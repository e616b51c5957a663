# Tiny Table I for tests and CI: the smoke profile, seven frameworks, two seeds.
sweep:
  name: smoke_table1
  profile: smoke
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1]
