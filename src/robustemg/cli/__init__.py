"""The command line: ``python -m robustemg COMMAND ...``.

Each subcommand is a module of this package (``robustemg.cli.grid``, ...) with an
``add_<name>(subparsers)`` function registered with :func:`subcommand`; it adds its
parser and sets ``func`` to the function that runs it and returns the exit status. ``server`` and ``stream``
(:func:`add_stream`) are added the same way.

Exit statuses: 0 success, 1 some run failed, 2 bad input (a missing grid file,
a bad ``--only`` key, a notebook without its parameters) or a failing MLflow
store, 128 + N stopped by signal N: 130 Ctrl-C (SIGINT), 143 SIGTERM, 129
SIGHUP. SIGTERM and SIGHUP are handled like Ctrl-C (runs end KILLED, servers
and clusters stop).
"""

from __future__ import annotations

import argparse
import importlib
import logging
from collections.abc import Sequence

from robustemg.cli.common import (
    _REGISTRARS,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    _error,
    parse_assignments,
    parse_only,
    subcommand,
)

__all__ = [
    "main",
    "build_parser",
    "subcommand",
    "parse_assignments",
    "parse_only",
    "UsageError",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_USAGE",
]

# Importing a subcommand's module registers it (``@subcommand``); this order is --help's.
SUBCOMMANDS = ("grid", "summary", "run", "server", "runs", "stream", "ui", "faults", "data")
for _name in SUBCOMMANDS:
    importlib.import_module(f"{__name__}.{_name}")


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
    from ..experiment.config import ConfigError
    from ..experiment.tracking import StoreError
    from ..orchestration.notebook import NotebookError
    from ..orchestration.signals import Terminated, exit_status, terminate_as_interrupt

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
