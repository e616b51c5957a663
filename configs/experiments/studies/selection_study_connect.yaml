# The third selection study (issue 16; decision rule in docs/selection.md, written before it ran):
# the two frameworks with Connect at T_50, a fresh data seed (2), model seeds 0-2, LSR-v2, every
# rule's features, cmax and lcc counted with and without Connect's shortcuts.
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: selection_study_connect
  profile: default
  frameworks: [c-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [dataset.seed=2, roadmap.selection.compare=true, "ace.update.mm_epochs=15"]
