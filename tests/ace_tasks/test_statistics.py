"""The report's statistics on a hand-made 3-seed table (values chosen to be checked by hand)."""

import math

import pandas as pd
import pytest

from ace_tasks import statistics

COLUMNS = (("eval/pct_any", "% any"), ("eval/pct_all", "% all"))
ORDER = ("eps-lsr", "ace-lsr")


def table() -> pd.DataFrame:
    rows = []
    for seed, (eps, ace) in enumerate([(40.0, 80.0), (50.0, 82.0), (60.0, 84.0)]):
        rows.append({"profile": "default", "framework": "eps-lsr", "ratio": 0.5, "seed": seed, "start": 10 + seed,
                     "eval/pct_any": eps, "eval/pct_all": eps / 2})
        rows.append({"profile": "default", "framework": "ace-lsr", "ratio": 0.5, "seed": seed, "start": 10 + seed,
                     "eval/pct_any": ace, "eval/pct_all": math.nan if seed == 2 else ace / 2})
    # an earlier run of one cell, replaced by the re-run above (start 10 > 1)
    rows.append({"profile": "default", "framework": "eps-lsr", "ratio": 0.5, "seed": 0, "start": 1,
                 "eval/pct_any": 99.0, "eval/pct_all": 99.0})
    return pd.DataFrame(rows)


def test_re_runs_are_reduced_to_the_latest():
    df = statistics.latest_per_cell(table())
    assert len(df) == 6 and "start" not in df.columns
    assert df.set_index(["framework", "seed"]).loc[("eps-lsr", 0), "eval/pct_any"] == 40.0


def test_mean_sample_std_and_count_per_framework():
    s = statistics.summarise(statistics.latest_per_cell(table()), 0.5, [k for k, _ in COLUMNS], ORDER)
    assert list(s.index) == ["eps-lsr", "ace-lsr"]
    assert s.loc["eps-lsr", ("mean", "eval/pct_any")] == 50.0
    assert s.loc["eps-lsr", ("std", "eval/pct_any")] == pytest.approx(10.0)  # ddof = 1, not 8.165
    assert s.loc["ace-lsr", ("std", "eval/pct_any")] == pytest.approx(2.0)
    assert s.loc["ace-lsr", ("n", "eval/pct_all")] == 2  # a missing value is not a seed
    assert statistics.summarise(table(), 0.3, ["eval/pct_any"], ORDER).empty


def test_interval_is_the_t_interval_clipped_to_the_metric_s_range():
    # t(0.975, 2) = 4.3027: half-width 4.3027 * 10 / sqrt(3) = 24.84
    assert statistics.confidence_interval(10.0, 3) == pytest.approx(24.842, abs=1e-3)
    assert statistics.confidence_interval(10.0, 2) == pytest.approx(12.706 * 10 / 2**0.5, rel=1e-4)
    assert math.isnan(statistics.confidence_interval(10.0, 1))
    assert statistics.interval(50.0, 10.0, 3) == pytest.approx((25.158, 74.842), abs=1e-3)
    assert statistics.interval(95.0, 10.0, 3) == pytest.approx((70.158, 100.0), abs=1e-3)  # not 119.8
    assert statistics.interval(5.0, 10.0, 3)[0] == 0.0
    assert statistics.interval(1000.0, 100.0, 3, percent=False)[1] == pytest.approx(1248.42, abs=0.01)


def test_the_selection_rule_wants_a_gain_above_two_points_with_its_interval_above_zero():
    # gains 3, 4, 5: mean 4, std 1, half-width 4.3027 / sqrt(3) = 2.484
    ok, mean, low, high = statistics.paired_gain(pd.Series([3.0, 4.0, 5.0]))
    assert ok and mean == 4.0 and (low, high) == pytest.approx((1.516, 6.484), abs=1e-3)
    assert not statistics.paired_gain(pd.Series([1.5, 2.0, 2.5]))[0]  # consistent, but 2.0 is not above 2
    assert not statistics.paired_gain(pd.Series([20.0, -12.0, 4.0]))[0]  # mean 4, the interval spans 0
    assert statistics.paired_gain(pd.Series([1.5, 2.0, 2.5]), min_gain=1.0)[0]


def three_seeds(*values: float) -> tuple[float, float, int]:
    s = pd.Series(values)
    return float(s.mean()), float(s.std(ddof=1)), len(s)


@pytest.mark.parametrize(("seeds", "published", "percent", "expected"), [
    ((49.0, 50.0, 51.0), 49.6, True, "agrees"),  # 90 %: 50 +- 1.69, inside 49.6 +- 5
    ((80.0, 82.0, 84.0), 63.0, True, "ours higher"),  # 95 %: [77.0, 87.0] above 63
    ((48.0, 50.0, 52.0), 80.0, True, "ours lower"),
    ((40.0, 50.0, 60.0), 49.6, True, "inconclusive"),  # holds 49.6, but 90 %: [33.1, 66.9] is no equivalence
    ((90.0, 97.0, 100.0), 98.0, True, "inconclusive"),  # clipped at 100, still wider than +-5
    ((1650.0, 1654.0, 1658.0), 1654.0, False, "agrees"),  # a count: +-5 % of 1654
    ((20.0, 22.0, 24.0), 15.0, False, "ours higher"),
])
def test_each_verdict_on_a_hand_made_three_seed_table(seeds, published, percent, expected):
    mean, std, n = three_seeds(*seeds)
    assert statistics.verdict(mean, std, n, published, percent) == expected


def test_verdicts_without_a_comparison():
    assert statistics.verdict(50.0, math.nan, 1, 49.6) == "one seed"
    assert statistics.verdict(50.0, 1.0, 3, None) == "-"
    assert statistics.is_percent("eval/pct_any") and not statistics.is_percent("augment/n_pairs")


def test_comparison_puts_every_number_beside_the_published_one():
    published = {("eps-lsr", 0.5, "eval/pct_any"): 49.6, ("ace-lsr", 0.5, "eval/pct_any"): 82.6}
    comp = statistics.comparison(statistics.latest_per_cell(table()), COLUMNS, ORDER, published)
    rows = comp.set_index(["framework", "key"])
    eps = rows.loc[("eps-lsr", "eval/pct_any")]
    assert (eps["mean"], eps["n"], eps["published"], eps["verdict"]) == (50.0, 3, 49.6, "inconclusive")
    assert (eps["ci95_low"], eps["ci95_high"]) == pytest.approx((25.158, 74.842), abs=1e-3)
    ace = rows.loc[("ace-lsr", "eval/pct_any")]
    assert ace["verdict"] == "agrees"  # 90 %: 82.0 +- 3.37 lies inside 82.6 +- 5
    assert pd.isna(rows.loc[("ace-lsr", "eval/pct_all"), "published"])
    assert rows.loc[("ace-lsr", "eval/pct_all"), "n"] == 2


def test_the_ratio_figure_is_drawn_from_a_two_ratio_two_seed_table():
    from ace_tasks import plots
    from flows import report

    rows = [{"profile": "default", "framework": fw, "ratio": ratio, "seed": seed, "start": seed,
             "eval/pct_any": value}
            for fw, values in (("eps-lsr", {0.5: (40.0, 60.0), 1.0: (90.0, 94.0)}),
                               ("ace-lsr", {0.5: (80.0, 84.0), 1.0: (92.0, 96.0)}))
            for ratio, pair in values.items() for seed, value in enumerate(pair)]
    comp = statistics.comparison(pd.DataFrame(rows), (("eval/pct_any", "% any"),), ("eps-lsr", "ace-lsr"),
                                 report.published_values())
    series = statistics.ratio_series(comp)
    assert series["eps-lsr"] == [(0.5, 50.0, pytest.approx(14.142, abs=1e-3)),
                                 (1.0, 92.0, pytest.approx(2.828, abs=1e-3))]
    assert [m for _, m, _ in series["ace-lsr"]] == [82.0, 94.0]
    # the paper's points: stated (T_50 49.6 / 82.6, T_100 93 / 94) and read off its figure (T_60 ...)
    assert comp.set_index(["framework", "ratio"]).loc[("eps-lsr", 0.5), "published"] == 49.6
    assert report.published_values()[("ace-lsr", 0.6, "eval/pct_any")] == 85.0
    paper = report.paper_results()
    png = plots.ratio_figure_png(series, paper["ratio_figure"], paper["ratio_figure_read_off"])
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_the_report_never_pools_runs_of_different_configs_and_names_what_differs():
    from flows import report

    rows = [{"profile": "default", "config": cfg, "framework": "eps-lsr", "ratio": 0.5, "seed": seed, "start": seed,
             "eval/pct_any": value}
            for cfg, values in (("aaaa", (40.0, 50.0, 60.0)), ("bbbb", (90.0, 91.0)))
            for seed, value in enumerate(values)]
    df = statistics.latest_per_cell(pd.DataFrame(rows))
    df.attrs["configs"] = {"aaaa": {"vae.max_epochs": "40", "roadmap.method": "epsilon"},
                           "bbbb": {"vae.max_epochs": "60", "roadmap.method": "epsilon"}}
    groups = report.config_groups(df)
    assert [(c, len(sub), what) for c, sub, what in groups] == [("aaaa", 3, "the main config"),
                                                                 ("bbbb", 2, "vae.max_epochs=60")]
    comp = report.comparison(df)
    anys = comp[comp["key"] == "eval/pct_any"].set_index("config")
    assert anys.loc["aaaa", "mean"] == 50.0 and anys.loc["aaaa", "n"] == 3  # not (40+50+60+90+91)/5
    assert anys.loc["bbbb", "mean"] == 90.5 and anys.loc["bbbb", "n"] == 2
    text = "\n".join(report.report_sections(df))
    assert "## Config bbbb: 2 runs, vae.max_epochs=60" in text


def test_folding_runs_are_reported_beside_the_folding_table_not_table_i():
    from flows import report

    rows = [{"profile": "folding", "config": "ffff", "task": "folding", "framework": fw, "ratio": 0.5, "seed": seed,
             "start": seed, "eval/pct_any": 50.0, "exec/pct_success": total,
             **{f"exec/success_fold{i}": v for i, v in enumerate(folds, start=1)}}
            for fw, runs in (("eps-lsr", ((0, 100, 0, 100, 20, 44.0), (0, 100, 0, 80, 0, 36.0))),
                             ("ace-lsr", ((80, 100, 60, 80, 80, 80.0), (100, 100, 60, 80, 60, 80.0))))
            for seed, (*folds, total) in enumerate(runs)]
    df = statistics.latest_per_cell(pd.DataFrame(rows))
    df.attrs["configs"] = {"ffff": {"task.name": "folding"}}
    text = "\n".join(report.report_sections(df))
    assert "Folding, F_50" in text
    assert "| ace-lsr | 90.0 ± 14.1 (n=2) [80] | 100.0 ± 0.0 (n=2) [100] |" in text
    comp = report.comparison(df).set_index(["framework", "key"])
    assert comp.loc[("eps-lsr", "exec/pct_success"), "published"] == 44
    assert comp.loc[("ace-lsr", "exec/success_fold3"), "mean"] == 60.0
    assert ("eps-lsr", "eval/pct_any") not in comp.index  # no box-stacking Table I values for folding runs


def test_closed_loop_success_is_a_percentage():
    assert statistics.is_percent("exec/success_fold3") and statistics.is_percent("exec/pct_success")
    assert not statistics.is_percent("connect/n_edges")
    assert statistics.interval(66.7, 15.3, 3, 0.95, statistics.is_percent("exec/success_fold2"))[1] == 100.0


def test_each_task_s_runs_are_set_beside_the_paper_s_table_for_that_task_only():
    """Box-stacking runs beside Table I, folding runs beside the folding table, toy runs beside none."""
    from flows import report

    def runs(task: str) -> pd.DataFrame:
        return pd.DataFrame([{"profile": "p", "framework": fw, "task": task, "ratio": 0.5, "seed": seed,
                              "start": seed, "eval/pct_any": 50.0 + seed, "eval/pct_all": 40.0, "eval/pct_trans": 60.0}
                             for fw in ("eps-lsr", "ace-lsr") for seed in (0, 1)])

    box, folding, toy = runs("box_stacking"), runs("folding"), runs("toy")
    assert [report.paper_table(d) for d in (box, folding, toy)] == ["table1", "folding", None]
    assert [report.is_goal_table(d) for d in (box, folding, toy)] == [False, True, False]
    table = report.table1_markdown(report.summarise(box, 0.5), 0.5, report.paper_table(box))
    assert "[82.6 ± 4.0]" in table and "[49.6 ± 5.7]" in table and "50.5 ± 0.7 (n=2) [49.6" in table
    assert "[" not in report.table1_markdown(report.summarise(toy, 0.5), 0.5, report.paper_table(toy))
    assert report.published_values(None) == {}
    assert report.published_values("folding")[("eps-lsr", 0.5, "exec/success_fold2")] == 100


def test_the_training_budget_rule_passes_a_paired_loss_of_at_most_two_points():
    ok, mean, low, high = statistics.paired_loss_within(pd.Series([-1.0, -3.0, -2.0, 0.0, -4.0]))
    assert ok and mean == -2.0 and low < mean < high  # exactly -2: passes
    assert not statistics.paired_loss_within(pd.Series([-2.5, -1.5, -2.2]))[0]  # -2.07: fails
    assert statistics.paired_loss_within(pd.Series([-9.0, 9.0, 1.0]))[0]  # mean +0.33: the spread is not asked
