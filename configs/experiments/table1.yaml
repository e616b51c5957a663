# The paper's Table I: the seven frameworks at T_50, 3 MM seeds (ace run experiments/table1).
sweep:
  name: table1
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
