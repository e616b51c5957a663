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


class NoExperiment(ValueError):
    """The experiment to report on does not exist (the message lists those that do)."""


def paper_results() -> dict:
    return yaml.safe_load(PAPER_FILE.read_text())


def collect_runs(experiment: str, profile: str | None = None, parent_run_id: str | None = None) -> pd.DataFrame:
    """One row per (profile, framework, ratio, seed): the latest finished run's metrics
    (only the child runs of ``parent_run_id`` when given)."""
    c = tracking.client()
    exp = c.get_experiment_by_name(experiment)
    if exp is None:
        known = ", ".join(sorted(e.name for e in c.search_experiments())) or "none"
        raise NoExperiment(f"no MLflow experiment named {experiment!r} at {c.tracking_uri} (experiments there: "
                           f"{known}); run `ace run default` first, or pick one with --experiment")
    rows = []
    query = "attributes.status = 'FINISHED'"
    if parent_run_id:
        query += f" and tags.mlflow.parentRunId = '{parent_run_id}'"
    for run in c.search_runs([exp.experiment_id], query, max_results=50000):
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


def confidence_interval(std: float, n: int, level: float = 0.95) -> float:
    """Half-width of the t-interval of a mean over ``n`` seeds (nan for one seed)."""
    from scipy import stats

    if n < 2 or pd.isna(std):
        return float("nan")
    return float(stats.t.ppf(0.5 + level / 2, n - 1) * std / n**0.5)


def verdict(mean: float, half_width: float, published: float | None) -> str:
    """Whether the published mean lies inside our 95% interval ("agrees"), or above / below it."""
    if published is None or pd.isna(mean):
        return "-"
    if pd.isna(half_width):
        return "one seed"
    if abs(mean - published) <= half_width:
        return "agrees"
    return "ours higher" if mean > published else "ours lower"


def comparison(df: pd.DataFrame) -> pd.DataFrame:
    """Long table: framework, ratio, metric, mean, std, n, CI half-width, published, verdict."""
    paper = paper_results()
    table1 = paper["table1"]["frameworks"]
    rows = []
    for ratio in sorted(df["ratio"].unique()):
        summary = summarise(df, ratio)
        for fw in summary.index:
            for key, header in COLUMNS:
                n = int(summary.loc[fw, ("n", key)])
                if n == 0:
                    continue
                mean, std = summary.loc[fw, ("mean", key)], summary.loc[fw, ("std", key)]
                pub = None
                if abs(ratio - paper["table1"]["ratio"]) < 1e-9 and key in table1.get(fw, {}):
                    pub = table1[fw][key][0]
                elif key == "eval/pct_any":
                    pub = {float(k): v for k, v in paper["ratio_figure"].get(fw, {}).items()}.get(float(ratio))
                hw = confidence_interval(std, n)
                rows.append({"framework": fw, "ratio": ratio, "metric": header, "key": key, "mean": mean,
                             "std": std, "n": n, "ci95": hw, "published": pub, "verdict": verdict(mean, hw, pub)})
    return pd.DataFrame(rows)


def comparison_markdown(comp: pd.DataFrame) -> str:
    lines = ["| framework | ratio | metric | ours (mean ± std) | 95% CI | paper | verdict |", "|---" * 7 + "|"]
    for r in comp.itertuples():
        std = "" if pd.isna(r.std) else f" ± {r.std:.1f}"
        ci = "-" if pd.isna(r.ci95) else f"[{r.mean - r.ci95:.1f}, {r.mean + r.ci95:.1f}]"
        pub = "-" if r.published is None or pd.isna(r.published) else f"{r.published:g}"
        lines.append(f"| {r.framework} | T_{round(r.ratio * 100)} | {r.metric} | {r.mean:.1f}{std} (n={r.n}) | "
                     f"{ci} | {pub} | {r.verdict} |")
    return "\n".join(lines)


def write_sweep_report(sweep, parent_run_id: str) -> dict[str, str]:
    """The sweep's report from its child runs: Markdown, CSV and the ratio figure, logged to the parent.

    Returns the paths written (under ``ACE_HOME/reports/<sweep name>/``).
    """
    from ace_tasks import plots
    from flows import settings

    experiment = tracking.client().get_run(parent_run_id).info.experiment_id
    name = tracking.client().get_experiment(experiment).name
    df = collect_runs(name, parent_run_id=parent_run_id)
    out = settings.ace_home() / "reports" / sweep.name
    out.mkdir(parents=True, exist_ok=True)
    comp = comparison(df)
    parts = [f"# Sweep {sweep.name}: reproduced vs published", "",
             f"{len(df)} cells (child runs of MLflow run {parent_run_id}).", ""]
    for ratio in sorted(df["ratio"].unique(), reverse=True):
        summary = summarise(df, ratio)
        parts += [f"## T_{round(ratio * 100)}: ours mean ± std over seeds [paper]", "",
                  table1_markdown(summary, ratio), "", extra_markdown(summary), ""]
    parts += ["## Every number beside the published one", "", comparison_markdown(comp), ""]
    paths = {"markdown": out / "report.md", "csv": out / "comparison.csv", "runs_csv": out / "runs.csv"}
    paths["markdown"].write_text("\n".join(parts))
    comp.to_csv(paths["csv"], index=False)
    df.to_csv(paths["runs_csv"], index=False)
    any_rows = comp[comp["key"] == "eval/pct_any"]
    if any_rows["ratio"].nunique() > 1:
        series = {fw: [(r.ratio, r.mean, r.std) for r in g.itertuples()] for fw, g in any_rows.groupby("framework")}
        paths["figure"] = out / "ratio_figure.png"
        paths["figure"].write_bytes(plots.ratio_figure_png(series, paper_results()["ratio_figure"]))
    for p in paths.values():
        tracking.log_artifact_as(parent_run_id, p, p.name, "report")
    return {k: str(v) for k, v in paths.items()}
