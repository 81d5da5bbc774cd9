"""The ``ui`` subcommand: ``ui [--tracking-uri URI] [--port 5000] [--workers N]``."""

from __future__ import annotations

import argparse
from typing import Any

from robustemg.cli.common import UsageError, subcommand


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
    from ..orchestration.ui import main as ui_main

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: expected at least 1")
    return ui_main(args.tracking_uri, host=args.host, port=args.port, workers=args.workers)
