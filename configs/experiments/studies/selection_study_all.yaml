# The second selection study (issue 16; decision rule in docs/selection.md, written before it ran):
# all seven frameworks at T_50, a fresh data seed (1), model seeds 0-2, LSR-v2, every rule's features.
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: selection_study_all
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [dataset.seed=1, roadmap.selection.compare=true, "ace.update.mm_epochs=15"]
