# The selection study of the label-free rule (docs/selection.md): eps-LSR and C-LSR at T_50,
# data seed 0, model seeds 0-2, roadmap.method epsilon; its twin selection_study_v2 runs LSR-v2.
# bench/studies/selection_study.py reads the validation rows of both (never the test rows).
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: selection_study
  profile: default
  frameworks: [eps-lsr, c-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [roadmap.method=epsilon, roadmap.selection.compare=true, "ace.update.mm_epochs=15"]
