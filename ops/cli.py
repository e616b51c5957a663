"""The ``ace`` command. Heavy modules (Prefect, MLflow, torch) load only inside commands,
so ``ace --help`` answers at once."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

STARTED = time.time()  # the command's start: the wall-clock printed at the end counts from here

from ops.cli_services import cmd_stack, cmd_storage  # noqa: E402 - after STARTED: its import is timed too


def _load(args: argparse.Namespace):
    from configs.loader import load_config

    return load_config(args.config, args.set or [])


def _is_sweep(args: argparse.Namespace) -> bool:
    from configs.loader import is_sweep

    return is_sweep(args.config)


def _load_sweep(args: argparse.Namespace):
    from configs.loader import load_sweep

    sweep, cells = load_sweep(args.config, args.set or [])
    if getattr(args, "dispatch", None):
        sweep = sweep.model_copy(update={"dispatch": args.dispatch})
    return sweep, cells


def cmd_run(args: argparse.Namespace) -> int:
    if _is_sweep(args):
        return _run_sweep(args)
    cfg = _load(args)  # fails here, before anything is created, on a broken config
    from ops import display, session
    from storage import settings

    with session.work_session(args.verbose):
        from flows.ace_flow import ace_run
        from flows.caching import failure_line

        try:
            with _log_heartbeat(cfg.name):
                summary = ace_run(cfg)
        except Exception as err:  # noqa: BLE001 - one traceback, then what failed and how to go on
            _print_traceback(err, args.verbose)
            print(f"\nrun failed: {failure_line(err)}\nfinished steps are kept; resume with: "
                  f"{display.this_command()}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    rows = display.run_rows(cfg, summary)
    table = display.cells_table(rows, f"{cfg.name}: {cfg.framework}") if rows else None
    display.finish(table, [f"MLflow run {summary['mlflow_run_id']}; browse: "
                           f"{display.ui_hint(settings.tracking_uri())}"], time.time() - STARTED)
    return 0


def _log_heartbeat(name: str):
    """Without a terminal (a pipe, a log file) a run shows no progress bars: say every 30 s where
    it is instead, as a sweep does (:func:`ops.display.run_status`)."""
    import contextlib

    from flows import sweep_progress
    from ops import display

    if sys.stderr.isatty():
        return contextlib.nullcontext()
    return sweep_progress.heartbeat(lambda: print(f"{time.strftime('%H:%M:%S')} | {display.run_status(name, STARTED)}",
                                                  file=sys.stderr, flush=True), every=sweep_progress.HEARTBEAT_S)


def _run_sweep(args: argparse.Namespace) -> int:
    sweep, cells = _load_sweep(args)  # every cell validated before anything is created
    from ops import display, session
    from storage import settings

    print(f"sweep {sweep.name}: {len(cells)} cells", file=sys.stderr)
    with session.work_session(args.verbose):
        from flows.sweep import SweepFailed, ace_sweep

        try:
            summary = ace_sweep(sweep)
        except SweepFailed as err:
            print(f"\n{err}\nresume with: {display.this_command()}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(summary, indent=1, default=str))
        return 0
    report = summary.get("report", {})
    rows = display.sweep_rows(report.get("runs_csv"))
    counts = (f"{summary.get('cells', len(cells))} cells, {summary.get('sweep/cells_cached', 0)} fully cached, "
              f"{summary.get('sweep/steps_executed', '?')} of {summary.get('sweep/steps_naive', '?')} step calls "
              "computed")
    display.finish(display.cells_table(rows, f"sweep {sweep.name}: {counts}") if rows else None,
                   [f"Report: {report.get('markdown', '-')}", f"MLflow parent run {summary.get('mlflow_run_id')}; "
                    f"browse: {display.ui_hint(settings.tracking_uri())}"], time.time() - STARTED)
    return 0


def _print_traceback(err: BaseException, verbose: bool = False) -> None:
    """One traceback of a failure; without ``verbose`` only the project's own frames (no Prefect internals)."""
    import traceback

    tb = traceback.TracebackException.from_exception(err)
    if not verbose:
        kept = [f for f in tb.stack if "site-packages" not in f.filename]
        tb.stack = traceback.StackSummary.from_list(kept or list(tb.stack))
    print("".join(tb.format()), end="", file=sys.stderr)


def cmd_plan(args: argparse.Namespace) -> int:
    if _is_sweep(args):
        sweep, _ = _load_sweep(args)
    else:
        from configs.schema import SweepConfig

        cfg = _load(args)
        sweep = SweepConfig(name=cfg.name, profile=args.config, frameworks=(cfg.framework,), ratios=(cfg.ratio,),
                            seeds=(cfg.seed,), overrides=tuple(args.set or ()))
    _prepare()
    from flows.sweep_plan import plan_markdown, plan_sweep

    print(plan_markdown(plan_sweep(sweep)))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    sweep, cells = _load_sweep(args)
    from ops import session

    with session.work_session():
        from flows.sweep import ace_sweep

        name = args.name or f"{sweep.name}-scheduled"
        print(f"serving deployment ace-sweep/{name} ({len(cells)} cells) on cron {args.cron!r} ({args.timezone}); "
              "Ctrl-C stops it", file=sys.stderr)
        from prefect.client.schemas.schedules import CronSchedule

        ace_sweep.serve(name=name, schedules=[CronSchedule(cron=args.cron, timezone=args.timezone)],
                        parameters={"sweep": sweep.model_dump(mode="json")}, pause_on_shutdown=False)
    return 0


def cmd_dataset(args: argparse.Namespace) -> int:
    cfg = _load(args)
    from ace_tasks import datasets, generation, plots
    from sim.task import get_task

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    task = get_task(cfg.task, cfg.sim)
    data = generation.build_dataset(cfg.sim, cfg.dataset, progress=True, task=task)
    datasets.save_npz(out / "train.npz", data.pairs.arrays())
    datasets.save_npz(out / "holdout.npz", data.holdout.arrays())
    datasets.save_npz(out / "subsamples.npz", data.subsamples)
    card = generation.describe_dataset(data.pairs, data.holdout, data.subsamples, task)
    card["redone_drops"] = data.redone_drops
    (out / "card.json").write_text(json.dumps(card, indent=1, sort_keys=True))
    (out / "card.md").write_text(generation.card_markdown(card, task))
    (out / "sample_pairs.png").write_bytes(plots.pair_grid_png(data.pairs, task=task))
    print(generation.card_markdown(card, task))
    print(f"Wrote train.npz, holdout.npz, subsamples.npz, card.json, card.md, sample_pairs.png to {out}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from configs.loader import available_profiles
    from storage import settings

    for what, where in [*settings.locations(), ("profiles", ", ".join(available_profiles()))]:
        print(f"{what:<19} {where}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    if args.config:
        return _sweep_report(args)
    _prepare()
    if not _has_store():
        return 1
    from flows import report, tracking

    names = [args.experiment] if args.experiment else \
        sorted(e.name for e in tracking.client().search_experiments() if e.name != "Default")
    shown = 0
    for name in names:
        try:
            df = report.collect_runs(name, args.profile)
        except report.NoExperiment as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        if df.empty:
            continue
        shown += 1
        profiles = sorted(str(p) for p in df["profile"].dropna().unique())
        print(f"\n# Experiment {name} ({len(df)} runs; profiles: {', '.join(profiles)})")
        if "smoke" in profiles:
            print("\nNote: smoke runs use tiny data and a few epochs; their numbers check the plumbing and say "
                  "nothing about the paper's.")
        print("\n" + "\n".join(report.report_sections(df)))
        if args.csv:
            df.to_csv(args.csv if len(names) == 1 else f"{args.csv.removesuffix('.csv')}-{name}.csv", index=False)
    if not shown:
        print("no finished runs here yet: run `ace run smoke` (a minute), `ace run default` or a sweep "
              "(`ace run experiments/table1`) first", file=sys.stderr)
        return 1
    if args.csv:
        print(f"\nper-run values written to {args.csv}", file=sys.stderr)
    return 0


def _sweep_report(args: argparse.Namespace) -> int:
    from flows import report
    from flows.sweep_plan import parent_run

    sweep, cells = _load_sweep(args)
    _prepare()
    if not _has_store():
        return 1
    parent = parent_run(sweep, cells)
    if parent is None:
        print(f"sweep {sweep.name} has not run here yet (no MLflow parent run)", file=sys.stderr)
        return 1
    paths = report.write_sweep_report(sweep, parent)
    print(Path(paths["markdown"]).read_text())
    if args.csv:
        shutil.copyfile(paths["runs_csv"], args.csv)
        print(f"\nper-run values written to {args.csv}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ace",
        description="ACE-LSR: reproduce 'Augment-Connect-Explore' on simulated box stacking and T-shirt folding.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    def with_config(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("config", help="a profile name (smoke, default, ...) or a YAML path")
        sp.add_argument(
            "--set", action="append", metavar="KEY=VALUE", help="override a config key, e.g. sim.image_size=32"
        )

    run = sub.add_parser("run", help="run a config or a sweep (configs/experiments) through Prefect, logging to MLflow")
    with_config(run)
    dispatch_help = ("sweeps: where cells run (default: the sweep's 'dispatch', local); deployment = on the work "
                     "pool's workers (ace stack, docker-compose)")
    run.add_argument("--dispatch", choices=("local", "deployment"), help=dispatch_help)
    run.add_argument("--json", action="store_true", help="print the run's (or sweep's) summary as JSON, not a table")
    run.add_argument("-v", "--verbose", action="store_true",
                     help="also Prefect's per-task and per-flow-run lines on the console (always in Prefect's logs)")
    run.set_defaults(func=cmd_run)

    ds = sub.add_parser("dataset", help="write the dataset (.npz per split, card) without Prefect")
    with_config(ds)
    ds.add_argument("--out", required=True, help="output folder")
    ds.set_defaults(func=cmd_dataset)

    plan = sub.add_parser("plan", help="list every cell and step as cached or to compute (why, how long), run nothing")
    with_config(plan)
    plan.set_defaults(func=cmd_plan)

    serve = sub.add_parser("serve", help="run a sweep on a cron schedule through Prefect (long-lived process)")
    with_config(serve)
    serve.add_argument("--cron", required=True, help='e.g. "0 2 * * *" (nightly at 02:00)')
    serve.add_argument("--timezone", default="UTC", help="time zone of the cron schedule (default UTC)")
    serve.add_argument("--name", help="deployment name (default: <sweep>-scheduled)")
    serve.add_argument("--dispatch", choices=("local", "deployment"), help=dispatch_help)
    serve.set_defaults(func=cmd_serve)

    rep = sub.add_parser("report", help="Table I from the finished MLflow runs, beside the paper's numbers")
    rep.add_argument("config", nargs="?", help="a sweep config: report that sweep (default: every finished run)")
    rep.add_argument("--set", action="append", metavar="KEY=VALUE", help="overrides the sweep ran with")
    rep.add_argument("--experiment", default=None, help="one MLflow experiment (default: every experiment with runs)")
    rep.add_argument("--profile", default=None, help="only runs of this profile (e.g. default)")
    rep.add_argument("--csv", help="also write the per-run values to this CSV file")
    rep.set_defaults(func=cmd_report)

    st = sub.add_parser("stack", help="the scale-out stack natively: PostgreSQL, Prefect, MLflow, workers")
    st.add_argument("action", choices=["up", "down", "status", "env"])
    st.add_argument("--workers", type=int, default=2, help="process workers to start (up)")
    st.add_argument("--bind", default="127.0.0.1", help="address the services listen on (up; default loopback: "
                    "this machine only; 0.0.0.0 or an interface's address for workers on other hosts)")
    st.add_argument("--host", default=None, help="the name other hosts reach this one by (up; used in `ace stack "
                    "env` and allowed by MLflow and Prefect; default: the bind address)")
    st.set_defaults(func=cmd_stack)

    ui = sub.add_parser("ui", help="open the MLflow UI on this ACE_HOME's runs (127.0.0.1)")
    ui.add_argument("--port", type=int, default=5000, help="port of the MLflow UI (default 5000)")
    ui.add_argument("--prefect", action="store_true",
                    help="also a Prefect server with its UI on this home's Prefect database; runs started "
                         "meanwhile use it")
    ui.add_argument("--prefect-port", type=int, default=4200, help="port of the Prefect server (default 4200)")
    ui.set_defaults(func=cmd_ui)

    sto = sub.add_parser("storage", help="the store of step state (ACE_STORAGE_URL): check it, or make its bucket")
    sto.add_argument("action", choices=["check", "init"])
    sto.add_argument("--wait", type=float, default=60,
                     help="init: seconds to wait for the store to answer (default 60)")
    sto.set_defaults(func=cmd_storage)

    info = sub.add_parser("info", help="show where local state lives and the available profiles")
    info.set_defaults(func=cmd_info)
    return p


def cmd_ui(args: argparse.Namespace) -> int:
    """Serve the MLflow UI of this home's tracking store (and a Prefect server with --prefect) on 127.0.0.1."""
    from ops import ui

    _prepare()
    if not args.prefect and not _has_store():
        return 1
    return ui.serve(args.port, args.prefect, args.prefect_port)


def _prepare() -> None:
    """For a command that reads or writes the local state but runs no flow: a usable home and
    reachable servers (one-line errors), then the environment for Prefect and MLflow."""
    from ops import session
    from storage import settings

    session.check_home()
    session.check_servers()
    settings.configure_environment()


def _has_store() -> bool:
    """Whether there is a tracking store to read (an embedded one is not created just to find it empty)."""
    from storage import settings

    uri = settings.tracking_uri()
    if uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).exists():
        print(f"error: nothing has run in ACE_HOME={settings.ace_home()} yet (no {uri}); run `ace run default` "
              "(or `ace run smoke`, a minute) first", file=sys.stderr)
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    """The ``ace`` command on ``argv`` (None: the process's own command line; it ends with the command)."""
    args = build_parser().parse_args(argv)
    if argv is None:
        _skip_the_last_collection()
    try:
        return args.func(args)
    except Exception as err:
        if not _told_in_one_line(err):
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2


def _skip_the_last_collection() -> None:
    """At exit, once the exit handlers registered after this one ran (Prefect's and MLflow's flushes),
    exempt every object from the garbage collector, whose last passes over torch's, Prefect's and
    MLflow's objects take 1-3 s of an ``ace`` process that is ending anyway. Objects outside
    reference cycles are still released (files flushed and closed) as the modules are torn down."""
    import atexit
    import gc

    atexit.register(gc.freeze)


def _told_in_one_line(err: Exception) -> bool:
    """Whether ``err`` is a bad config (``configs.loader.ConfigError``) or environment
    (``ops.session.SessionError``, ``flows.work_pool.NoCellDeployment``), each looked up only if its
    module was loaded (else it was not raised): ``ace stack`` or ``ace ui`` need not load the
    config schemas just to catch it."""
    kinds = [getattr(sys.modules.get(module), name, None)
             for module, name in (("configs.loader", "ConfigError"), ("ops.session", "SessionError"),
                                  ("flows.work_pool", "NoCellDeployment"))]
    return any(kind is not None and isinstance(err, kind) for kind in kinds)


if __name__ == "__main__":
    sys.exit(main())
