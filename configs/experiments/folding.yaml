# The paper's folding experiment (Sec. VI): eps-LSR and ACE-LSR on F_50, 3 MM seeds, each run
# executing its plans in closed loop from the flat shirt to the five goal folds (exec/success_fold*).
sweep:
  name: folding
  profile: tshirt
  frameworks: [eps-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
