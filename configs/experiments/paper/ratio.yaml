# Headline (docs/results.md): the paper's ratio figure (Fig. 5), % any of eps-LSR and ACE-LSR
# from T_30 to T_100 on LSR-v2, 5 MM seeds, data seed 0; settings pinned as in table1_v2.yaml:
# ace run paper/ratio
sweep:
  name: paper_ratio
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [0.3, 0.4, 0.5, 0.6, 0.75, 0.8, 1.0]
  seeds: [0, 1, 2, 3, 4]
  overrides: [compute.precision=fp32, dataset.seed=0, roadmap.method=v2, roadmap.selection.rule=cmax, ace.lpm.reliability_factor=0.5, ace.update.mm=continue, ace.update.mm_epochs=8, execution.replan=at_end, execution.pairs=test, roadmap.selection.max_components=10, roadmap.selection.connect_rule=null, execution.at_goal=node]
