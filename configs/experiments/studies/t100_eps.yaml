# eps-LSR and ACE-LSR on the full data (T_100), 3 MM seeds, with the eps-LSR roadmap (single linkage).
# Its settings are the ones docs/selection.md prescribes for the epsilon method, not the defaults
# (chosen for v2): the rule lcc 0.8 (first selection study, epsilon cells: mean gap to the validation
# w 3.9 pp, cmax 10 17.9) and Connect's factor 1.0, the paper's (seventh study: +21.1 pp over 0.5).
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: t100_eps
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [1.0]
  seeds: [0, 1, 2]
  overrides: [roadmap.method=epsilon, roadmap.selection.rule=lcc, ace.lpm.reliability_factor=1.0, "ace.update.mm_epochs=15"]
