# Table I with the eps-LSR roadmap of the ACE paper (single linkage; roadmap.method=epsilon):
# 7 frameworks, T_50, 3 MM seeds. `table1` runs the default roadmap (LSR-v2).
# Its settings are the ones docs/selection.md prescribes for the epsilon method, not the defaults
# (chosen for v2): the rule lcc 0.8 (first selection study, epsilon cells: mean gap to the validation
# w 3.9 pp, cmax 10 17.9) and Connect's factor 1.0, the paper's (seventh study: +21.1 pp over 0.5).
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: table1_eps
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [roadmap.method=epsilon, roadmap.selection.rule=lcc, ace.lpm.reliability_factor=1.0, "ace.update.mm_epochs=15"]
