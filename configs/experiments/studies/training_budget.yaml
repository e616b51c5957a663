# Issue 36's measurements (docs/training-budget.md): eps-LSR and ACE-LSR at T_50, 5 MM seeds,
# fp32 pinned, on the default profile. The reference is this file as it is; a candidate is the
# same sweep with its settings added, e.g.
#   ace run experiments/studies/training_budget --set compute.channels_last=true
# Decisions are made on eval/val_pairs_pct_any (validation pairs) only.
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: training_budget
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2, 3, 4]
  overrides: ["compute.precision=fp32", "ace.update.mm_epochs=15"]
