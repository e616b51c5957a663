"""When to replan: closed-loop success of ``execution.replan`` every_step against on_deviation on
the validation pairs of a sweep's cells, paired by cell, and the decision rule written in
docs/results.md ("Pre-registered: when to replan") before the study ran.

    ace run experiments/table1_5seeds --set execution.pairs=validation --set execution.replan=every_step
    ace run experiments/table1_5seeds --set execution.pairs=validation --set execution.replan=on_deviation
    python bench/replan_study.py table1_5seeds

Only runs with ``execution.pairs: validation`` are read: no test pair plays a part.
"""

from __future__ import annotations

import argparse

import pandas as pd

from ace_tasks.closed_loop import REPLAN
from ace_tasks.statistics import confidence_interval
from configs.loader import load_sweep
from flows import report
from flows.sweep import parent_run

METRIC = "exec/pct_success"
MIN_GAIN_PP = 2.0  # on_deviation needs a mean paired gain above this, with its 95 % interval above 0


def success_by_cell(sweep_name: str, replan: str) -> pd.DataFrame:
    """(framework, ratio, seed, exec/pct_success) of the sweep's cells run with this policy on validation pairs."""
    sweep, cells = load_sweep(sweep_name, ["execution.pairs=validation", f"execution.replan={replan}"])
    parent = parent_run(sweep, cells)
    if parent is None:
        raise SystemExit(f"{sweep_name} with execution.replan={replan} on validation pairs has not run here: "
                         f"ace run experiments/{sweep_name} --set execution.pairs=validation "
                         f"--set execution.replan={replan}")
    df = report.collect_runs(cells[0].mlflow.experiment, parent_run_id=parent)
    return df[["framework", "ratio", "seed", METRIC]].rename(columns={METRIC: replan})


def decide(df: pd.DataFrame) -> tuple[bool, str]:
    """Apply the rule to a paired table (columns every_step, on_deviation): adopt on_deviation?"""
    every, keep = REPLAN
    gain = df[keep] - df[every]
    mean, n = float(gain.mean()), len(gain)
    hw = confidence_interval(float(gain.std()), n)
    adopt = bool(mean > MIN_GAIN_PP and mean - hw > 0)
    return adopt, (f"{n} cells: mean paired gain of {keep} {mean:+.1f} pp, 95 % CI [{mean - hw:+.1f}, "
                   f"{mean + hw:+.1f}]; rule (gain > {MIN_GAIN_PP:g} pp and the interval above 0): "
                   f"**{keep if adopt else every}** {'becomes' if adopt else 'stays'} the default.")


def study(sweep_name: str) -> pd.DataFrame:
    """One row per cell: its success with either policy and the gain."""
    every, keep = REPLAN
    df = success_by_cell(sweep_name, every).merge(success_by_cell(sweep_name, keep), on=["framework", "ratio", "seed"])
    df["gain"] = df[keep] - df[every]
    return df


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", nargs="?", default="table1_5seeds",
                    help="the sweep whose cells were run on validation pairs")
    args = ap.parse_args()
    df = study(args.sweep)
    every, keep = REPLAN
    per = df.groupby("framework", sort=False)[[every, keep, "gain"]].agg(["mean", "std"])
    print(f"closed-loop success on validation pairs ({args.sweep}), mean ± std over seeds:\n")
    print(f"| framework | {every} | {keep} | gain (pp) |")
    print("|---|---|---|---|")
    for fw, row in per.iterrows():
        print(f"| {fw} | {row[(every, 'mean')]:.1f} ± {row[(every, 'std')]:.1f} | "
              f"{row[(keep, 'mean')]:.1f} ± {row[(keep, 'std')]:.1f} | {row[('gain', 'mean')]:+.1f} |")
    print(f"| all | {df[every].mean():.1f} | {df[keep].mean():.1f} | {df['gain'].mean():+.1f} |\n")
    print(decide(df)[1])


if __name__ == "__main__":
    main()
