"""Statistics of results over seeds: the numbers the report shows, as plain functions of a table.

A results table has one row per run: ``framework``, ``ratio``, ``seed``, a ``start`` time and one
column per metric. Re-runs of one cell are reduced to the latest (:func:`latest_per_cell`);
each metric is summarised per framework as mean, sample standard deviation (ddof = 1) and the
number of seeds (:func:`summarise`); a mean is compared with a published value by the
t-interval of the mean (:func:`confidence_interval`, :func:`verdict`); :func:`comparison`
puts every number beside the published one.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import pandas as pd
from scipy import stats

CELL = ("profile", "framework", "ratio", "seed")


def latest_per_cell(df: pd.DataFrame, cell: Sequence[str] = CELL) -> pd.DataFrame:
    """One row per cell: the run that started last (a re-run replaces the earlier one)."""
    if df.empty:
        return df
    keys = [c for c in cell if c in df.columns]
    return df.sort_values("start").groupby(keys, as_index=False, dropna=False).last().drop(columns="start")


def summarise(df: pd.DataFrame, ratio: float, metrics: Iterable[str], order: Sequence[str]) -> pd.DataFrame:
    """Mean, std (ddof = 1) and seed count per framework and metric at one ratio, frameworks in ``order``."""
    sub = df[(df["ratio"] - ratio).abs() < 1e-9]
    g = sub.groupby("framework")[list(metrics)]
    out = pd.concat({"mean": g.mean(), "std": g.std(ddof=1), "n": g.count()}, axis=1)
    return out.loc[[f for f in order if f in out.index]]


def confidence_interval(std: float, n: int, level: float = 0.95) -> float:
    """Half-width of the t-interval of a mean over ``n`` seeds (nan for fewer than two)."""
    if n < 2 or pd.isna(std):
        return float("nan")
    return float(stats.t.ppf(0.5 + level / 2, n - 1) * std / n**0.5)


def verdict(mean: float, half_width: float, published: float | None) -> str:
    """Whether the published mean lies inside our interval ("agrees"), or above / below it."""
    if published is None or pd.isna(mean):
        return "-"
    if pd.isna(half_width):
        return "one seed"
    if abs(mean - published) <= half_width:
        return "agrees"
    return "ours higher" if mean > published else "ours lower"


def comparison(df: pd.DataFrame, columns: Sequence[tuple[str, str]], order: Sequence[str],
               published: Mapping[tuple[str, float, str], float]) -> pd.DataFrame:
    """Long table: framework, ratio, metric, key, mean, std, n, ci95 (half-width), published, verdict.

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
                hw = confidence_interval(std, n)
                rows.append({"framework": fw, "ratio": ratio, "metric": header, "key": key, "mean": mean,
                             "std": std, "n": n, "ci95": hw, "published": pub, "verdict": verdict(mean, hw, pub)})
    return pd.DataFrame(rows)
