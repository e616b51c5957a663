"""Statistics of results over seeds: the numbers the report shows, as plain functions of a table.

A results table has one row per run: ``framework``, ``ratio``, ``seed``, a ``start`` time and one
column per metric. Re-runs of one cell are reduced to the latest (:func:`latest_per_cell`);
each metric is summarised per framework as mean, sample standard deviation (ddof = 1) and the
number of seeds (:func:`summarise`); a mean is compared with a published value by
t-intervals of the mean (:func:`interval`, clipped to the metric's range): equivalence within
+-5 pp, a difference, or inconclusive (:func:`verdict`); :func:`comparison` puts every number
beside the published one (as Markdown: :func:`comparison_markdown`; the ratio figure's series:
:func:`ratio_series`). Runs of different configs are never pooled: ``config`` (a digest of
a run's params without its framework, ratio and seed) is part of a cell.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import pandas as pd

CELL = ("profile", "config", "framework", "ratio", "seed")


def latest_per_cell(df: pd.DataFrame, cell: Sequence[str] = CELL) -> pd.DataFrame:
    """One row per cell: the run that started last (a re-run replaces the earlier one)."""
    if df.empty:
        return df
    keys = [c for c in cell if c in df.columns]
    return df.sort_values("start").groupby(keys, as_index=False, dropna=False).last().drop(columns="start")


def summarise(df: pd.DataFrame, ratio: float, metrics: Iterable[str], order: Sequence[str]) -> pd.DataFrame:
    """Mean, std (ddof = 1) and seed count per framework and metric at one ratio, frameworks in ``order``."""
    sub = df[(df["ratio"] - ratio).abs() < 1e-9]
    sub = sub.reindex(columns=[*dict.fromkeys(["framework", *metrics])])  # a metric no run logged: nan
    g = sub.groupby("framework")[list(metrics)]
    out = pd.concat({"mean": g.mean(), "std": g.std(ddof=1), "n": g.count()}, axis=1)
    return out.loc[[f for f in order if f in out.index]]


def confidence_interval(std: float, n: int, level: float = 0.95) -> float:
    """Half-width of the t-interval of a mean over ``n`` seeds (nan for fewer than two)."""
    if n < 2 or pd.isna(std):
        return float("nan")
    from scipy import stats  # here: scipy.stats costs every process seconds to import

    return float(stats.t.ppf(0.5 + level / 2, n - 1) * std / n**0.5)


MIN_GAIN_PP = 2.0  # the selection studies' written rule (docs/selection.md): a gain must exceed it


def paired_gain(gains: pd.Series, min_gain: float = MIN_GAIN_PP) -> tuple[bool, float, float, float]:
    """The selection studies' rule on paired gains (a challenger minus the frozen setting, one per
    cell): it passes when the mean is above ``min_gain`` and its 95 % t-interval above 0.
    Returns (passes, mean, low, high)."""
    mean = float(gains.mean())
    hw = confidence_interval(float(gains.std()), len(gains))
    return bool(mean > min_gain and mean - hw > 0), mean, mean - hw, mean + hw


MAX_LOSS_PP = 2.0  # issue 36's written rule (docs/training-budget.md): a cheaper training may cost at most this


def paired_loss_within(diffs: pd.Series, max_loss: float = MAX_LOSS_PP) -> tuple[bool, float, float, float]:
    """docs/training-budget.md's rule on paired differences (a candidate minus the reference, one
    per seed): it passes when their mean is at least ``-max_loss``; nothing else enters. Returns
    (passes, mean, and the 95 % t-interval of the mean, reported beside it)."""
    mean = float(diffs.mean())
    hw = confidence_interval(float(diffs.std()), len(diffs))
    return bool(mean >= -max_loss), mean, mean - hw, mean + hw


def interval(mean: float, std: float, n: int, level: float = 0.95, percent: bool = True) -> tuple[float, float]:
    """The t-interval of a mean, clipped to what the metric can be: [0, 100] for a percentage,
    [0, inf) for a count (nan bounds for fewer than two seeds)."""
    hw = confidence_interval(std, n, level)
    if pd.isna(hw):
        return float("nan"), float("nan")
    return max(mean - hw, 0.0), (min(mean + hw, 100.0) if percent else mean + hw)


EQUIVALENCE_PP = 5.0  # "agrees": the 90 % interval of ours minus the paper's within +-5 pp (+-5 % for counts)


def verdict(mean: float, std: float, n: int, published: float | None, percent: bool = True) -> str:
    """Our mean over ``n`` seeds against a published value (taken as a constant).

    - "agrees": equivalence, the 90 % interval of our mean minus the paper's lies within
      +-5 pp (for a count: +-5 % of the published value), i.e. two one-sided tests at 5 %;
    - "ours higher" / "ours lower": the 95 % interval excludes the published value;
    - "inconclusive": neither (too few seeds or too much spread to say).
    Intervals are clipped to the metric's range (:func:`interval`).
    """
    if published is None or pd.isna(published) or pd.isna(mean):
        return "-"
    if n < 2 or pd.isna(std):
        return "one seed"
    margin = EQUIVALENCE_PP if percent else EQUIVALENCE_PP / 100 * abs(published)
    lo90, hi90 = interval(mean, std, n, 0.90, percent)
    if published - margin <= lo90 and hi90 <= published + margin:
        return "agrees"
    lo95, hi95 = interval(mean, std, n, 0.95, percent)
    if lo95 > published:
        return "ours higher"
    if hi95 < published:
        return "ours lower"
    return "inconclusive"


def is_percent(key: str) -> bool:
    """Whether a metric key is a percentage (``pct_`` or ``success`` in its name) rather than a count."""
    return "pct_" in key or "success" in key


def comparison(df: pd.DataFrame, columns: Sequence[tuple[str, str]], order: Sequence[str],
               published: Mapping[tuple[str, float, str], float]) -> pd.DataFrame:
    """Long table: framework, ratio, metric, key, mean, std, n, the clipped 95 % interval
    (ci95_low, ci95_high), published, verdict (:func:`verdict`).

    ``columns`` are (metric key, header) pairs; ``published`` maps (framework, ratio, key) to the
    paper's value where it has one.
    """
    rows: list[dict[str, Any]] = []
    for ratio in sorted(df["ratio"].unique()):
        summary = summarise(df, ratio, [k for k, _ in columns], order)
        for fw in summary.index:
            for key, header in columns:
                n = int(summary.loc[fw, ("n", key)])
                if n == 0:
                    continue
                mean, std = summary.loc[fw, ("mean", key)], summary.loc[fw, ("std", key)]
                pub = published.get((fw, float(ratio), key))
                pct = is_percent(key)
                lo, hi = interval(mean, std, n, 0.95, pct)
                rows.append({"framework": fw, "ratio": ratio, "metric": header, "key": key, "mean": mean,
                             "std": std, "n": n, "ci95_low": lo, "ci95_high": hi, "published": pub,
                             "verdict": verdict(mean, std, n, pub, pct)})
    return pd.DataFrame(rows)


def ratio_series(comp: pd.DataFrame) -> dict[str, list[tuple[float, float, float]]]:
    """{framework: [(ratio, mean, std) of % any]} from a comparison table (the ratio figure's data)."""
    rows = comp[comp["key"] == "eval/pct_any"]
    if "config" in rows.columns and len(rows):
        rows = rows[rows["config"] == rows["config"].value_counts().index[0]]  # one config, never pooled
    return {fw: [(float(r.ratio), float(r.mean), float(r.std)) for r in g.sort_values("ratio").itertuples()]
            for fw, g in rows.groupby("framework")}


def comparison_markdown(comp: pd.DataFrame) -> str:
    """A :func:`comparison` table as Markdown, one row per number."""
    lines = ["| config | framework | ratio | metric | ours (mean ± std) | 95% CI | paper | verdict |",
             "|---" * 8 + "|"]
    for r in comp.itertuples():
        std = "" if pd.isna(r.std) else f" ± {r.std:.1f}"
        ci = "-" if pd.isna(r.ci95_low) else f"[{r.ci95_low:.1f}, {r.ci95_high:.1f}]"
        pub = "-" if r.published is None or pd.isna(r.published) else f"{r.published:g}"
        lines.append(f"| {r.config} | {r.framework} | T_{round(r.ratio * 100)} | {r.metric} | "
                     f"{r.mean:.1f}{std} (n={r.n}) | {ci} | {pub} | {r.verdict} |")
    return "\n".join(lines)
