"""Reproduced against published: Table I (and per-ratio eps-LSR / ACE-LSR) from MLflow runs.

Reads the finished runs of an experiment into a table and writes it up; the statistics
(the latest run per cell, mean, sample std, intervals, verdicts) are the plain functions of
``ace_tasks.statistics``, beside the paper's published values (``configs/paper_results.yaml``).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import yaml

from ace_tasks import statistics
from configs.schema import FRAMEWORKS
from flows import tracking
from flows.keys import digest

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
EXTRA = ("eval/pct_any_strict", "eval/pct_all_strict", "eval/val_pairs_pct_any", "eval_val/pct_any",
         "eval_testbest/pct_any", "eval/pct_fail_ends", "eval/pct_fail_no_path", "eval/pct_fail_edges",
         "exec/pct_success", "exec/success_path_weighted", "sm/precision", "sm/recall", "mm/train_seconds")
EXTRA_HEADS = ("strict % any", "strict % all", "validation pairs: % any", "% any (validation w)",
               "% any (test-best w)", "failed: node of another state", "failed: no plan", "failed: wrong edge",
               "% success (closed loop)", "SPL (closed loop)", "SM precision", "SM recall", "MM seconds")
# The folding table (paper Sec. VI): closed-loop success per goal fold and over all five.
FOLD_COLUMNS = (*((f"exec/success_fold{i}", f"fold {i}") for i in range(1, 6)), ("exec/pct_success", "all folds"))
CELL_PARAMS = ("framework", "ratio", "seed")  # what varies inside one config group
ALSO = ("eval/w",)  # collected per run (runs.csv, the end-of-sweep table), not tabulated
FRAMEWORK_ORDER = tuple(FRAMEWORKS)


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
    rows, configs = [], {}
    query = "attributes.status = 'FINISHED'"
    if parent_run_id:
        query += f" and tags.mlflow.parentRunId = '{parent_run_id}'"
    for run in c.search_runs([exp.experiment_id], query, max_results=50000):
        tags = run.data.tags
        if "seed" not in tags or (profile and tags.get("profile") != profile):
            continue
        params = {k: v for k, v in run.data.params.items() if k not in CELL_PARAMS}
        config = digest(params, 8)
        configs[config] = params
        rows.append({"profile": tags.get("profile"), "config": config, "framework": tags["framework"],
                     "task": params.get("task.name", "box_stacking"),
                     "ratio": float(tags["ratio"]), "seed": int(tags["seed"]), "start": run.info.start_time,
                     "run_id": run.info.run_id,
                     **{k: run.data.metrics.get(k) for k, _ in COLUMNS},
                     **{k: run.data.metrics.get(k) for k in (*EXTRA, *ALSO, *(k for k, _ in FOLD_COLUMNS))}})
    df = statistics.latest_per_cell(pd.DataFrame(rows))
    df.attrs["configs"] = configs
    return df


def config_groups(df: pd.DataFrame) -> list[tuple[str, pd.DataFrame, str]]:
    """The runs split by config (never pooled): [(config digest, its runs, what differs)], the
    group with most runs first; "what differs" names the params where a group departs from it."""
    if df.empty:
        return []
    if "config" not in df.columns:
        return [("-", df, "the main config")]
    configs = df.attrs.get("configs", {})
    order = df["config"].value_counts().index.tolist()
    base = configs.get(order[0], {})
    out = []
    for config in order:
        params = configs.get(config, {})
        diff = sorted(k for k in set(base) | set(params) if base.get(k) != params.get(k))
        what = ", ".join(f"{k}={params.get(k, '(unset)')}" for k in diff[:8]) + (" ..." if len(diff) > 8 else "")
        sub = df[df["config"] == config].copy()
        sub.attrs = df.attrs
        out.append((config, sub, what or "the main config"))
    return out


def summarise(df: pd.DataFrame, ratio: float) -> pd.DataFrame:
    """Mean, std and seed count per framework of every reported metric at one ratio."""
    keys = [k for k, _ in COLUMNS] + list(EXTRA) + [k for k, _ in FOLD_COLUMNS if k not in EXTRA]
    return statistics.summarise(df, ratio, keys, FRAMEWORK_ORDER)


def paper_table(df: pd.DataFrame) -> str | None:
    """The paper's table a config group's runs are compared with: the section of
    configs/paper_results.yaml whose ``task`` the runs are of (one task per group: it is a param),
    or None for a task the paper has no numbers for (the toy task)."""
    tasks = set(df["task"]) if "task" in df.columns else set()
    return next((name for name, section in paper_results().items()
                 if isinstance(section, dict) and section.get("task") in tasks), None)


def is_goal_table(df: pd.DataFrame) -> bool:
    """Whether a config group is scored as the paper's folding table: closed-loop success per goal."""
    table = paper_table(df)
    return table is not None and paper_results()[table]["scored_by"] == "goals"


def folding_markdown(summary: pd.DataFrame) -> str:
    """The paper's folding table: closed-loop success (% of trials) per goal fold, "ours [paper]"."""
    return _table(summary, FOLD_COLUMNS, paper_results()["folding"]["frameworks"])


def _table(summary: pd.DataFrame, columns, published: dict) -> str:
    """One row per framework, one "ours [paper]" cell per (metric, header) of ``columns``."""
    lines = ["| Framework | " + " | ".join(h for _, h in columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for fw in summary.index:
        cells = [_cell(summary.loc[fw, ("mean", k)], summary.loc[fw, ("std", k)], int(summary.loc[fw, ("n", k)]),
                       published.get(fw, {}).get(k)) for k, _ in columns]
        lines.append(f"| {fw} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(mean, std, n, paper) -> str:
    if pd.isna(mean):
        ours = "-"
    else:
        ours = f"{mean:.1f}" + (f" ± {std:.1f}" if n > 1 and not pd.isna(std) else "") + (f" (n={n})" if n != 3 else "")
    if paper is None:
        return ours
    pm, ps = paper
    return f"{ours} [{pm}" + (f" ± {ps}" if ps is not None else "") + "]"


def table1_markdown(summary: pd.DataFrame, ratio: float = 0.5, table: str | None = "table1") -> str:
    """Table I as Markdown: each cell "ours mean ± std [paper mean ± second number]" (the paper's
    numbers where ``table`` is Table I and the ratio is its own)."""
    paper = paper_results()[table]["frameworks"] if table == "table1" and abs(ratio - 0.5) < 1e-9 else {}
    return _table(summary, COLUMNS, paper)


def extra_markdown(summary: pd.DataFrame) -> str:
    """The strict scores, % any at the other two choices of w, SM quality and MM time, per framework."""
    heads = EXTRA_HEADS
    lines = ["| Framework | " + " | ".join(heads) + " |", "|---" * (len(heads) + 1) + "|"]
    for fw in summary.index:
        cells = [_cell(summary.loc[fw, ("mean", k)], summary.loc[fw, ("std", k)], int(summary.loc[fw, ("n", k)]),
                       None) for k in EXTRA]
        lines.append(f"| {fw} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def published_values(table: str | None = "table1") -> dict[tuple[str, float, str], float]:
    """{(framework, ratio, metric key): the paper's value} of one of its tables (:func:`paper_table`):
    Table I at its ratio with the ratio figure's % any, or the folding table; none for None."""
    if table is None:
        return {}
    paper = paper_results()
    section = paper[table]
    ratio = float(section["ratio"])
    out = {(fw, ratio, key): value[0] for fw, cells in section["frameworks"].items() for key, value in cells.items()}
    if section["scored_by"] == "planning":
        for figure in ("ratio_figure", "ratio_figure_read_off"):
            for fw, points in paper.get(figure, {}).items():
                for r, value in points.items():
                    out.setdefault((fw, float(r), "eval/pct_any"), value)
    return out


def comparison(df: pd.DataFrame) -> pd.DataFrame:
    """Long table per config group: config, framework, ratio, metric, mean, std, n, the 95 % interval,
    published, verdict (:func:`ace_tasks.statistics.verdict`)."""
    frames = []
    for config, sub, _ in config_groups(df):
        if is_goal_table(sub):
            comp = statistics.comparison(sub, FOLD_COLUMNS, FRAMEWORK_ORDER, published_values(paper_table(sub)))
        else:
            comp = statistics.comparison(sub, COLUMNS + tuple(zip(EXTRA[:2], EXTRA_HEADS[:2])), FRAMEWORK_ORDER,
                                         published_values(paper_table(sub)))
        comp.insert(0, "config", config)
        frames.append(comp)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=["config", "key", "ratio"])


def report_sections(df: pd.DataFrame) -> list[str]:
    """Markdown lines: per config group (named by what differs when there are several), per ratio,
    Table I and the extra columns."""
    groups = config_groups(df)
    parts: list[str] = []
    for config, sub, what in groups:
        level = "##"
        if len(groups) > 1:
            parts += [f"## Config {config}: {len(sub)} runs, {what}", ""]
            level = "###"
        for ratio in sorted(sub["ratio"].unique(), reverse=True):
            summary = summarise(sub, ratio)
            if is_goal_table(sub):
                parts += [f"{level} Folding, F_{round(ratio * 100)}: closed-loop success, % of trials, ours mean ± "
                          "std over seeds [paper, 5 trials on the robot]", "", folding_markdown(summary), "",
                          table1_markdown(summary, 0.0), "", extra_markdown(summary), ""]
                continue
            parts += [f"{level} T_{round(ratio * 100)}: ours mean ± std over seeds [paper]", "",
                      table1_markdown(summary, ratio, paper_table(sub)), "", extra_markdown(summary), ""]
    return parts


def write_sweep_report(sweep, parent_run_id: str) -> dict[str, str]:
    """The sweep's report from its child runs: Markdown, CSV and the ratio figure, logged to the parent.

    Returns the paths written (under ``ACE_HOME/reports/<sweep name>/``; on a shared store,
    copied to its ``state/reports/<sweep name>/`` too).
    """
    from ace_tasks import plots
    from storage import settings

    experiment = tracking.client().get_run(parent_run_id).info.experiment_id
    name = tracking.client().get_experiment(experiment).name
    df = collect_runs(name, parent_run_id=parent_run_id)
    out = settings.ace_home() / "reports" / sweep.name
    out.mkdir(parents=True, exist_ok=True)
    comp = comparison(df)
    parts = [f"# Sweep {sweep.name}: reproduced vs published", "",
             f"{len(df)} cells (child runs of MLflow run {parent_run_id}).", ""]
    parts += report_sections(df)
    parts += ["## Every number beside the published one", "",
              "Verdicts: *agrees* = the 90 % interval of ours minus the paper's lies within ±5 pp (±5 % for "
              "counts); *higher*/*lower* = the 95 % interval excludes the paper's value; *inconclusive* = "
              "neither. Intervals are clipped to the metric's range.", "", statistics.comparison_markdown(comp), ""]
    paths = {"markdown": out / "report.md", "csv": out / "comparison.csv", "runs_csv": out / "runs.csv"}
    paths["markdown"].write_text("\n".join(parts))
    comp.to_csv(paths["csv"], index=False)
    df.to_csv(paths["runs_csv"], index=False)
    if comp[comp["key"] == "eval/pct_any"]["ratio"].nunique() > 1:
        paper = paper_results()
        paths["figure"] = out / "ratio_figure.png"
        paths["figure"].write_bytes(plots.ratio_figure_png(statistics.ratio_series(comp), paper["ratio_figure"],
                                                           paper.get("ratio_figure_read_off", {})))
    state = settings.backend("state")
    for p in paths.values():
        tracking.log_artifact_as(parent_run_id, p, p.name, "report")
        if not state.is_local:  # beside the step state every host shares (on a folder store it is there)
            state.write(f"reports/{sweep.name}/{p.name}", p.read_bytes())
    return {k: str(v) for k, v in paths.items()}
