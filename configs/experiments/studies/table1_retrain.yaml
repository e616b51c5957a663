# Table I with the MM retrained from scratch after Augment (the choice before 2026-12-14),
# beside the default (continue), for the comparison in docs/performance.md (section 7):
#   ace run table1 && ace run table1_retrain   (the shared steps are computed once)
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: table1_retrain
  profile: default
  frameworks: [eps-lsr, ab-lsr, a-lsr, c-lsr, eb-lsr, e-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: ["ace.update.mm=retrain", "ace.update.mm_epochs=15"]
