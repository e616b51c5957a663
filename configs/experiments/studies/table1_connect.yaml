# The frameworks with Connect (C- and ACE-LSR) of Table I again, T_50, data seed 0, MM seeds 0-4,
# measured for the fourth selection study (docs/selection.md) with its rule,
# `--set roadmap.selection.connect_rule=lcc`, and with the default (cmax 10 everywhere, which the
# fifth study restored); eps-LSR beside them (its MM is theirs: one grid more a seed) for ACE's
# margin over it. fp32 pinned, so the numbers do not depend on which CPU resumes the sweep (bf16
# on AMX machines only); every rule's choice is in the grids' candidates.
# mm_epochs pinned at 15, the default this study ran with (8 since issue 36), so its runs keep their keys.
sweep:
  name: table1_connect
  profile: default
  frameworks: [eps-lsr, c-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2, 3, 4]
  overrides: [compute.precision=fp32, "ace.update.mm_epochs=15"]
