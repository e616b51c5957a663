# The accuracy guard of bf16 mixed precision (docs/performance.md, "Precision"): eps-LSR and
# ACE-LSR at T_50, seeds 0-2, run once per precision on the same data:
#   ace run experiments/studies/precision_guard --set compute.precision=fp32
#   ace run experiments/studies/precision_guard --set compute.precision=bf16
#   python bench/studies/precision_guard.py      # the paired differences and the rule's verdict
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: precision_guard
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2]
  overrides: ["ace.update.mm_epochs=15"]
