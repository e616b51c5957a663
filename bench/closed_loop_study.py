"""The fifth selection study: which label-free rule chooses w on the roadmaps with Connect's
shortcuts, judged by validation % any *and* closed-loop success on validation pairs, paired by
cell; the decision rule was written in docs/selection.md ("A fifth study") before the study ran.

    S="experiments/selection_study_connect --set dataset.seed=3 --set execution.pairs=validation"
    ace run $S --set roadmap.selection.connect_rule=lcc     # lcc:0.8 (the rule frozen by the fourth study)
    ace run $S --set roadmap.selection.connect_rule=null    # cmax:10 (chosen by this study: the default now)
    ace run $S --set roadmap.selection.connect_rule=lcc --set roadmap.selection.lcc_share=0.9   # lcc:0.9
    python bench/closed_loop_study.py

Only runs with ``execution.pairs: validation`` are read, and of their grids only the ``val_*``
fields: no test pair plays a part.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import pandas as pd

from ace_tasks.statistics import confidence_interval
from flows import tracking
from flows.sweep import NotRunHere, finished_cells

SUCCESS = "exec/pct_success"
KEEP = "lcc:0.8"
CANDIDATES = {  # candidate: the overrides that make it the rule of the grids with Connect's shortcuts
    "lcc:0.8": ["roadmap.selection.connect_rule=lcc"],
    "cmax:10": ["roadmap.selection.connect_rule=null"],
    "lcc:0.9": ["roadmap.selection.connect_rule=lcc", "roadmap.selection.lcc_share=0.9"],
}
MIN_GAIN_PP = 2.0  # a challenger's mean score must exceed the frozen rule's by more, its 95 % interval above 0
CELL = ["framework", "ratio", "seed"]


def validation_any_at_label_free(run_id: str, candidate: str) -> float:
    """Validation % any at the run's label-free w (its grid's ``val_pct_any``), checking that the
    grid chose the w that ``candidate`` picks."""
    with tempfile.TemporaryDirectory() as tmp:
        grid = json.loads(Path(tracking.client().download_artifacts(run_id, "lsr/w_grid.json", tmp)).read_text())
    w = grid["choices"]["label_free"]
    if candidate in grid.get("candidates", {}) and grid["candidates"][candidate] != w:
        raise SystemExit(f"run {run_id}: its label-free w {w} is not {candidate}'s pick "
                         f"{grid['candidates'][candidate]}: was it run with that candidate's overrides?")
    rows = {r["w"]: r for r in grid["rows"] if "skipped" not in r}
    return float(rows[w]["val_pct_any"]) if w is not None else 0.0


def cells_of(sweep_name: str, base: list[str], candidate: str) -> pd.DataFrame:
    """(framework, ratio, seed, val_pct_any, exec success, score) of the sweep's cells run with the candidate."""
    try:
        df = finished_cells(sweep_name, [*base, "execution.pairs=validation", *CANDIDATES[candidate]])
    except NotRunHere as e:
        raise SystemExit(str(e)) from None
    df = df[[*CELL, "run_id", SUCCESS]].rename(columns={SUCCESS: "success"}).copy()
    df["val_pct_any"] = [validation_any_at_label_free(r, candidate) for r in df["run_id"]]
    df["score"] = (df["val_pct_any"] + df["success"]) / 2
    return df.drop(columns="run_id")


def decide(scores: pd.DataFrame, keep: str = KEEP) -> tuple[str, list[str]]:
    """The written rule over a table of per-cell scores (one column per candidate, rows paired by cell):
    ``keep`` stays unless a challenger's mean is higher by more than MIN_GAIN_PP with the 95 % interval
    of the paired difference above 0; of several, the highest mean. Returns (winner, one line each)."""
    lines, passed = [], []
    for cand in [c for c in scores.columns if c != keep]:
        diff = scores[cand] - scores[keep]
        mean, hw = float(diff.mean()), confidence_interval(float(diff.std()), len(diff))
        ok = bool(mean > MIN_GAIN_PP and mean - hw > 0)
        passed += [cand] if ok else []
        lines.append(f"{cand} - {keep}: {mean:+.1f} pp, 95 % CI [{mean - hw:+.1f}, {mean + hw:+.1f}] over "
                     f"{len(diff)} cells: {'passes' if ok else 'does not pass'}")
    winner = max(passed, key=lambda c: float(scores[c].mean())) if passed else keep
    return winner, lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sweep", default="selection_study_connect")
    ap.add_argument("--set", dest="base", action="append", default=None, metavar="KEY=VALUE",
                    help="the overrides every candidate's run shares (default: dataset.seed=3)")
    args = ap.parse_args()
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one grid a run: no bars
    base = args.base if args.base is not None else ["dataset.seed=3"]
    by = {c: cells_of(args.sweep, base, c) for c in CANDIDATES}
    table = by[KEEP][CELL]
    for cand, df in by.items():
        table = table.merge(df.rename(columns={k: f"{cand} {k}" for k in ("val_pct_any", "success", "score")}),
                            on=CELL)
    print(f"{args.sweep} ({', '.join(base)}), validation pairs only; {len(table)} cells\n")
    print("| framework | seed | " + " | ".join(f"{c} % any / success / score" for c in CANDIDATES) + " |")
    print("|---|---|" + "---|" * len(CANDIDATES))
    for _, r in table.sort_values(["framework", "seed"]).iterrows():
        print(f"| {r['framework']} | {r['seed']} | " + " | ".join(
            f"{r[f'{c} val_pct_any']:.1f} / {r[f'{c} success']:.1f} / {r[f'{c} score']:.1f}"
            for c in CANDIDATES) + " |")
    print("| **mean** | | " + " | ".join(
        f"{table[f'{c} val_pct_any'].mean():.1f} / {table[f'{c} success'].mean():.1f} / "
        f"{table[f'{c} score'].mean():.1f}" for c in CANDIDATES) + " |\n")
    scores = table[[f"{c} score" for c in CANDIDATES]].rename(columns=lambda k: k.removesuffix(" score"))
    winner, lines = decide(scores)
    print("\n".join(lines))
    print(f"\nBy the rule (the frozen {KEEP} stays unless beaten by > {MIN_GAIN_PP:g} pp with the interval above 0): "
          f"**{winner}**.")


if __name__ == "__main__":
    main()
