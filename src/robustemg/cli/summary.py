"""The ``summary`` subcommand: ``summary FILE [--tracking-uri URI]``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from robustemg.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    _error,
    _headline_lines,
    _load_grid,
    _runs_table_lines,
    _store_lines,
    subcommand,
)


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
    from ..orchestration.summary import run_summary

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
