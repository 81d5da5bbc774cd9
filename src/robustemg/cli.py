"""The command line: ``python -m robustemg COMMAND ...``.

Each subcommand is a small ``add_<name>(subparsers)`` function registered with
:func:`subcommand`; it adds its parser and sets ``func`` to the function that
runs it and returns the exit status. ``server`` and ``stream``
(:func:`add_stream`) are added the same way.

Exit statuses: 0 success, 1 some run failed, 2 bad input (a missing grid file,
a bad ``--only`` key, a notebook without its parameters) or a failing MLflow
store, 128 + N stopped by signal N: 130 Ctrl-C (SIGINT), 143 SIGTERM, 129
SIGHUP. SIGTERM and SIGHUP are handled like Ctrl-C (runs end KILLED, servers
and clusters stop).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["main", "build_parser", "subcommand", "parse_assignments", "parse_only", "UsageError"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

_REGISTRARS: list[Callable[[Any], None]] = []


class UsageError(ValueError):
    """A command-line value that cannot be parsed; the message names the option."""


def subcommand(register: Callable[[Any], None]) -> Callable[[Any], None]:
    """Register ``register(subparsers)``, which adds one subcommand's parser."""
    _REGISTRARS.append(register)
    return register


def parse_assignments(items: Sequence[str] | None, *, option: str) -> dict[str, str]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": "1", "c": "x"}`` (later items win).

    Raises
    ------
    UsageError
        For an item without ``=`` or with an empty key, naming ``option``.
    """
    out: dict[str, str] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"{option} {item!r}: expected KEY=VALUE")
        out[key.strip()] = value.strip()
    return out


def parse_only(items: Sequence[str] | None) -> dict[str, list[str]] | None:
    """``--only`` items to load_grid's ``only``: ``["subject=1,2", "model=cnn3d"]``.

    Values are split at commas; repeating a key adds values.
    """
    if not items:
        return None
    only: dict[str, list[str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        values = [v.strip() for v in value.split(",") if v.strip()]
        if not sep or not key.strip() or not values:
            raise UsageError(f"--only {item!r}: expected KEY=VALUE[,VALUE...], e.g. subject=1,2")
        only.setdefault(key.strip(), []).extend(values)
    return only


def _error(command: str, message: str) -> None:
    print(f"robustemg {command}: error: {message}", file=sys.stderr)


def _load_grid(path: str, only: dict[str, list[str]] | None = None):
    from .config import load_grid

    return load_grid(path, only=only)


def _store_lines(tracking_uri: str) -> list[str]:
    from .tracking import artifact_root, mask_credentials, ui_command

    lines = [f"  MLflow store: {mask_credentials(tracking_uri)}"]
    root = artifact_root(tracking_uri)
    if root is not None:
        lines.append(f"  artifacts:    {root}")
    lines.append(f"  look:         {ui_command(tracking_uri)}; make lab (JupyterLab on the repository: "
                 "notebooks/ and the executed runs in outputs/)")
    return lines


def _runs_table_lines(report: Any, rates: Any = None, summary: bool = False) -> list[str]:
    """Where to see the grid in the MLflow UI: the runs-table link, opened on the accuracy view.

    The experiment's saved view ``accuracy`` is (re)written with the grid's ``rates``
    first, so the link opens with the grid's ``acc_*`` columns shown.
    """
    from .tracking import (
        SUMMARY_VIEW,
        get_or_create_experiment,
        make_client,
        runs_table_url,
        set_accuracy_view,
    )

    experiment_id = report.experiment_id or get_or_create_experiment(report.grid_name, report.tracking_uri)
    if rates is not None:
        set_accuracy_view(make_client(report.tracking_uri), experiment_id, rates)
    lines = [f"  runs table:   {runs_table_url(report.tracking_uri, experiment_id)}",
             "                (the training runs with acc_0..acc_75; Views menu: 'accuracy by run'"
             + (", 'summary: headline accuracy'" if summary else "") + ")"]
    if summary:
        lines.insert(1, f"  summary view: {runs_table_url(report.tracking_uri, experiment_id, view=SUMMARY_VIEW)}")
    return lines


def _headline_lines(grid: Any, tracking_uri: str, per_mask: Any = None) -> list[str]:
    """The accuracy table (models x augmentations x rates, markers beside) of the grid's finished runs.

    Never fails the command: a table that cannot be made is one line saying why.
    """
    from .report.headline import format_headline

    try:
        missing = []
        if per_mask is None:
            from .orchestration.summary import load_grid_results

            results = load_grid_results(grid, tracking_uri=tracking_uri)
            per_mask, missing = results.per_mask, results.missing
        if per_mask.empty:
            return ["", f"grid '{grid.name}': no finished run yet, so no accuracy table"]
        lines = [""] + ([f"grid '{grid.name}': {grid.description}"] if grid.description else [])
        lines.append(format_headline(per_mask, unit=grid.stats.unit))
        if missing:
            lines.append(f"({len(missing)} of {len(grid.runs)} runs have no finished result: "
                         + ", ".join(k.name for k in missing[:6]) + (", ..." if len(missing) > 6 else "") + ")")
        return lines
    except Exception as err:  # the runs ran; a table that cannot be drawn is not a failed grid
        return ["", f"(no accuracy table: {type(err).__name__}: {err})"]


# --------------------------------------------------------------------------- grid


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
    from .orchestration.failstop import DEFAULT_STOP_AFTER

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

    from .grid_checks import GridFileError, check_tracking_uri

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
    from .orchestration.runs import format_outcomes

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
        from .orchestration.local import run_grid

        report = run_grid(grid, **options)
    else:
        from .orchestration.cluster import run_grid_on_cluster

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


# --------------------------------------------------------------------------- summary


@subcommand
def add_summary(subparsers: Any) -> None:
    """``summary FILE [--tracking-uri URI]``."""
    p = subparsers.add_parser(
        "summary",
        help="execute the summary notebook (tables and plots of a grid) into a summary run",
    )
    p.add_argument("file", help="grid file, e.g. params/demo.yaml")
    p.add_argument("--tracking-uri", help="MLflow tracking URI (same precedence as for grid)")
    p.add_argument("--output-dir", help="scratch root (default <repo>/outputs)")
    p.add_argument("--cell-timeout-s", type=float, help="per-cell time limit in seconds (default none)")
    p.add_argument("--log-output", action="store_true", help="echo the notebook's output")
    p.set_defaults(func=cmd_summary)


def cmd_summary(args: argparse.Namespace) -> int:
    """Execute the summary notebook; print where its outputs are."""
    from .orchestration.summary import run_summary

    grid = _load_grid(args.file)
    outcome = run_summary(
        grid,
        tracking_uri=args.tracking_uri,
        output_root=args.output_dir,
        cell_timeout_s=args.cell_timeout_s,
        log_output=args.log_output,
    )
    print(f"summary of grid '{grid.name}': {outcome.status} in {outcome.duration_s / 60:.2f} min")
    print(f"  notebook:     {outcome.notebook_path}")
    print(f"  outputs:      {outcome.output_dir}")
    print(f"  MLflow run:   {outcome.run_id} (experiment '{grid.name}')")
    print("\n".join(_store_lines(outcome.tracking_uri)))
    table = Path(outcome.output_dir) / "per_mask.csv"
    if outcome.status == "FINISHED" and table.is_file():
        import pandas as pd

        print("\n".join(_headline_lines(grid, outcome.tracking_uri, pd.read_csv(table))))
    print("\n".join(_runs_table_lines(outcome, grid.settings["evaluate"]["rates"], summary=True)))
    if outcome.status != "FINISHED":
        last = (outcome.error or "").strip().splitlines()
        _error("summary", f"the summary notebook failed: {last[-1] if last else outcome.status}")
        return EXIT_FAILED
    return EXIT_OK


# --------------------------------------------------------------------------- run


#: The one logging rule, shown by ``run --help`` (and the README).
LOGGING_RULE = (
    "Every training run is logged to MLflow the same way, whatever starts it: in the experiment "
    "named by its grid file's `name` (demo for params/demo.yaml), as a run named "
    "MODEL-augA-sN with the tags kind=run, param_hash, run_key and launcher. `grid` makes them "
    "children of one parent run per invocation; papermill, JupyterLab and `run --track` make "
    "standalone runs that `summary` and the grid's resume rule count the same. `run` without "
    "--track logs nothing (it says so)."
)


def _subject_number(text: str) -> int:
    """argparse type of ``--subject``: subjects are numbered from 1 (s1.mat)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a subject number >= 1") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: subjects are numbered from 1 (s1.mat ... s20.mat)")
    return value


@subcommand
def add_run(subparsers: Any) -> None:
    """``run --model M --augmentation A --subject N [--params FILE] [--synthetic | --data DIR] [--source NAME] [--set K=V ...]``."""
    p = subparsers.add_parser(
        "run",
        help="train and evaluate one (model, augmentation, subject) in this process",
        description="Train one model on one subject with the grid file's settings, test it under "
        "0/10/25/50/75% electrode dropout, and print its accuracy row; no notebook, no kernel. "
        + LOGGING_RULE,
    )
    p.add_argument("--model", required=True, help="cnn3d, capsnet3d or lda")
    p.add_argument("--augmentation", required=True, help="0, 0.1, 0.25, 0.5, 0.75, combined or online")
    p.add_argument("--subject", required=True, type=_subject_number, help="subject number (1-based: s1.mat)")
    p.add_argument("--session", type=_subject_number, help="training session, for a grid with grid.session "
                   "(default: its only one)")
    p.add_argument("--params", help="grid file whose settings to use (default params/demo.yaml)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--synthetic", action="store_true", help="use synthetic data (--source synthetic)")
    source.add_argument("--data", metavar="DIR", help="folder of recordings (data.folder); the source is "
                        "--source, else the first recorded source registered (database: s1.mat..s20.mat)")
    p.add_argument("--source", metavar="NAME", help="data source of robustemg.sources (data.source), "
                   "e.g. database or synthetic")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", dest="overrides",
                   help="override a setting, e.g. train.epochs=2; repeatable")
    p.add_argument("--track", action="store_true",
                   help="log the run to MLflow, in the grid file's experiment like a grid run")
    p.add_argument("--tracking-uri", help="MLflow tracking URI of a tracked run (same precedence as for grid)")
    p.set_defaults(func=cmd_run)


def _params_file(path: str | None) -> Path:
    from .orchestration.standalone import resolve_params_file
    from .paths import repo_root

    return resolve_params_file(path or str(repo_root() / "params" / "demo.yaml"))


def _run_config(args: argparse.Namespace) -> dict:
    from .config import load_run_config
    from .sources import get_source, source_names

    overrides: dict[str, Any] = {}
    name = getattr(args, "source", None)
    if name is not None and name not in source_names():
        raise UsageError(f"--source {name}: expected one of {list(source_names())}")
    if args.synthetic:
        made = [n for n in source_names() if not get_source(n).recorded]
        if name is not None and name not in made:
            raise UsageError(f"--synthetic and --source {name}: {name!r} is a recorded source")
        overrides["data.source"] = name or made[0]
    elif args.data:
        recorded = [n for n in source_names() if get_source(n).recorded]
        overrides.update({"data.source": name or recorded[0], "data.folder": str(Path(args.data).resolve())})
    elif name is not None:
        overrides["data.source"] = name
    overrides.update(parse_assignments(args.overrides, option="--set"))
    return load_run_config(
        _params_file(args.params), model=args.model, augmentation=args.augmentation,
        subject=args.subject, session=getattr(args, "session", None), overrides=overrides,
    )


def _accuracy_table(cfg: dict, accuracy_by_rate: dict) -> str:
    rates = sorted(accuracy_by_rate)
    head = ["model", "augmentation", "subject", *(f"{r:.0%}" for r in rates)]
    row = [str(cfg["model"]), str(cfg["augmentation"]), str(cfg["subject"]),
           *(f"{100 * accuracy_by_rate[r]:.1f}" for r in rates)]
    widths = [max(len(h), len(v)) for h, v in zip(head, row, strict=True)]
    line = "  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))
    values = "  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True))
    return f"accuracy (%) by test dropout rate\n{line}\n{values}"


def _input_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean bad input to ``run``/``stream`` (data, weights, settings): one line, exit 2."""
    import pickle
    import zipfile

    from .data.segments import DatabaseError

    return (DatabaseError, FileExistsError, FileNotFoundError, IsADirectoryError, PermissionError,
            pickle.UnpicklingError, zipfile.BadZipFile, EOFError)


def cmd_run(args: argparse.Namespace) -> int:
    """Run one experiment in this process and print its accuracy row."""
    from .experiment import run_experiment

    cfg = _run_config(args)
    logger = None
    if args.track:
        from .orchestration.standalone import open_standalone_run

        logger = open_standalone_run(cfg, _params_file(args.params), tracking_uri=args.tracking_uri,
                                     launcher="run")
    try:
        result = run_experiment(cfg, logger=logger, progress=True)
    except KeyboardInterrupt:
        if logger is not None:
            logger.close("KILLED")
        raise
    except _input_errors() as err:
        if logger is not None:
            logger.close("FAILED")
        _error("run", f"{type(err).__name__}: {err}")
        return EXIT_USAGE
    except Exception:
        if logger is not None:
            logger.close("FAILED")
        raise
    if logger is not None:
        logger.close("FINISHED")
        print(f"MLflow run {logger.run_id} in experiment '{cfg['grid']}' ({logger.tracking_uri})")
    else:
        print(f"not logged to MLflow (add --track to log it as a run of experiment '{cfg['grid']}')")
    print(_accuracy_table(cfg, result.accuracy_by_rate))
    if getattr(result, "faults", None) is not None:
        from .fault_protocol import format_fault_table

        print(format_fault_table(result.faults))
        print(f"fault protocol: {result.seconds['faults']:.1f} s")
    return EXIT_OK


# --------------------------------------------------------------------------- server


@subcommand
def add_server(subparsers: Any) -> None:
    """``server [--backend-store-uri URI] [--host 127.0.0.1] [--port 5000] ...``."""
    p = subparsers.add_parser(
        "server",
        help="start an MLflow tracking server (serving artifacts) for parallel or distributed grids",
        description="Start `mlflow server` with --serve-artifacts on the project's SQLite store (or the "
        "given backend: a postgresql:// URL for a cluster) and keep it running until Ctrl-C. Grids "
        "log to it with --tracking-uri http://HOST:PORT.",
    )
    p.add_argument("--backend-store-uri", metavar="URI",
                   help="run store (default $MLFLOW_BACKEND_STORE_URI, else sqlite:///<repo>/mlruns/mlflow.db; "
                   "postgresql://user:pw@host/db for clusters: set it in $MLFLOW_BACKEND_STORE_URI to keep the "
                   "password off the command line)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1; 0.0.0.0 for workers on other machines)")
    p.add_argument("--port", type=int, default=5000, help="port (default 5000; 0 picks a free one)")
    p.add_argument("--artifacts-destination", metavar="DIR_OR_URI",
                   help="where served artifacts go (default artifacts/ next to a SQLite store, else "
                   "<repo>/mlruns/artifacts)")
    p.add_argument("--server-workers", type=int, metavar="N",
                   help="server processes (default 1 for SQLite, 4 otherwise)")
    p.add_argument("--startup-timeout-s", type=float, default=120.0, help="wait this long for /health")
    p.set_defaults(func=cmd_server)


def cmd_server(args: argparse.Namespace) -> int:
    """Run the tracking server in the foreground; Ctrl-C stops it (exit 0)."""
    import socket
    import time

    from .orchestration.server import ServerError, start_server

    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: expected 0..65535")
    import os

    backend = args.backend_store_uri or os.environ.get("MLFLOW_BACKEND_STORE_URI") or None
    try:
        server = start_server(
            backend,
            host=args.host,
            port=args.port or None,
            artifacts_destination=args.artifacts_destination,
            workers=args.server_workers,
            startup_timeout_s=args.startup_timeout_s,
        )
    except (ServerError, ValueError) as err:
        from .tracking import mask_credentials, uri_password

        _error("server", mask_credentials(str(err), [uri_password(backend or "") or ""]))
        return EXIT_FAILED
    try:
        print(f"MLflow server on {server.url} (up in {server.startup_s:.1f} s)")
        if args.host in ("0.0.0.0", ""):
            print(f"  from other machines: http://{socket.getfqdn()}:{server.port}")
        print(f"  backend store: {server.masked_backend_store_uri}")
        print(f"  artifacts:     {server.artifacts_destination}")
        print(f"  log:           {server.log_path}")
        print(f"  grids:         python -m robustemg grid FILE --workers N --tracking-uri {server.url}")
        print("  Ctrl-C stops it", flush=True)
        while server.running:
            time.sleep(1.0)
        _error("server", f"the server exited with status {server.process.returncode}; log {server.log_path}:")
        print(server.log_tail(), file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("stopping the MLflow server")
        return EXIT_OK
    finally:
        server.stop()


# --------------------------------------------------------------------------- runs


@subcommand
def add_runs(subparsers: Any) -> None:
    """``runs [FILE] [--tracking-uri URI] [--close-stale]``."""
    p = subparsers.add_parser(
        "runs",
        help="list the runs still RUNNING or SCHEDULED; --close-stale ends those whose driver is gone",
        description="List the runs of the store (or of one grid file's experiment) that have not ended, "
        "with the state of the process that created them. --close-stale ends KILLED (tags stale=true, "
        "error) every one whose driver ran on this machine and no longer exists, and removes the "
        "kernel folders such drivers left in the temporary folder. Grids do the same for their own "
        "experiment when they start.",
    )
    p.add_argument("file", nargs="?", help="grid file: only its experiment (default: every experiment)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI (same precedence as for grid)")
    p.add_argument("--close-stale", action="store_true", help="end the runs whose driver is gone")
    p.set_defaults(func=cmd_runs)


def cmd_runs(args: argparse.Namespace) -> int:
    """List open runs; with --close-stale end the stale ones."""
    import time

    from .orchestration.stale import close_stale_runs, open_runs, remove_stale_kernel_dirs
    from .tracking import make_client, resolve_tracking_uri, sqlite_db_path, store_operation

    grid = _load_grid(args.file) if args.file else None
    uri = resolve_tracking_uri(args.tracking_uri, grid)
    db = sqlite_db_path(uri)
    if db is not None and not db.exists():
        print(f"no store at {uri}: nothing is running")
        return EXIT_OK
    with store_operation(uri, "list the open runs"):
        client = make_client(uri)
        ids = None
        if grid is not None:
            experiment = client.get_experiment_by_name(grid.name)
            ids = [experiment.experiment_id] if experiment is not None else []
        found = open_runs(client, ids)
    for item in found:
        print(f"  {item.describe()}")
    print(f"{len(found)} open runs ({sum(o.driver == 'gone' for o in found)} stale) in {uri}")
    if args.close_stale:
        with store_operation(uri, "close the stale runs"):
            closed = close_stale_runs(client, ids, closed_by=f"`robustemg runs --close-stale` at "
                                      f"{time.strftime('%Y-%m-%d %H:%M:%S')}")
        folders = remove_stale_kernel_dirs()
        print(f"closed {len(closed)} stale runs: KILLED" + (
            f"; removed {len(folders)} kernel folders of dead drivers" if folders else ""))
    return EXIT_OK


# --------------------------------------------------------------------------- stream


@subcommand
def add_stream(subparsers: Any) -> None:
    """``stream (--run ID|runs:/ID | --model-state PATH) [--params FILE] [--subject N] [--speed 1.0] ...``."""
    p = subparsers.add_parser(
        "stream",
        help="replay test recordings through the real-time decoder; latency and decisions",
        description="Load a trained model, replay the subject's raw test segments chunk by chunk "
        "through robustemg.realtime.StreamingDecoder (causal filter, cached trunk) and print the "
        "latency of each step and the decisions. Give a run (--run ID or runs:/ID): its model, "
        "settings, subject and weights come from MLflow. Or give a saved model file with "
        "--model-state and the grid file of its data (--params). Every model the grid trains "
        "streams, the LDA included (its features over the newest window).",
    )
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--run", "--run-id", dest="run", metavar="ID|runs:/ID",
                       help="a training run: its id or a runs:/<id>[/path to the saved model] URI")
    which.add_argument("--model-state", metavar="PATH",
                       help="a saved model (robustemg.models.save_model), an LDA's .npz or a bare state_dict (.pt)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI of --run (same precedence as for grid)")
    p.add_argument("--params", help="with --model-state: grid file the model was trained with "
                   "(default params/demo.yaml)")
    p.add_argument("--model", help="with a bare state_dict: cnn3d, capsnet3d or lda (a saved model names itself)")
    p.add_argument("--subject", type=_subject_number,
                   help="subject whose test repetitions to replay (default: the run's, else 1)")
    p.add_argument("--speed", type=float, default=1.0, help="1 = real time, 0 = as fast as possible")
    p.add_argument("--segments", type=int, help="replay only the first N test segments")
    p.add_argument("--vote-steps", type=int, default=10, help="steps in the majority decision")
    p.add_argument("--offset", default="center", help="patch offset ROW,COL (default center)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", dest="overrides",
                   help="with --model-state: override a setting of the grid file; repeatable")
    p.set_defaults(func=cmd_stream)


def _stream_model(args: argparse.Namespace) -> tuple[dict, Any, str]:
    """(config, model builder, where the model came from) for ``stream``.

    The builder takes the run's data (:class:`robustemg.experiment.RunData`) and returns
    the model with its weights: a saved model (a run's ``model/model.pt`` or a file of
    :func:`robustemg.models.save_model`) rebuilds itself from its name and
    hyper-parameters; a bare state_dict needs ``--model`` and the grid file.
    """
    import torch

    from .config import load_run_config
    from .models import load_model
    from .models.saved import model_from_payload

    if args.run is not None:
        from .orchestration.run_lookup import get_run, parse_run_reference, run_config
        from .tracking import make_client, resolve_tracking_uri

        if args.params or args.model or args.overrides:
            raise UsageError("--params, --model, --set: only with --model-state (a run brings its own settings)")
        run_id, artifact = parse_run_reference(args.run)
        uri = resolve_tracking_uri(args.tracking_uri)
        cfg = run_config(get_run(make_client(uri), run_id, uri))
        if args.subject is not None:
            cfg["subject"] = args.subject
        try:
            model = load_model(f"runs:/{run_id}/{artifact}", tracking_uri=uri)
        except ValueError as err:
            raise UsageError(str(err)) from None
        source = f"run {run_id} ({cfg['model']}-aug{cfg['augmentation']}, grid '{cfg['grid']}')"
        return cfg, lambda run: model, source
    path = Path(args.model_state)
    if not path.is_file():
        raise UsageError(f"--model-state {args.model_state}: file not found")
    source = str(path)
    saved = None
    if path.suffix == ".npz":  # an LDA's numpy.savez file (LDADecoder.save_npz)
        saved = load_model(path)
    else:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises UnpicklingError, RuntimeError, EOFError for bad files
            first = str(err).split(". ")[0].splitlines()[0] if str(err).strip() else ""
            raise UsageError(f"{path}: not a saved model or a state_dict saved with torch.save "
                             f"({type(err).__name__}: {_clip(first)})") from err
        if isinstance(state, dict) and "format" in state:
            try:
                saved = model_from_payload(state, source)
            except ValueError as err:
                raise UsageError(str(err)) from None
        elif not isinstance(state, dict) or not all(hasattr(v, "shape") for v in state.values()):
            raise UsageError(f"{path}: expected a saved model or a state_dict (a mapping of parameter "
                             f"names to tensors), found {type(state).__name__}")
    if saved is not None:
        if args.model and args.model != saved.name:
            raise UsageError(f"--model {args.model}: {path} holds a {saved.name} model")
        name = saved.name
    elif args.model:
        name = args.model
    else:
        raise UsageError(f"{path}: a bare state_dict does not say which model it is: give --model "
                         "(cnn3d, capsnet3d, lda), or save the model with robustemg.models.save_model")
    cfg = load_run_config(
        _params_file(args.params), model=name, augmentation="0", subject=args.subject or 1,
        overrides=parse_assignments(args.overrides, option="--set"),
    )
    if saved is not None:
        return cfg, lambda run: saved, source

    def build(run: Any) -> Any:
        from .experiment import make_model

        model = make_model(cfg, run)
        _load_weights(model, state, source)
        return model

    return cfg, build, source


def _clip(text: str, limit: int = 160) -> str:
    """One error detail kept to a readable length (state_dict key lists run to pages)."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _load_weights(model: Any, state: dict, source: str) -> None:
    """Load ``state`` into ``model``; a mismatch is bad input, named in one line."""
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        detail = lines[1] if len(lines) > 1 else (lines[0] if lines else "")
        patch = getattr(model, "patch", None)
        shape = (f"n_grids={model.n_grids}, patch {patch[0]}x{patch[1]} ('augment.patch'), "
                 if patch is not None else "")
        raise UsageError(
            f"{source}: the weights do not fit a {type(model).__name__} built with these settings "
            f"({shape}{_clip(detail)}); give the grid file and --set values the model was trained with "
            "(the same data source, array and patch), or use --run"
        ) from err


def cmd_stream(args: argparse.Namespace) -> int:
    """Replay a subject's test segments through the streaming decoder and print the figures."""
    try:
        return _stream(args)
    except _input_errors() as err:
        _error("stream", f"{type(err).__name__}: {err}")
        return EXIT_USAGE


def _stream(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from .experiment import load_run_data
    from .realtime import StreamingDecoder, replay

    cfg, build_model, source = _stream_model(args)
    offset = args.offset if args.offset in ("center", "centre") else tuple(
        int(v) for v in args.offset.split(",")
    )
    torch.set_num_threads(args.threads)
    name = cfg["model"]
    run = load_run_data(cfg, keep_segments=True)  # the raw test segments are replayed
    model = build_model(run)
    pre = cfg["preprocess"]
    decoder = StreamingDecoder(
        model, fs=run.segments.fs, mean=run.prepared.mean, std=run.prepared.std, offset=offset,
        low_hz=pre["low_hz"], high_hz=pre["high_hz"], order=pre["order"],
        window_samples=run.window_samples, step_samples=run.step_samples,
    )
    test = run.segments.select(np.flatnonzero(np.isin(run.segments.repetition, pre["test_repetitions"])))
    if args.segments:
        test = test.select(np.arange(min(args.segments, test.n_segments)))
    period_ms = 1e3 * run.step_samples / run.segments.fs
    print(f"{name} from {source}; subject {cfg['subject']}: {test.n_segments} raw test "
          f"segments of {test.n_samples} samples at {run.segments.fs:g} Hz; window "
          f"{run.window_samples}, step {run.step_samples} ({period_ms:.2f} ms); speed {args.speed:g}")
    report = replay(decoder, test, speed=args.speed, vote_steps=args.vote_steps)
    for row in report.segments.itertuples():
        print(f"  segment {row.segment:3d}  gesture {row.gesture + 1:2d} rep {row.repetition}  "
              f"decision {row.decision + 1:2d} {'ok' if row.correct else '--'}  "
              f"step accuracy {row.step_accuracy:6.1%} over {row.n_steps} steps")
    q = report.percentiles()
    print(f"latency per step (ms): p50 {q['p50']:.2f}  p90 {q['p90']:.2f}  p99 {q['p99']:.2f}  "
          f"max {q['max']:.2f} over {report.step_ms.size} steps (budget {period_ms:.2f} ms; "
          f"{report.late_steps} late)")
    print(f"decisions (majority of the last {args.vote_steps} steps): "
          f"{report.segments['correct'].mean():.1%} correct; per-step accuracy "
          f"{report.segments['step_accuracy'].mean():.1%}")
    return EXIT_OK


# --------------------------------------------------------------------------- ui


@subcommand
def add_ui(subparsers: Any) -> None:
    """``ui [--tracking-uri URI] [--port 5000] [--workers N]``."""
    p = subparsers.add_parser(
        "ui", help="the MLflow UI on the project's store (what `make ui` runs)",
        description="Start `mlflow ui` on 127.0.0.1 with workers sized to this machine's cores, and "
        "print the address and each experiment's runs-table link once it answers. Ctrl-C stops it.",
    )
    p.add_argument("--tracking-uri", help="store to show (same precedence as for grid)")
    p.add_argument("--host", default="127.0.0.1", help="interface (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=5000, help="port (default 5000)")
    p.add_argument("--workers", type=int, help="uvicorn workers (default: one per two cores, 1 to 4)")
    p.set_defaults(func=cmd_ui)


def cmd_ui(args: argparse.Namespace) -> int:
    """Serve the MLflow UI until Ctrl-C."""
    from .ui import main as ui_main

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: expected at least 1")
    return ui_main(args.tracking_uri, host=args.host, port=args.port, workers=args.workers)


# --------------------------------------------------------------------------- faults


@subcommand
def add_faults(subparsers: Any) -> None:
    """``faults --run-id ID [--params FILE] [--tracking-uri URI]``."""
    p = subparsers.add_parser(
        "faults",
        help="evaluate a finished run under real contact faults (from its logged model)",
        description="Load a finished run's model/model.pt (any model the grid trains, the LDA "
        "included), run the fault protocol "
        "(robustemg.fault_protocol: fault types x rates x masks x handlings, the grid file's "
        "faults: section) without retraining, log the results into that run (faults/*.csv, "
        "fault_* metrics) and print the tables.",
    )
    p.add_argument("--run-id", required=True, help="MLflow run id of a finished (model, augmentation, subject) run")
    p.add_argument("--params", help="grid file to take the settings from (default: the run's own grid file and logged settings)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI (default: the project's store)")
    p.set_defaults(func=cmd_faults)


def cmd_faults(args: argparse.Namespace) -> int:
    """Evaluate a logged run under contact faults and print its tables."""
    from .fault_protocol import format_fault_table
    from .orchestration.logged_faults import evaluate_logged_run

    try:
        cfg, result = evaluate_logged_run(args.run_id, params=args.params, tracking_uri=args.tracking_uri)
    except ValueError as err:
        raise UsageError(str(err)) from None
    print(f"{cfg['model']} augmentation {cfg['augmentation']} subject {cfg['subject']} (run {args.run_id})")
    print(format_fault_table(result))
    return EXIT_OK


# --------------------------------------------------------------------------- data


@subcommand
def add_data(subparsers: Any) -> None:
    """``data fetch flexemg [--dest DIR] [--subject N] [--base-url URL]``."""
    p = subparsers.add_parser(
        "data",
        help="fetch a public dataset (FlexEMG) and check it against the committed checksums",
        description="Data sets the grids read.",
    )
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    fetch = actions.add_parser(
        "fetch",
        help="download a dataset at its pinned commit, check every file; nothing to do when all are in place",
        description="Download what is missing or damaged of a dataset and check every file against the "
        "package's manifest of SHA-256 checksums (robustemg.data.fetch). Exit 1 if a file could not be "
        "put in place intact.",
    )
    fetch.add_argument("dataset", choices=["flexemg"], help="the dataset (GPL-3.0, never part of the repository)")
    fetch.add_argument("--dest", help="destination folder (default: $ROBUSTEMG_FLEXEMG, else data/flexemg)")
    fetch.add_argument("--subject", type=int, action="append", dest="subjects",
                       help="only this subject (repeatable; default all three)")
    fetch.add_argument("--base-url", help="download from <URL><path> instead of GitHub at the pinned commit "
                       "(also $ROBUSTEMG_FLEXEMG_URL)")
    fetch.add_argument("--manifest", help="checksums file to check against (default: the package's)")
    fetch.set_defaults(func=cmd_data_fetch)


def cmd_data_fetch(args: argparse.Namespace) -> int:
    """Fetch and check; the report on stdout, failures by name."""
    from .data.fetch import fetch_flexemg

    try:
        report = fetch_flexemg(args.dest, subjects=args.subjects, base_url=args.base_url,
                               manifest=args.manifest, progress=sys.stderr.isatty())
    except (ValueError, OSError) as err:
        raise UsageError(str(err)) from None
    print("\n".join(report.lines()))
    return EXIT_OK if report.ok else EXIT_FAILED


# --------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    """The parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="python -m robustemg",
        description="HD-sEMG gesture decoding robust to electrode dropout: grids, summaries, single runs.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in _REGISTRARS:
        register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run the subcommand; returns the exit status.

    SIGTERM and SIGHUP raise :class:`robustemg.orchestration.signals.Terminated`
    (a KeyboardInterrupt) while the subcommand runs, so they clean up like Ctrl-C.
    """
    from .config import ConfigError
    from .orchestration.notebook import NotebookError
    from .orchestration.signals import Terminated, exit_status, terminate_as_interrupt
    from .tracking import StoreError

    parser = build_parser()
    args = parser.parse_args(argv)
    # MLflow logs every failed SQL statement with its 100-line traceback before raising;
    # the commands report a failing store in one line (tracking.StoreError) instead.
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
    try:
        with terminate_as_interrupt():
            return args.func(args)
    except (ConfigError, NotebookError, UsageError, StoreError) as err:
        _error(args.command, str(err))
        return EXIT_USAGE
    except KeyboardInterrupt as interrupt:
        _error(args.command, str(interrupt) if isinstance(interrupt, Terminated) else "interrupted")
        return exit_status(interrupt)
