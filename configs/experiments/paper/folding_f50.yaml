# Headline (docs/results.md): the paper's folding experiment (Sec. VI) on today's folding task
# (the eight-fold model; folding v2 replaces it when it lands: docs/folding-v2.md), eps-LSR and
# ACE-LSR on F_50, 3 MM seeds, plans executed in closed loop from the flat shirt to the five goal
# folds; pinned as in table1_v2.yaml, with the folding profile's Connect factor 1.5:
# ace run paper/folding_f50
sweep:
  name: paper_folding
  profile: tshirt
  frameworks: [eps-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [compute.precision=fp32, dataset.seed=0, ace.update.mm=continue, ace.update.mm_epochs=8, execution.replan=at_end, roadmap.method=v2, roadmap.selection.rule=cmax, roadmap.selection.max_components=10, roadmap.selection.connect_rule=null, execution.at_goal=node, ace.lpm.reliability_factor=1.5]
