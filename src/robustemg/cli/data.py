"""The ``data`` subcommand: ``data fetch flexemg [--dest DIR] [--subject N] [--base-url URL]``."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from robustemg.cli.common import EXIT_FAILED, EXIT_OK, UsageError, subcommand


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
    from ..data.fetch import fetch_flexemg

    try:
        report = fetch_flexemg(args.dest, subjects=args.subjects, base_url=args.base_url,
                               manifest=args.manifest, progress=sys.stderr.isatty())
    except (ValueError, OSError) as err:
        raise UsageError(str(err)) from None
    print("\n".join(report.lines()))
    return EXIT_OK if report.ok else EXIT_FAILED
