"""The ``ace`` command. Heavy modules (Prefect, MLflow, torch) load only inside commands,
so ``ace --help`` answers at once."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _load(args: argparse.Namespace):
    from configs.loader import load_config

    return load_config(args.config, args.set or [])


def cmd_run(args: argparse.Namespace) -> int:
    cfg = _load(args)  # fails here, before Prefect starts, on a broken config
    from flows import settings

    settings.configure_environment()
    if "PREFECT_API_URL" not in __import__("os").environ:
        print(
            "Using Prefect's embedded API server (no PREFECT_API_URL set). On a fresh machine it "
            "takes up to about 30 s to start the first time.",
            file=sys.stderr,
        )
    from flows.ace_flow import ace_run

    started = time.time()
    summary = ace_run(cfg)
    print(json.dumps(summary, indent=1))
    print(
        f"\nDone in {time.time() - started:.1f} s. Browse the runs with:\n"
        f"  mlflow ui --backend-store-uri {settings.tracking_uri()}",
        file=sys.stderr,
    )
    return 0


def cmd_dataset(args: argparse.Namespace) -> int:
    cfg = _load(args)
    from ace_tasks import datasets, plots

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pairs, redone_p = datasets.generate_pairs(cfg.sim, cfg.dataset, progress=True)
    holdout, redone_h = datasets.generate_holdout(cfg.sim, cfg.dataset, progress=True)
    subsamples = datasets.draw_subsamples(cfg.dataset.n_pairs, cfg.dataset.ratios, cfg.dataset.subsample_seed)
    datasets.save_npz(out / "train.npz", pairs.arrays())
    datasets.save_npz(out / "holdout.npz", holdout.arrays())
    datasets.save_npz(out / "subsamples.npz", subsamples)
    card = datasets.describe_dataset(pairs, holdout, subsamples)
    card["redone_drops"] = redone_p + redone_h
    (out / "card.json").write_text(json.dumps(card, indent=1, sort_keys=True))
    (out / "card.md").write_text(datasets.card_markdown(card))
    (out / "sample_pairs.png").write_bytes(plots.pair_grid_png(pairs))
    print(datasets.card_markdown(card))
    print(f"Wrote train.npz, holdout.npz, subsamples.npz, card.json, card.md, sample_pairs.png to {out}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from configs.loader import available_profiles
    from flows import settings

    print(f"ACE_HOME            {settings.ace_home()}")
    print(f"artifact store      {settings.artifacts_dir()}")
    print(f"task results        {settings.results_dir()}")
    print(f"MLflow tracking URI {settings.tracking_uri()}")
    print(f"profiles            {', '.join(available_profiles())}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from flows import report, settings

    settings.configure_environment()
    df = report.collect_runs(args.experiment, args.profile)
    if df.empty:
        print(f"no finished runs in experiment {args.experiment!r}", file=sys.stderr)
        return 1
    for ratio in sorted(df["ratio"].unique(), reverse=True):
        summary = report.summarise(df, ratio)
        print(f"\n## T_{round(ratio * 100)}: ours mean ± std over seeds [paper]\n")
        print(report.table1_markdown(summary, ratio))
        print("\n" + report.extra_markdown(summary))
    if args.csv:
        df.to_csv(args.csv, index=False)
        print(f"\nper-run values written to {args.csv}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ace",
        description="ACE-LSR: reproduce 'Augment-Connect-Explore' on a simulated box-stacking task.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    def with_config(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("config", help="a profile name (smoke, default, ...) or a YAML path")
        sp.add_argument(
            "--set", action="append", metavar="KEY=VALUE", help="override a config key, e.g. sim.image_size=32"
        )

    run = sub.add_parser("run", help="run the configured flow through Prefect, logging to MLflow")
    with_config(run)
    run.set_defaults(func=cmd_run)

    ds = sub.add_parser("dataset", help="write the dataset (.npz per split, card) without Prefect")
    with_config(ds)
    ds.add_argument("--out", required=True, help="output folder")
    ds.set_defaults(func=cmd_dataset)

    rep = sub.add_parser("report", help="Table I from the finished MLflow runs, beside the paper's numbers")
    rep.add_argument("--experiment", default="ace-lsr", help="MLflow experiment (default: ace-lsr)")
    rep.add_argument("--profile", default=None, help="only runs of this profile (e.g. default)")
    rep.add_argument("--csv", help="also write the per-run values to this CSV file")
    rep.set_defaults(func=cmd_report)

    info = sub.add_parser("info", help="show where local state lives and the available profiles")
    info.set_defaults(func=cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from configs.loader import ConfigError

    try:
        return args.func(args)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
