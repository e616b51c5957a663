"""The accuracy guard of bf16 mixed precision: paired per-seed differences in % any between the
``precision_guard`` sweep run in fp32 and in bf16, and the decision rule's verdict.

The rule (docs/performance.md, "Precision: the accuracy guard", written before the measurement):
for each framework f, with d_s = %any_bf16(s) - %any_fp32(s) over the n seeds and sigma_f the
seed-to-seed standard deviation of % any pooled over both precisions,
bf16 may become the default only if, for every framework, |mean_s d_s| <= 1.96 sigma_f sqrt(2 / n):
the range that the mean difference of two arms stays inside 95 % of the time when they differ
only as two seeds do. The headline is ``eval/pct_any`` (w chosen without labels).

    ace run experiments/studies/precision_guard --set compute.precision=fp32
    ace run experiments/studies/precision_guard --set compute.precision=bf16
    python bench/studies/precision_guard.py
"""

from __future__ import annotations

import argparse
import math
import os
import statistics

from ace_tasks.statistics import confidence_interval as ci
from configs.loader import load_sweep
from flows import report, tracking
from flows.sweep_plan import sweep_key
from storage import settings

METRICS = ("eval/pct_any", "eval/pct_all", "eval/pct_trans", "eval_val/pct_any", "mm/train_seconds")


def arm(precision: str, home: str | None) -> dict[tuple[str, int], dict[str, float]]:
    """{(framework, seed): metrics} of the sweep's cells run with ``precision`` (in ``home``, or ACE_HOME)."""
    if home:
        os.environ["ACE_HOME"] = home
    sweep, cells = load_sweep("experiments/studies/precision_guard", [f"compute.precision={precision}"])
    c = tracking.client()
    exp = c.get_experiment_by_name(cells[0].mlflow.experiment)
    parent = tracking.find_run(exp.experiment_id, sweep_key(sweep, cells)) if exp else None
    if parent is None:
        raise SystemExit(f"no finished precision_guard sweep in {precision}: run "
                         f"`ace run experiments/studies/precision_guard --set compute.precision={precision}` first")
    df = report.collect_runs(cells[0].mlflow.experiment, parent_run_id=parent)
    out = {}
    for row in df.to_dict("records"):
        run = c.get_run(row["run_id"])
        out[(row["framework"], int(row["seed"]))] = {k: run.data.metrics.get(k, math.nan) for k in METRICS}
    return out


def rule(d: list[float], sd_pooled: float) -> tuple[float, bool]:
    """(the bound, whether the mean paired difference is inside it)."""
    bound = 1.96 * sd_pooled * math.sqrt(2 / len(d))
    return bound, abs(statistics.fmean(d)) <= bound


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fp32-home", help="ACE_HOME of the fp32 arm (default: ACE_HOME)")
    ap.add_argument("--bf16-home", help="ACE_HOME of the bf16 arm (default: ACE_HOME)")
    args = ap.parse_args()
    settings.configure_environment()
    fp32, bf16 = arm("fp32", args.fp32_home), arm("bf16", args.bf16_home)
    frameworks = sorted({f for f, _ in fp32} & {f for f, _ in bf16})
    ok_all = True
    print("| framework | metric | fp32 mean +- sd | bf16 mean +- sd | paired d per seed | mean d | "
          "95 % t-interval of d | rule bound | verdict |")
    print("|---|---|---|---|---|---|---|---|---|")
    for f in frameworks:
        seeds = sorted(s for g, s in fp32 if g == f and (g, s) in bf16)
        for metric in METRICS:
            a = [fp32[(f, s)][metric] for s in seeds]
            b = [bf16[(f, s)][metric] for s in seeds]
            d = [y - x for x, y in zip(a, b)]
            sd = math.sqrt((statistics.variance(a) + statistics.variance(b)) / 2) if len(seeds) > 1 else math.nan
            half = ci(statistics.stdev(d), len(d)) if len(d) > 1 else math.nan
            mean = statistics.fmean(d)
            if metric == "eval/pct_any":
                bound, ok = rule(d, sd)
                ok_all &= ok
                verdict = f"{bound:.1f} | {'inside' if ok else 'OUTSIDE'}"
            else:
                verdict = "- | (not a rule metric)"
            print(f"| {f} | {metric} | {statistics.fmean(a):.1f} +- {statistics.stdev(a):.1f} | "
                  f"{statistics.fmean(b):.1f} +- {statistics.stdev(b):.1f} | {', '.join(f'{x:+.1f}' for x in d)} | "
                  f"{mean:+.1f} | [{mean - half:+.1f}, {mean + half:+.1f}] | {verdict} |")
    print(f"\nseeds {seeds}; rule: |mean d| <= 1.96 sd_pooled sqrt(2/n) for % any of every framework -> "
          f"{'bf16 may be the default' if ok_all else 'bf16 must NOT be the default'}")


if __name__ == "__main__":
    main()
