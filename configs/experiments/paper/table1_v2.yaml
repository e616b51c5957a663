# Headline (docs/results.md): Table I at T_50 on the project's roadmap (LSR-v2), the seven
# frameworks, 5 MM seeds, data seed 0, each run executing its plans in closed loop on the test
# pairs. The settings past issues chose are pinned here (precision; the data seed; the roadmap
# method, its w rule and cmax's 10; Connect's factor; the MM update and its epochs; replanning and
# the goal test), so a later change of one of those defaults does not change this table:
# ace run paper/table1_v2
sweep:
  name: paper_table1_v2
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2, 3, 4]
  overrides: [compute.precision=fp32, dataset.seed=0, roadmap.method=v2, roadmap.selection.rule=cmax, ace.lpm.reliability_factor=0.5, ace.update.mm=continue, ace.update.mm_epochs=8, execution.replan=at_end, execution.pairs=test, roadmap.selection.max_components=10, roadmap.selection.connect_rule=null, execution.at_goal=node]
