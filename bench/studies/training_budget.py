"""Issue 36's decision on less training (docs/training-budget.md): applies the rule written there
to the runs of ``configs/experiments/training_budget.yaml`` and each candidate's overrides.

For each candidate and framework (eps-LSR, ACE-LSR): the paired difference per seed of
``eval/val_pairs_pct_any`` (the validation pairs: what decides), the rule's verdict
(``ace_tasks.statistics.paired_loss_within``: mean at least -2.0 pp), then the test pairs'
``eval/pct_any`` (read afterwards: the check) and the MM's training time against the reference.
A candidate whose sweep has not finished is listed with the command that runs it.

    ACE_HOME=/work/ace36 python bench/studies/training_budget.py            # every candidate
    ACE_HOME=/work/ace36 python bench/studies/training_budget.py 0 1        # some of them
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("candidates", nargs="*", type=int, default=sorted(CANDIDATES))
    args = ap.parse_args()
    from ace_tasks.statistics import MAX_LOSS_PP, paired_loss_within
    from flows.sweep_plan import NotRunHere, finished_cells

    reference = finished_cells(SWEEP, [])
    print(f"reference: {SWEEP}, {len(reference)} finished cells; rule: paired mean of {DECIDES} >= -{MAX_LOSS_PP} pp "
          "for each framework")
    print("| candidate | framework | seeds | validation % any: candidate - reference, mean [95 % CI] | rule "
          "| test % any: mean difference [95 % CI] | check | MM seconds: candidate / reference |")
    print("|---|---|---|---|---|---|---|---|")
    for number in args.candidates:
        name, overrides = CANDIDATES[number]
        try:
            candidate = finished_cells(SWEEP, overrides)
        except NotRunHere as err:
            print(f"| {number}: {name} | - | 0 | not run yet: {err} | | | | |")
            continue
        if candidate.empty:
            print(f"| {number}: {name} | - | 0 | no cell finished yet | | | | |")
            continue
        for fw in FRAMEWORKS:
            val, test = paired(reference, candidate, fw, DECIDES), paired(reference, candidate, fw, CHECK)
            if val.empty:
                print(f"| {number}: {name} | {fw} | 0 | no seed finished in both | | | | |")
                continue
            ok, mean, low, high = paired_loss_within(val)
            verdict = ("pass" if ok else "FAIL") + ("" if len(val) >= SEEDS else f" (provisional: {len(val)} seeds)")
            check = "-"
            if not test.empty:
                t_ok, t_mean, t_low, t_high = paired_loss_within(test)
                check = f"{t_mean:+.1f} [{t_low:+.1f}, {t_high:+.1f}] | {'agrees' if t_ok == ok else 'DISAGREES'}"
            print(f"| {number}: {name} | {fw} | {len(val)} | {mean:+.1f} [{low:+.1f}, {high:+.1f}] | {verdict} | "
                  f"{check if check != '-' else '- | -'} | {seconds_ratio(reference, candidate, fw)} |")
    print(f"A candidate becomes a default only when both frameworks pass with {SEEDS} seeds and the check agrees. "
          "MM seconds cover train_mm only (a candidate on update_mm saves in the cells' step time instead: "
          "bench/bench_sweep.py --ledger).")


def seconds_ratio(reference, candidate, framework: str) -> str:
    """The candidate's mean MM training time over the reference's, over the seeds both ran."""
    ref = reference[reference["framework"] == framework].set_index("seed")[SECONDS]
    cand = candidate[candidate["framework"] == framework].set_index("seed")[SECONDS]
    both = ref.dropna().index.intersection(cand.dropna().index)
    return f"{cand[both].mean() / ref[both].mean():.2f}" if len(both) and ref[both].mean() else "-"


if __name__ == "__main__":
    main()
