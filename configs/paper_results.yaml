# The ACE paper's published numbers (../shared/paper/ace-paper.tex.txt), box stacking, hard task.
# Table I: T_50, 3 MM seeds. The paper writes "mean and variance"; the second number is
# copied as printed (it may be a variance or a standard deviation: not stated).
# Keys are this project's metric names.
table1:
  task: box_stacking     # the runs of this task are compared with this table
  scored_by: planning   # open-loop planning scores (% any, ...); the ratio figure belongs to it
  ratio: 0.5
  frameworks:
    eps-lsr:
      eval/pct_trans: [60.5, 4.4]
      eval/pct_all: [49.1, 5.9]
      eval/pct_any: [49.6, 5.7]
    ab-lsr:
      augment/n_pairs: [1654, 9.0]
      augment/pct_pairs: [95.18, null]
      eval/pct_trans: [58.8, 5.7]
      eval/pct_all: [32.3, 19.2]
      eval/pct_any: [33.1, 19.2]
    a-lsr:
      augment/n_pairs: [15, 11.0]
      augment/pct_pairs: [100, null]
      eval/pct_trans: [64.0, 13.5]
      eval/pct_all: [56.5, 12.1]
      eval/pct_any: [56.8, 12.3]
    c-lsr:
      connect/n_edges: [479.2, 52.1]
      connect/pct_edges: [95.1, 0.4]
      eval/pct_trans: [87.7, 0.6]
      eval/pct_all: [57.1, 9.4]
      eval/pct_any: [63.0, 7.9]
    eb-lsr:
      explore/pct_valid: [7.8, 0.0]
      eval/pct_trans: [65.9, 0.2]
      eval/pct_all: [51.4, 5.7]
      eval/pct_any: [52.3, 5.3]
    e-lsr:
      explore/pct_valid: [97.7, 0.4]
      eval/pct_trans: [80.7, 2.0]
      eval/pct_all: [62.2, 3.0]
      eval/pct_any: [65.7, 3.1]
    ace-lsr:
      augment/n_pairs: [15, 11.0]
      augment/pct_pairs: [100, null]
      connect/n_edges: [401.0, 15.3]
      connect/pct_edges: [96.6, 1.0]
      explore/pct_valid: [97.1, 1.6]
      eval/pct_trans: [93.1, 1.9]
      eval/pct_all: [79.2, 4.2]
      eval/pct_any: [82.6, 4.0]

# The ratio figure (% any vs data ratio): only the values the text states. eps-LSR at T_30
# and T_40 follow from "improvements of about 45, 21, 33 points, reaching 51.5, 76.5, 82.6".
ratio_figure:
  eps-lsr: {0.3: 6.5, 0.4: 55.5, 0.5: 49.6, 1.0: 93.0}
  ace-lsr: {0.3: 51.5, 0.4: 76.5, 0.5: 82.6, 1.0: 94.0}
# Read off the paper's Fig. 5 by eye (+-2 pp), for the ratios the text gives no number for.
# The report compares with them like the stated values and the figure draws them with +-2 bars.
ratio_figure_read_off:
  eps-lsr: {0.6: 62.0, 0.75: 76.0, 0.8: 77.0}
  ace-lsr: {0.6: 85.0, 0.75: 90.0, 0.8: 94.0}

# The folding table (Sec. VI, real robot, F_50): successes out of 5 executions per goal fold, as %
# of trials (eps-LSR 0/5, 5/5, 0/5, 5/5, 1/5 = 11/25; ACE-LSR 4/5, 5/5, 3/5, 4/5, 4/5 = 20/25).
# One model each, 5 trials per fold: no spread. Our goal folds are those of sim/folding/task.py.
folding:
  task: folding
  scored_by: goals      # closed-loop success per goal fold
  ratio: 0.5
  frameworks:
    eps-lsr:
      exec/success_fold1: [0, null]
      exec/success_fold2: [100, null]
      exec/success_fold3: [0, null]
      exec/success_fold4: [100, null]
      exec/success_fold5: [20, null]
      exec/pct_success: [44, null]
    ace-lsr:
      exec/success_fold1: [80, null]
      exec/success_fold2: [100, null]
      exec/success_fold3: [60, null]
      exec/success_fold4: [80, null]
      exec/success_fold5: [80, null]
      exec/pct_success: [80, null]
