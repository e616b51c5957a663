# Table I with the eps-LSR roadmap of the ACE paper (single linkage; roadmap.method=epsilon):
# 7 frameworks, T_50, 3 MM seeds. `table1` runs the default roadmap (LSR-v2).
# The rule is lcc 0.8, the one docs/selection.md prescribes for the epsilon method (cmax 10, the
# default, was chosen for v2 and lost 17.9 pp on the epsilon method's validation pairs), and Connect's
# factor the paper's 1.0 (the seventh study: +21.1 pp over the default 0.5, chosen for v2, on validation pairs).
sweep:
  name: table1_eps
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [roadmap.method=epsilon, roadmap.selection.rule=lcc, ace.lpm.reliability_factor=1.0]
