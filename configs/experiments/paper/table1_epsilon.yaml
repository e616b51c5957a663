# Headline (docs/results.md): Table I at T_50 on the paper's roadmap (epsilon clustering, the
# largest-component rule, the LPM's reliability factor 1.0: docs/selection.md), the seven
# frameworks, 5 MM seeds, data seed 0, closed loop on the test pairs; settings pinned as in
# table1_v2.yaml: ace run paper/table1_epsilon
sweep:
  name: paper_table1_epsilon
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2, 3, 4]
  overrides: [compute.precision=fp32, dataset.seed=0, roadmap.method=epsilon, roadmap.selection.rule=lcc, ace.lpm.reliability_factor=1.0, ace.update.mm=continue, ace.update.mm_epochs=8, execution.replan=at_end, execution.pairs=test, roadmap.selection.max_components=10, roadmap.selection.connect_rule=null, execution.at_goal=node]
