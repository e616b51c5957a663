"""The selection studies judged by validation % any *and* closed-loop success on validation pairs,
paired by cell, each under the decision rule written in docs/selection.md before it ran:

- ``connect_rule`` ("A fifth study"): which label-free rule chooses w on the roadmaps with Connect's
  shortcuts;
- ``reliability_factor`` ("A sixth study"): Connect's match radius (and Augment's LPM-R check),
  ``ace.lpm.reliability_factor`` x epsilon.

    S="experiments/studies/selection_study_connect --set dataset.seed=3 --set execution.pairs=validation"
    ace run $S --set roadmap.selection.connect_rule=lcc     # lcc:0.8 (the rule frozen by the fourth study)
    ace run $S --set roadmap.selection.connect_rule=null    # cmax:10 (chosen by this study: the default now)
    ace run $S --set roadmap.selection.connect_rule=lcc --set roadmap.selection.lcc_share=0.9   # lcc:0.9
    python bench/studies/selection_closed_loop.py

    for f in 1.0 0.75 0.5; do ace run $S --set ace.lpm.reliability_factor=$f; done
    python bench/studies/selection_closed_loop.py --study reliability_factor
    # its replication: table1_connect's C- and ACE-LSR cells (data seed 0)
    for f in 1.0 0.5; do ace run experiments/studies/table1_connect --set execution.pairs=validation \
        --set ace.lpm.reliability_factor=$f; done
    python bench/studies/selection_closed_loop.py --study reliability_factor --sweep table1_connect \
        --set dataset.seed=0 --candidates 1.0 0.5

Only runs with ``execution.pairs: validation`` are read, and of their grids only the ``val_*``
fields: no test pair plays a part.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import pandas as pd

from ace_tasks.statistics import MIN_GAIN_PP, paired_gain
from flows import tracking
from flows.sweep_plan import NotRunHere, finished_cells

SUCCESS = "exec/pct_success"
CELL = ["framework", "ratio", "seed"]
FAILS = ("val_pct_fail_ends", "val_pct_fail_no_path", "val_pct_fail_edges")  # informational, at the label-free w
CONNECTED = ("c-lsr", "ace-lsr")  # the frameworks a study of Connect reads (eps-LSR cells of a sweep are left out)


class Study(NamedTuple):
    keep: str  # the frozen candidate
    candidates: dict[str, list[str]]  # candidate: the overrides that make it
    doc: str  # its section in docs/selection.md


STUDIES = {
    "connect_rule": Study("lcc:0.8", {
        "lcc:0.8": ["roadmap.selection.connect_rule=lcc"],
        "cmax:10": ["roadmap.selection.connect_rule=null"],
        "lcc:0.9": ["roadmap.selection.connect_rule=lcc", "roadmap.selection.lcc_share=0.9"],
    }, "A fifth study"),
    "reliability_factor": Study("1.0", {  # 1.0: the frozen factor when the study ran (0.5 since, by it)
        f: [f"ace.lpm.reliability_factor={f}"] for f in ("1.0", "0.75", "0.5")
    }, "A sixth study"),
}


def grid_at_label_free(run_id: str, candidate: str) -> dict:
    """The run's grid row at its label-free w (``val_*`` fields only read), checking that the grid chose
    the w that ``candidate`` picks where the candidate is one of the grid's rules."""
    with tempfile.TemporaryDirectory() as tmp:
        grid = json.loads(Path(tracking.client().download_artifacts(run_id, "lsr/w_grid.json", tmp)).read_text())
    w = grid["choices"]["label_free"]
    if candidate in grid.get("candidates", {}) and grid["candidates"][candidate] != w:
        raise SystemExit(f"run {run_id}: its label-free w {w} is not {candidate}'s pick "
                         f"{grid['candidates'][candidate]}: was it run with that candidate's overrides?")
    if w is None:
        return {"val_pct_any": 0.0}
    return next(r for r in grid["rows"] if r["w"] == w and "skipped" not in r)


def cells_of(sweep_name: str, base: Sequence[str], study: Study, candidate: str) -> pd.DataFrame:
    """(framework, ratio, seed, val_pct_any, success, score, informational fields) of the sweep's
    C- and ACE-LSR cells run with the candidate."""
    try:
        df = finished_cells(sweep_name, [*base, "execution.pairs=validation", *study.candidates[candidate]])
    except NotRunHere as e:
        raise SystemExit(str(e)) from None
    df = df[df["framework"].isin(CONNECTED)]
    out = df.reindex(columns=[*CELL, "connect/n_edges", "connect/pct_edges"])  # no shortcut anywhere: no % edges
    out["success"] = df[SUCCESS]
    rows = [grid_at_label_free(r, candidate) for r in df["run_id"]]
    for key in ("val_pct_any", *FAILS):
        out[key] = [float(r.get(key, float("nan"))) for r in rows]
    out["score"] = (out["val_pct_any"] + out["success"]) / 2
    return out


def decide(scores: pd.DataFrame, keep: str) -> tuple[str, list[str]]:
    """The written rule over a table of per-cell scores (one column per candidate, rows paired by cell):
    ``keep`` stays unless a challenger's mean is higher by more than MIN_GAIN_PP with the 95 % interval
    of the paired difference above 0; of several, the highest mean. Returns (winner, one line each)."""
    lines, passed = [], []
    for cand in [c for c in scores.columns if c != keep]:
        ok, mean, low, high = paired_gain(scores[cand] - scores[keep])
        passed += [cand] if ok else []
        lines.append(f"{cand} - {keep}: {mean:+.1f} pp, 95 % CI [{low:+.1f}, {high:+.1f}] over "
                     f"{len(scores)} cells: {'passes' if ok else 'does not pass'}")
    winner = max(passed, key=lambda c: float(scores[c].mean())) if passed else keep
    return winner, lines


def paired_table(by: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """One row per cell found for every candidate, each candidate's fields prefixed with its name."""
    table = next(iter(by.values()))[CELL]
    for cand, df in by.items():
        table = table.merge(df.rename(columns={k: f"{cand} {k}" for k in df.columns if k not in CELL}), on=CELL)
    return table.sort_values(["framework", "seed"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--study", choices=sorted(STUDIES), default="connect_rule")
    ap.add_argument("--sweep", default="selection_study_connect")
    ap.add_argument("--set", dest="base", action="append", default=None, metavar="KEY=VALUE",
                    help="the overrides every candidate's run shares (default: dataset.seed=3)")
    ap.add_argument("--candidates", nargs="+", metavar="NAME",
                    help="the candidates read (default: all of the study's; the frozen one always)")
    ap.add_argument("--keep", metavar="NAME", help="the candidate that stays unless beaten (default: the one frozen "
                    "when the study was written; the seventh study, on the epsilon method, keeps 0.5)")
    args = ap.parse_args()
    study = STUDIES[args.study]
    if args.keep is not None:
        if args.keep not in study.candidates:
            ap.error(f"--keep: {args.keep!r} is not among {args.study}'s {sorted(study.candidates)}")
        study = study._replace(keep=args.keep)
    names = [study.keep, *[c for c in (args.candidates or study.candidates) if c != study.keep]]
    if unknown := sorted(set(names) - set(study.candidates)):
        ap.error(f"--candidates: {unknown} are not among {args.study}'s {sorted(study.candidates)}")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one grid a run: no bars
    base = args.base if args.base is not None else ["dataset.seed=3"]
    table = paired_table({c: cells_of(args.sweep, base, study, c) for c in names})
    print(f"{args.study} ({study.doc}): {args.sweep} ({', '.join(base)}), validation pairs only; "
          f"{len(table)} cells\n")
    print("| framework | seed | " + " | ".join(f"{c}: % any / success / score" for c in names) + " |")
    print("|---|---|" + "---|" * len(names))
    for _, r in table.iterrows():
        print(f"| {r['framework']} | {r['seed']} | " + " | ".join(
            f"{r[f'{c} val_pct_any']:.1f} / {r[f'{c} success']:.1f} / {r[f'{c} score']:.1f}" for c in names) + " |")
    print("| **mean** | | " + " | ".join(
        f"{table[f'{c} val_pct_any'].mean():.1f} / {table[f'{c} success'].mean():.1f} / "
        f"{table[f'{c} score'].mean():.1f}" for c in names) + " |\n")
    print("Informational, means over the cells:\n\n| candidate | # shortcuts | % shortcuts right | fail: wrong node | "
          "fail: no plan | fail: wrong edge |\n|---|---|---|---|---|---|")
    for c in names:
        print(f"| {c} | {table[f'{c} connect/n_edges'].mean():.0f} | {table[f'{c} connect/pct_edges'].mean():.1f} | "
              + " | ".join(f"{table[f'{c} {k}'].mean():.1f}" for k in FAILS) + " |")
    scores = table[[f"{c} score" for c in names]].rename(columns=lambda k: k.removesuffix(" score"))
    winner, lines = decide(scores, study.keep)
    print("\n" + "\n".join(lines))
    print(f"\nBy the rule on these cells (the frozen {study.keep} stays unless beaten by > {MIN_GAIN_PP:g} pp "
          f"with the interval above 0): **{winner}**.")


if __name__ == "__main__":
    main()
