"""The ``runs`` subcommand: ``runs [FILE] [--tracking-uri URI] [--close-stale]``."""

from __future__ import annotations

import argparse
from typing import Any

from robustemg.cli.common import EXIT_OK, _load_grid, subcommand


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

    from ..experiment.tracking import (
        make_client,
        resolve_tracking_uri,
        sqlite_db_path,
        store_operation,
    )
    from ..orchestration.stale import close_stale_runs, open_runs, remove_stale_kernel_dirs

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
