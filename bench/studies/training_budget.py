"""Issue 36's decision on less training (docs/training-budget.md): applies the rule written there
to the runs of ``configs/experiments/studies/training_budget.yaml`` and each candidate's overrides.

For each candidate and framework (eps-LSR, ACE-LSR): the paired difference per seed of
``eval/val_pairs_pct_any`` (the validation pairs: what decides), the rule's verdict
(``ace_tasks.statistics.paired_loss_within``: mean at least -2.0 pp), then the test pairs'
``eval/pct_any`` (read afterwards: the check) and the MM's training time against the reference.
A candidate whose sweep has not finished is listed with the command that runs it.

    ACE_HOME=/work/ace36 python bench/studies/training_budget.py            # every candidate
    ACE_HOME=/work/ace36 python bench/studies/training_budget.py 0 1        # some of them
    ACE_HOME=/work/ace36 python bench/studies/training_budget.py together   # the passed ones, measured together
    ACE_HOME=/work/ace36 python bench/studies/training_budget.py 4 --reference \\
        bench/studies/training_budget_reference.csv

``--reference`` pairs the candidates with a recorded reference (a CSV of ``framework, seed`` and the
metrics above, as docs/training-budget.md wrote them down) instead of this home's reference runs:
for a home that never ran the reference, or lost it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

SWEEP = "training_budget"
CHANNELS_LAST = ["compute.channels_last=true"]
# Candidate 0 failed the rule (docs/training-budget.md), so, as the rule says, 1-4 are measured
# without its channels-last step.
CANDIDATES: dict[int, tuple[str, list[str]]] = {  # docs/training-budget.md, in its order
    0: ("channels-last fp32 step", CHANNELS_LAST),
    1: ("update_mm 15 -> 8 epochs", ["ace.update.mm_epochs=8"]),
    2: ("MM epochs 60/45 -> 40/30", ["vae.max_epochs=40", "vae.min_epochs=30", "vae.beta_max_epoch=27",
                                     "vae.lr_schedule=[[0, 0.001], [27, 0.0001]]"]),
    3: ("steps per epoch: 2500 -> 1500 reference pairs", ["vae.steps_reference_pairs=1500"]),
    4: ("first conv 32 -> 16 channels", ["vae.base_channels=16"]),
}
FRAMEWORKS = ("eps-lsr", "ace-lsr")
DECIDES, CHECK, SECONDS = "eval/val_pairs_pct_any", "eval/pct_any", "mm/train_seconds"
SEEDS = 5  # the rule's seeds (0-4)


def paired(reference, candidate, framework: str, metric: str):
    """The candidate minus the reference, per seed both ran (a pandas Series indexed by seed)."""
    ref = reference[reference["framework"] == framework].set_index("seed")[metric]
    cand = candidate[candidate["framework"] == framework].set_index("seed")[metric]
    both = ref.index.intersection(cand.index)
    return (cand[both] - ref[both]).dropna()


def verdicts(reference, candidate) -> list[dict]:
    """Per framework: the rule on the validation pairs, then the check on the test pairs."""
    from ace_tasks.statistics import paired_loss_within

    out = []
    for fw in FRAMEWORKS:
        val, test = paired(reference, candidate, fw, DECIDES), paired(reference, candidate, fw, CHECK)
        row: dict = {"framework": fw, "seeds": len(val)}
        if not val.empty:
            row["ok"], row["mean"], row["low"], row["high"] = paired_loss_within(val)
        if not test.empty:
            row["test_ok"], row["test_mean"], row["test_low"], row["test_high"] = paired_loss_within(test)
        row["seconds"] = seconds_ratio(reference, candidate, fw)
        out.append(row)
    return out


def passes(rows: list[dict]) -> bool:
    """The rule's whole verdict: both frameworks pass with every seed, and the test pairs agree."""
    return len(rows) == len(FRAMEWORKS) and all(r["seeds"] >= SEEDS and r.get("ok") and r.get("test_ok")
                                                  for r in rows)


def recorded_reference(path: Path):
    """A reference written down (``framework``, ``seed`` and the metrics), as finished cells' rows."""
    import pandas as pd

    table = pd.read_csv(path, comment="#")
    missing = {"framework", "seed", DECIDES, CHECK} - set(table.columns)
    if missing:
        raise SystemExit(f"{path}: no column {', '.join(sorted(missing))} (needs framework, seed, {DECIDES}, {CHECK})")
    return table


def combination_overrides(candidates: dict[int, tuple[str, list[str]]] | None = None, reference=None) -> list[str]:
    """The overrides of every single candidate that passed (the set measured together next)."""
    from flows.sweep_plan import NotRunHere, finished_cells

    reference = finished_cells(SWEEP, []) if reference is None else reference
    out: list[str] = []
    for _, overrides in (candidates or CANDIDATES).values():
        try:
            candidate = finished_cells(SWEEP, overrides)
        except NotRunHere:
            continue
        if not candidate.empty and passes(verdicts(reference, candidate)):
            out += overrides
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("candidates", nargs="*", default=[str(c) for c in sorted(CANDIDATES)],
                    help="candidate numbers, or 'together': the passed ones measured together")
    ap.add_argument("--reference", type=Path, help="a recorded reference (CSV) instead of this home's runs")
    args = ap.parse_args()
    from ace_tasks.statistics import MAX_LOSS_PP
    from flows.sweep_plan import NotRunHere, finished_cells

    reference = recorded_reference(args.reference) if args.reference else finished_cells(SWEEP, [])
    where = f"recorded in {args.reference}" if args.reference else "finished here"
    print(f"reference: {SWEEP}, {len(reference)} cells {where}; rule: paired mean of {DECIDES} >= -{MAX_LOSS_PP} pp "
          "for each framework")
    print("| candidate | framework | seeds | validation % any: candidate - reference, mean [95 % CI] | rule "
          "| test % any: mean difference [95 % CI] | check | MM seconds: candidate / reference |")
    print("|---|---|---|---|---|---|---|---|")
    for number in args.candidates:
        if number == "together":
            name, overrides = "the passed ones together", combination_overrides(reference=reference)
            if not overrides:
                print(f"| {name} | - | 0 | no candidate passed: nothing to measure together | | | | |")
                continue
            name += f" ({' '.join(overrides)})"
        else:
            name, overrides = CANDIDATES[int(number)]
            name = f"{number}: {name}"
        try:
            candidate = finished_cells(SWEEP, overrides)
        except NotRunHere as err:
            print(f"| {name} | - | 0 | not run yet: {err} | | | | |")
            continue
        if candidate.empty:
            print(f"| {name} | - | 0 | no cell finished yet | | | | |")
            continue
        for r in verdicts(reference, candidate):
            if not r["seeds"]:
                print(f"| {name} | {r['framework']} | 0 | no seed finished in both | | | | |")
                continue
            verdict = ("pass" if r["ok"] else "FAIL") + ("" if r["seeds"] >= SEEDS else
                                                          f" (provisional: {r['seeds']} seeds)")
            check = "- | -"
            if "test_ok" in r:
                check = (f"{r['test_mean']:+.1f} [{r['test_low']:+.1f}, {r['test_high']:+.1f}] | "
                         f"{'agrees' if r['test_ok'] == r['ok'] else 'DISAGREES'}")
            print(f"| {name} | {r['framework']} | {r['seeds']} | {r['mean']:+.1f} [{r['low']:+.1f}, {r['high']:+.1f}] "
                  f"| {verdict} | {check} | {r['seconds']} |")
    print(f"A candidate becomes a default only when both frameworks pass with {SEEDS} seeds and the check agrees. "
          "MM seconds cover train_mm only (a candidate on update_mm saves in the cells' step time instead: "
          "bench/bench_sweep.py --ledger).")


def seconds_ratio(reference, candidate, framework: str) -> str:
    """The candidate's mean MM training time over the reference's, over the seeds both ran."""
    if SECONDS not in reference or SECONDS not in candidate:
        return "-"
    ref = reference[reference["framework"] == framework].set_index("seed")[SECONDS]
    cand = candidate[candidate["framework"] == framework].set_index("seed")[SECONDS]
    both = ref.dropna().index.intersection(cand.dropna().index)
    return f"{cand[both].mean() / ref[both].mean():.2f}" if len(both) and ref[both].mean() else "-"


if __name__ == "__main__":
    main()
