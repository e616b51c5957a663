"""Reproduced against published: Table I (and per-ratio eps-LSR / ACE-LSR) from MLflow runs.

Reads the finished runs of an experiment, keeps the latest run per (profile, framework,
ratio, seed), and summarises each metric over seeds as mean, sample std (ddof = 1) and
the number of seeds, beside the paper's published value (``configs/paper_results.yaml``).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import yaml

from flows import tracking

PAPER_FILE = Path(__file__).resolve().parent.parent / "configs" / "paper_results.yaml"

# Table I's columns, in the paper's order: (metric, header).
COLUMNS = (
    ("augment/n_pairs", "# pairs"),
    ("augment/pct_pairs", "% pairs"),
    ("connect/n_edges", "# edges"),
    ("connect/pct_edges", "% edges"),
    ("explore/pct_valid", "% explore"),
    ("eval/pct_trans", "% trans."),
    ("eval/pct_all", "% all"),
    ("eval/pct_any", "% any"),
)
EXTRA = ("eval_val/pct_any", "eval_testbest/pct_any", "sm/precision", "sm/recall", "mm/train_seconds")
FRAMEWORK_ORDER = ("eps-lsr", "ab-lsr", "a-lsr", "c-lsr", "eb-lsr", "e-lsr", "ace-lsr")


def paper_results() -> dict:
    return yaml.safe_load(PAPER_FILE.read_text())


def collect_runs(experiment: str, profile: str | None = None) -> pd.DataFrame:
    """One row per (profile, framework, ratio, seed): the latest finished run's metrics."""
    c = tracking.client()
    exp = c.get_experiment_by_name(experiment)
    if exp is None:
        raise ValueError(f"no MLflow experiment named {experiment!r} at {c.tracking_uri}")
    rows = []
    for run in c.search_runs([exp.experiment_id], "attributes.status = 'FINISHED'", max_results=50000):
        tags = run.data.tags
        if "seed" not in tags or (profile and tags.get("profile") != profile):
            continue
        rows.append({"profile": tags.get("profile"), "framework": tags["framework"], "ratio": float(tags["ratio"]),
                     "seed": int(tags["seed"]), "start": run.info.start_time, "run_id": run.info.run_id,
                     **{k: run.data.metrics.get(k) for k, _ in COLUMNS}, **{k: run.data.metrics.get(k) for k in EXTRA}})
    df = pd.DataFrame(rows)
    if df.empty:
        return df
    df = df.sort_values("start").groupby(["profile", "framework", "ratio", "seed"], as_index=False).last()
    return df.drop(columns="start")


def summarise(df: pd.DataFrame, ratio: float) -> pd.DataFrame:
    """Mean, std and seed count per framework and metric at one ratio."""
    sub = df[(df["ratio"] - ratio).abs() < 1e-9]
    metrics = [k for k, _ in COLUMNS] + list(EXTRA)
    g = sub.groupby("framework")[metrics]
    out = pd.concat({"mean": g.mean(), "std": g.std(ddof=1), "n": g.count()}, axis=1)
    order = [f for f in FRAMEWORK_ORDER if f in out.index]
    return out.loc[order]


def _cell(mean, std, n, paper) -> str:
    if pd.isna(mean):
        ours = "-"
    else:
        ours = f"{mean:.1f}" + (f" ± {std:.1f}" if n > 1 and not pd.isna(std) else "") + (f" (n={n})" if n != 3 else "")
    if paper is None:
        return ours
    pm, ps = paper
    return f"{ours} [{pm}" + (f" ± {ps}" if ps is not None else "") + "]"


def table1_markdown(summary: pd.DataFrame, ratio: float = 0.5) -> str:
    """Table I as Markdown: each cell "ours mean ± std [paper mean ± second number]"."""
    published = paper_results()["table1"]["frameworks"] if abs(ratio - 0.5) < 1e-9 else {}
    lines = ["| Framework | " + " | ".join(h for _, h in COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for fw in summary.index:
        cells = [_cell(summary.loc[fw, ("mean", k)], summary.loc[fw, ("std", k)], int(summary.loc[fw, ("n", k)]),
                       published.get(fw, {}).get(k)) for k, _ in COLUMNS]
        lines.append(f"| {fw} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def extra_markdown(summary: pd.DataFrame) -> str:
    """% any at the other two choices of w, SM quality and MM time, per framework."""
    heads = ("% any (validation w)", "% any (test-best w)", "SM precision", "SM recall", "MM seconds")
    lines = ["| Framework | " + " | ".join(heads) + " |", "|---" * (len(heads) + 1) + "|"]
    for fw in summary.index:
        cells = [_cell(summary.loc[fw, ("mean", k)], summary.loc[fw, ("std", k)], int(summary.loc[fw, ("n", k)]),
                       None) for k in EXTRA]
        lines.append(f"| {fw} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
