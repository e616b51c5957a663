# The selection study's LSR-v2 arm (see selection_study.yaml).
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: selection_study_v2
  profile: default
  frameworks: [eps-lsr, c-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: [roadmap.method=v2, roadmap.selection.compare=true, "ace.update.mm_epochs=15"]
