"""The ``grid`` subcommand.

``grid FILE [--only KEY=VALUE ...] [--tracking-uri URI] [--force] [--dry-run]``.
"""

from __future__ import annotations

import argparse
import signal
import sys
from typing import Any

from robustemg.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    _error,
    _headline_lines,
    _load_grid,
    _runs_table_lines,
    _store_lines,
    parse_only,
    subcommand,
)


@subcommand
def add_grid(subparsers: Any) -> None:
    """``grid FILE [--only KEY=VALUE ...] [--tracking-uri URI] [--force] [--dry-run]``."""
    p = subparsers.add_parser(
        "grid",
        help="run the train/evaluate notebook once per (model, augmentation, subject) of a grid file",
        description="Execute notebooks/train_evaluate.ipynb with papermill for every run of the grid "
        "file, tracking each as a child run in MLflow. Runs already FINISHED with the same "
        "parameters are skipped (use --force to rerun them).",
    )
    p.add_argument("file", help="grid file, e.g. params/demo.yaml")
    p.add_argument(
        "--only", action="append", metavar="KEY=VALUE",
        help="restrict an axis (model, augmentation, subject); values comma-separated; repeatable",
    )
    p.add_argument("--tracking-uri", help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, the "
                   "grid file's tracking_uri, then sqlite:///<repo>/mlruns/mlflow.db)")
    p.add_argument("--force", action="store_true", help="rerun runs that already finished")
    p.add_argument("--dry-run", action="store_true", help="print the plan, run nothing")
    p.add_argument("--output-dir", help="scratch root for executed notebooks (default <repo>/outputs)")
    p.add_argument("--cell-timeout-s", type=float, help="per-cell time limit in seconds (default none)")
    p.add_argument("--log-output", action="store_true", help="echo the notebooks' output")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    from ..orchestration.failstop import DEFAULT_STOP_AFTER

    p.add_argument("--stop-after", type=int, metavar="N", default=None,
                   help=f"stop when the first N runs all fail with the same error (default "
                   f"{DEFAULT_STOP_AFTER}; 0: run every key regardless; on a cluster: the first N to "
                   "complete, and the runs not yet finished are cancelled)")
    cluster = p.add_argument_group(
        "scaling out",
        "run each run's notebook as a task on a Dask cluster; runs log through an MLflow server "
        "(started on 127.0.0.1 for the SQLite store, or give --tracking-uri http://HOST:PORT)",
    )
    where = cluster.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="tcp://HOST:8786", help="address of a running Dask scheduler")
    where.add_argument("--workers", type=int, metavar="N",
                       help="start a local Dask cluster of N single-threaded worker processes")
    cluster.add_argument("--retries", type=int, metavar="K",
                         help="resubmissions of a task that raised (default 2)")
    cluster.add_argument("--run-resource", metavar="NAME",
                         help="Dask resource each run holds one unit of (workers started with "
                         "--resources NAME=1 give a run all their --nthreads)")
    cluster.add_argument("--server-host", metavar="HOST",
                         help="interface of the tracking server started for a SQLite store "
                         "(default 127.0.0.1: workers on this machine only)")
    p.set_defaults(func=cmd_grid)


def _cluster_arguments(args: argparse.Namespace) -> dict[str, Any] | None:
    """Keyword arguments of ``run_grid_on_cluster`` from the grid options; None: run sequentially."""
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: expected at least 1")
    if args.retries is not None and args.retries < 0:
        raise UsageError(f"--retries {args.retries}: expected 0 or more")
    options = {
        name: value
        for name, value in (
            ("retries", args.retries), ("run_resource", args.run_resource), ("server_host", args.server_host),
        )
        if value is not None
    }
    if options and args.scheduler is None and args.workers is None:
        flags = ", ".join("--" + name.replace("_", "-") for name in options)
        raise UsageError(f"{flags}: only with --scheduler or --workers")
    if args.scheduler is None and args.workers is None:
        return None
    return {"scheduler": args.scheduler, "workers": args.workers, **options}


def _check_tracking_option(uri: str | None) -> None:
    """Refuse a ``file:`` store from ``--tracking-uri`` or ``$MLFLOW_TRACKING_URI`` before anything runs."""
    import os

    from ..experiment.grid_checks import GridFileError, check_tracking_uri

    for value, name in ((uri, "--tracking-uri"), (os.environ.get("MLFLOW_TRACKING_URI"), "$MLFLOW_TRACKING_URI")):
        try:
            check_tracking_uri(value, name)
        except GridFileError as err:
            raise UsageError(str(err).replace(f"'{name}'", name, 1)) from err


def _finished_phrase(n: int, selected: bool) -> str:
    """``the 1 selected run is`` / ``all 4 runs are``: the subject of the "already finished" line."""
    which = "selected " if selected else ""
    return f"the 1 {which}run is" if n == 1 else f"all {n} {which}runs are"


def cmd_grid(args: argparse.Namespace) -> int:
    """Run a grid; print the outcome table; 1 if any run failed."""
    from ..orchestration.runs import format_outcomes

    grid = _load_grid(args.file, parse_only(args.only))
    _check_tracking_option(args.tracking_uri)
    cluster = _cluster_arguments(args)
    if args.stop_after is not None and args.stop_after < 0:
        raise UsageError(f"--stop-after {args.stop_after}: expected 0 (never stop) or more")
    options = {
        "tracking_uri": args.tracking_uri,
        "force": args.force,
        "dry_run": args.dry_run,
        "output_root": args.output_dir,
        "progress": not args.no_progress,
        "cell_timeout_s": args.cell_timeout_s,
        "log_output": args.log_output,
    }
    if args.stop_after is not None:
        options["stop_after"] = args.stop_after
    if cluster is None:
        from ..orchestration.local import run_grid

        report = run_grid(grid, **options)
    else:
        from ..orchestration.cluster import run_grid_on_cluster

        report = run_grid_on_cluster(grid, **options, **cluster)
    if report.stale_closed:
        print(f"closed {len(report.stale_closed)} stale runs (RUNNING or SCHEDULED, their driver gone): KILLED",
              file=sys.stderr)
    if args.dry_run:
        n_run = sum(p.action == "run" for p in report.plan)
        print(f"grid '{grid.name}' ({grid.path}): {len(report.plan)} runs, {n_run} to run (dry run)")
        for planned in report.plan:
            print(f"  {planned.action:4}  {planned.key.name:28}  {planned.reason}")
        print("\n".join(_store_lines(report.tracking_uri)))
        return EXIT_OK
    if report.parent_run_id is None:
        print(f"\ngrid '{grid.name}': {_finished_phrase(len(report.plan), bool(args.only))} already finished "
              "with these parameters; nothing to run (no parent run added; --force reruns them)")
    else:
        shown = (f"; MLflow still shows it {report.parent_store_status}: the store could not end it, the next "
                 "grid start closes it KILLED" if report.parent_store_status else "")
        print(f"\ngrid '{grid.name}': parent run {report.parent_run_id} ({report.status}{shown})")
    print(format_outcomes(report.outcomes))
    print("\n".join(_store_lines(report.tracking_uri)))
    if report.store_error:
        _error("grid", report.store_error)
        return EXIT_USAGE
    if not report.interrupted:
        print("\n".join(_headline_lines(grid, report.tracking_uri)))
    print("\n".join(_runs_table_lines(report, grid.settings["evaluate"]["rates"])))
    if report.stopped:
        _error("grid", report.stopped)
    if report.interrupted:
        how = "interrupted" if report.signal is None else f"terminated by {signal.Signals(report.signal).name}"
        killed = [o for o in report.outcomes if o.status == "KILLED"]
        if killed:
            what = f"run {killed[-1].key.name} ({killed[-1].run_id}) is marked KILLED"
        else:  # the interrupt came before a run was created (start-up, planning, a kernel start)
            what = "no run had started"
        _error("grid", f"{how}; {what}; rerun the same command to resume")
        return 128 + (report.signal or signal.SIGINT)
    if report.failed:
        _error("grid", f"{len(report.failed)} run(s) failed:")
        for outcome in report.failed:
            last = (outcome.error or "").strip().splitlines()
            print(f"  {outcome.key.name}  run {outcome.run_id}  {last[-1] if last else ''}", file=sys.stderr)
            if outcome.notebook_path:
                print(f"    notebook: {outcome.notebook_path}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK
