# Issue 36's memory check (docs/performance.md, section 8): eps- and ACE-LSR on the default data with
# tiny trainings, so that a cold run (about 7 minutes on 2 cores) computes every kind of step;
# peak memory by python bench/bench_sweep.py studies/memory_trim --home A_FRESH_HOME
sweep:
  name: memory_trim
  profile: default
  frameworks: [eps-lsr, ace-lsr]
  ratios: [0.5]
  seeds: [0, 1, 2, 3]
  overrides: [compute.precision=fp32, vae.max_epochs=2, vae.min_epochs=2, vae.steps_reference_pairs=128, ace.update.mm_epochs=1, ace.sm.epochs=2, ace.lpm.epochs=5, execution.n_pairs=20]
