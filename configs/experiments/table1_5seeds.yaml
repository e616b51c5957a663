# Table I with 5 MM seeds (issue 14): the seven frameworks at T_50, seeds 0-4, one cold run.
sweep:
  name: table1_5seeds
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2, 3, 4]
