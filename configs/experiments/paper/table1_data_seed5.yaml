# Headline check (docs/results.md): eps-LSR and ACE-LSR at T_50 on another generated dataset
# (data seed 5: other images and other test pairs; seeds 1-3 served the selection studies, so
# 4 and 5 were never looked at), 3 MM seeds; settings pinned as in table1_v2.yaml:
# ace run paper/table1_data_seed5
sweep:
  name: paper_table1_data_seed5
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [compute.precision=fp32, dataset.seed=5, roadmap.method=v2, roadmap.selection.rule=cmax, ace.lpm.reliability_factor=0.5, ace.update.mm=continue, ace.update.mm_epochs=8, execution.replan=at_end, execution.pairs=test, roadmap.selection.max_components=10, roadmap.selection.connect_rule=null, execution.at_goal=node]
