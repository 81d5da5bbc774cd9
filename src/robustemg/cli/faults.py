"""The ``faults`` subcommand: ``faults --run-id ID [--params FILE] [--tracking-uri URI]``."""

from __future__ import annotations

import argparse
from typing import Any

from robustemg.cli.common import EXIT_OK, UsageError, subcommand


@subcommand
def add_faults(subparsers: Any) -> None:
    """``faults --run-id ID [--params FILE] [--tracking-uri URI]``."""
    p = subparsers.add_parser(
        "faults",
        help="evaluate a finished run under real contact faults (from its logged model)",
        description="Load a finished run's model/model.pt (any model the grid trains, the LDA "
        "included), run the fault protocol "
        "(robustemg.faults.protocol: fault types x rates x masks x handlings, the grid file's "
        "faults: section) without retraining, log the results into that run (faults/*.csv, "
        "fault_* metrics) and print the tables.",
    )
    p.add_argument("--run-id", required=True, help="MLflow run id of a finished (model, augmentation, subject) run")
    p.add_argument("--params", help="grid file to take the settings from (default: the run's own grid file and logged settings)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI (default: the project's store)")
    p.set_defaults(func=cmd_faults)


def cmd_faults(args: argparse.Namespace) -> int:
    """Evaluate a logged run under contact faults and print its tables."""
    from ..faults.protocol import format_fault_table
    from ..orchestration.logged_faults import evaluate_logged_run

    try:
        cfg, result = evaluate_logged_run(args.run_id, params=args.params, tracking_uri=args.tracking_uri)
    except ValueError as err:
        raise UsageError(str(err)) from None
    print(f"{cfg['model']} augmentation {cfg['augmentation']} subject {cfg['subject']} (run {args.run_id})")
    print(format_fault_table(result))
    return EXIT_OK
