"""A closed-loop execution setting, its baseline against its challenger, by closed-loop success on
the validation pairs of a sweep's cells, paired by cell, under the decision rule written in
docs/studies/07-closed-loop-box-stacking.md before each study ran (a mean paired gain above 2 pp
with its 95 % interval above 0 adopts the challenger):

- ``replan`` ("Pre-registered: when to replan"): ``every_step`` against ``on_deviation``;
- ``at_goal`` ("Pre-registered: when the robot is at the goal"): ``node`` against ``latent``;
- ``replan`` again ("Pre-registered: carry the plan to its end"): ``on_deviation`` against
  ``at_end`` (``--versus on_deviation at_end``).

    ace run experiments/table1_5seeds --set execution.pairs=validation --set execution.replan=every_step
    ace run experiments/table1_5seeds --set execution.pairs=validation --set execution.replan=on_deviation
    python bench/studies/closed_loop_execution.py table1_5seeds

    S="experiments/studies/selection_study_connect --set dataset.seed=3 --set execution.pairs=validation"
    ace run $S --set execution.at_goal=node; ace run $S --set execution.at_goal=latent
    python bench/studies/closed_loop_execution.py selection_study_connect --setting at_goal --set dataset.seed=3
    python bench/studies/closed_loop_execution.py selection_study_connect --versus on_deviation at_end \
        --set dataset.seed=3

Only runs with ``execution.pairs: validation`` are read: no test pair plays a part.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import pandas as pd

from ace_tasks.closed_loop import AT_GOAL, REPLAN
from ace_tasks.statistics import MIN_GAIN_PP, paired_gain
from flows.sweep_plan import NotRunHere, finished_cells

METRIC = "exec/pct_success"
SETTINGS = {"replan": REPLAN, "at_goal": AT_GOAL}  # setting: the values it takes
FIRST_STUDY = {"replan": ("every_step", "on_deviation"), "at_goal": ("node", "latent")}  # (baseline, challenger)


def success_by_cell(sweep_name: str, setting: str, value: str, base: Sequence[str] = ()) -> pd.DataFrame:
    """(framework, ratio, seed, exec/pct_success) of the sweep's cells run with this value on validation pairs."""
    try:
        df = finished_cells(sweep_name, [*base, "execution.pairs=validation", f"execution.{setting}={value}"])
    except NotRunHere as e:
        raise SystemExit(str(e)) from None
    return df[["framework", "ratio", "seed", METRIC]].rename(columns={METRIC: value})


def decide(df: pd.DataFrame, baseline: str, challenger: str) -> tuple[bool, str]:
    """Apply the rule to a paired table (a column for the baseline and one for the challenger): adopt it?"""
    adopt, mean, low, high = paired_gain(df[challenger] - df[baseline])
    return adopt, (f"{len(df)} cells: mean paired gain of {challenger} {mean:+.1f} pp, 95 % CI [{low:+.1f}, "
                   f"{high:+.1f}]; rule (gain > {MIN_GAIN_PP:g} pp and the interval above 0): "
                   f"**{challenger if adopt else baseline}** {'becomes' if adopt else 'stays'} the default.")


def study(sweep_name: str, setting: str, baseline: str, challenger: str, base: Sequence[str] = ()) -> pd.DataFrame:
    """One row per cell: its success with either value and the gain."""
    df = success_by_cell(sweep_name, setting, baseline, base).merge(
        success_by_cell(sweep_name, setting, challenger, base), on=["framework", "ratio", "seed"])
    df["gain"] = df[challenger] - df[baseline]
    return df


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", nargs="?", default="table1_5seeds",
                    help="the sweep whose cells were run on validation pairs")
    ap.add_argument("--setting", choices=sorted(SETTINGS), default="replan")
    ap.add_argument("--versus", nargs=2, metavar=("BASELINE", "CHALLENGER"),
                    help="the two values compared (default: the setting's first study)")
    ap.add_argument("--set", dest="base", action="append", default=[], metavar="KEY=VALUE",
                    help="overrides every run of the study shares (e.g. dataset.seed=3)")
    args = ap.parse_args()
    baseline, challenger = args.versus or FIRST_STUDY[args.setting]
    if not {baseline, challenger} <= set(SETTINGS[args.setting]) or baseline == challenger:
        ap.error(f"--versus: two different values of execution.{args.setting} {SETTINGS[args.setting]}")
    df = study(args.sweep, args.setting, baseline, challenger, args.base)
    per = df.groupby("framework", sort=False)[[baseline, challenger, "gain"]].agg(["mean", "std"])
    print(f"closed-loop success on validation pairs ({args.sweep}{''.join(f', {b}' for b in args.base)}), "
          "mean ± std over seeds:\n")
    print(f"| framework | {baseline} | {challenger} | gain (pp) |")
    print("|---|---|---|---|")
    for fw, row in per.iterrows():
        print(f"| {fw} | {row[(baseline, 'mean')]:.1f} ± {row[(baseline, 'std')]:.1f} | "
              f"{row[(challenger, 'mean')]:.1f} ± {row[(challenger, 'std')]:.1f} | {row[('gain', 'mean')]:+.1f} |")
    print(f"| all | {df[baseline].mean():.1f} | {df[challenger].mean():.1f} | {df['gain'].mean():+.1f} |\n")
    print(decide(df, baseline, challenger)[1])


if __name__ == "__main__":
    main()
