"""The ``server`` subcommand.

``server [--backend-store-uri URI] [--host 127.0.0.1] [--port 5000] ...``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from robustemg.cli.common import EXIT_FAILED, EXIT_OK, UsageError, _error, subcommand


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

    from ..orchestration.server import ServerError, start_server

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
        from ..experiment.tracking import mask_credentials, uri_password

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
