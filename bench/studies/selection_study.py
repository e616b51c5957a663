"""The selection study: which label-free rule (and constant) chooses w best, on validation pairs only.

Reads the ``w_grid.json`` of every child run of the latest ``selection_study`` and
``selection_study_v2`` sweeps (or the sweeps named with ``--sweeps``) and applies the decision
rule written in docs/selection.md before the study ran: per cell, a candidate's gap is the
best validation % any of the grid minus the validation % any at the w it picks; the
candidate with the smallest mean gap over all cells wins (ties within 0.5 pp: the earlier
rule in cmax, lcc, heldout, hdbscan order, then the first constant). Only ``val_*`` fields
are read: the test pairs play no part.

    ace run experiments/studies/selection_study
    ace run experiments/studies/selection_study_v2
    python bench/studies/selection_study.py [--out docs/selection-study.md]
    python bench/studies/selection_study.py --sweeps selection_study_connect --keep cmax:10 \
        --among cmax:10 cmax-base:10 --margin 1.0      # the third study (docs/selection.md)
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from ace_tasks import selection
from flows import tracking

RULE_ORDER = ("cmax", "cmax-base", "lcc", "lcc-base", "heldout", "hdbscan")
TIE_PP = 0.5
METHOD_TIE_PP = 2.0


def latest_sweep_children(name: str) -> list[tuple[dict[str, str], dict]]:
    """(tags, w_grid.json) of every finished child run of the latest finished sweep called ``name``."""
    c = tracking.client()
    exps = [e.experiment_id for e in c.search_experiments()]
    runs = c.search_runs(exps, f"tags.`ace.sweep` = '{name}' and attributes.status = 'FINISHED'",
                         order_by=["attributes.start_time DESC"], max_results=500)
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]  # the cells carry the tag too
    if not parents:
        raise SystemExit(f"no finished sweep {name!r} at {c.tracking_uri}: run `ace run experiments/{name}`")
    parent = parents[0]
    kids = c.search_runs([parent.info.experiment_id],
                         f"tags.mlflow.parentRunId = '{parent.info.run_id}' and attributes.status = 'FINISHED'",
                         max_results=1000)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for run in kids:
            path = c.download_artifacts(run.info.run_id, "lsr/w_grid.json", tmp)
            out.append((run.data.tags, json.loads(Path(path).read_text())))
    return out


def validation_view(grid: dict) -> tuple[dict[str, float | None], dict[float, float]]:
    """(the candidates' picks, {w: validation % any}): the only parts of a grid the study reads."""
    rows = {r["w"]: r["val_pct_any"] for r in grid["rows"] if "skipped" not in r and "val_pct_any" in r}
    return grid["candidates"], rows


def gaps(cells: list[tuple[dict[str, str], dict]]) -> dict[str, list[float]]:
    """{candidate: [gap per cell]} in pp (best validation % any minus the candidate's)."""
    out: dict[str, list[float]] = {}
    for _, grid in cells:
        picks, val = validation_view(grid)
        best = max(val.values())
        for cand, w in picks.items():
            out.setdefault(cand, []).append(best - (val[w] if w is not None else 0.0))
    return out


def choose(mean_gap: dict[str, float]) -> str:
    """The decision rule: the smallest mean gap; ties (within TIE_PP) by rule order, then constant order."""
    smallest = min(mean_gap.values())
    tied = [c for c, g in mean_gap.items() if g <= smallest + TIE_PP]

    def order(cand: str) -> tuple[int, int]:
        rule, const = cand.split(":")
        base_rule = rule.removesuffix("-base")
        return RULE_ORDER.index(rule), [f"{c:g}" for c in selection.CANDIDATES[base_rule]].index(const)

    return min(tied, key=order)


def decide(mean_gap: dict[str, float], keep: str | None = None, among: list[str] | None = None,
           margin: float = 1.0) -> str:
    """The written decision rule over the candidates' mean gaps: :func:`choose` among ``among`` (all
    if None); the frozen ``keep`` stays unless the winner's mean gap is lower by more than ``margin``."""
    missing = sorted({*(among or ()), *([keep] if keep else [])} - set(mean_gap))
    if missing:
        raise SystemExit(f"candidates not in these grids: {', '.join(missing)}")
    winner = choose({c: g for c, g in mean_gap.items() if not among or c in among})
    if keep and mean_gap[winner] > mean_gap[keep] - margin:
        return keep  # not beaten by more than the margin: the frozen rule stays
    return winner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweeps", nargs="+", default=["selection_study", "selection_study_v2"])
    ap.add_argument("--out", help="also write the Markdown tables to this file")
    ap.add_argument("--keep", help="the frozen candidate (the second study's rule: it stays unless beaten by --margin)")
    ap.add_argument("--margin", type=float, default=1.0, help="pp by which a candidate must beat --keep")
    ap.add_argument("--among", nargs="+", help="only these candidates compete (the others are printed for information)")
    args = ap.parse_args()
    by_sweep = {name: latest_sweep_children(name) for name in args.sweeps}
    cells = [cell for kids in by_sweep.values() for cell in kids]
    all_gaps = gaps(cells)
    mean_gap = {c: statistics.fmean(g) for c, g in all_gaps.items()}
    winner = decide(mean_gap, args.keep, args.among, args.margin)
    lines = [f"{len(cells)} cells ({', '.join(f'{n}: {len(k)}' for n, k in by_sweep.items())}); "
             "validation pairs only.", "",
             "| candidate | mean gap (pp) | max gap | " + " | ".join(f"{n} mean gap" for n in by_sweep) + " |",
             "|---" * (3 + len(by_sweep)) + "|"]
    per_sweep = {n: gaps(k) for n, k in by_sweep.items()}
    for cand in sorted(mean_gap, key=mean_gap.get):
        lines.append(f"| {cand} | {mean_gap[cand]:.1f} | {max(all_gaps[cand]):.1f} | "
                     + " | ".join(f"{statistics.fmean(per_sweep[n][cand]):.1f}" for n in by_sweep) + " |")
    keep = f"; the frozen {args.keep} stays unless beaten by more than {args.margin:g} pp" if args.keep else ""
    keep += f"; competing: {', '.join(args.among)}" if args.among else ""
    lines += ["", f"Chosen by the decision rule{keep}: **{winner}** (mean gap {mean_gap[winner]:.1f} pp).", ""]
    per_fw: dict[str, dict[str, list[float]]] = {}
    for tags, grid in cells:
        picks, val = validation_view(grid)
        for cand in {winner, args.keep or winner}:
            at = val[picks[cand]] if picks.get(cand) is not None else 0.0
            per_fw.setdefault(cand, {}).setdefault(tags.get("framework", "?"), []).append(max(val.values()) - at)
    for cand, fws in per_fw.items():
        lines.append(f"Mean gap per framework, {cand}: "
                     + ", ".join(f"{fw} {statistics.fmean(g):.1f}" for fw, g in sorted(fws.items())) + ".")
    lines.append("")
    lines += ["| sweep | framework | seed | best validation % any | at the chosen rule's w |", "|---" * 5 + "|"]
    method_means = {}
    for name, kids in by_sweep.items():
        chosen = []
        for tags, grid in sorted(kids, key=lambda k: (k[0].get("framework", ""), k[0].get("seed", ""))):
            picks, val = validation_view(grid)
            at = val[picks[winner]] if picks[winner] is not None else 0.0
            chosen.append(at)
            lines.append(f"| {name} | {tags.get('framework')} | {tags.get('seed')} | {max(val.values()):.1f} | "
                         f"{at:.1f} |")
        method_means[name] = statistics.fmean(chosen)
    lines += ["", "Mean validation % any at the chosen rule: "
              + ", ".join(f"{n} {m:.1f}" for n, m in method_means.items()) + "."]
    if len(method_means) == 2:
        (a, ma), (b, mb) = method_means.items()
        pick = b if mb > ma + METHOD_TIE_PP else a
        lines.append(f"Default method by the decision rule (the first unless the second is > {METHOD_TIE_PP:g} pp "
                     f"higher): **{pick}**.")
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
