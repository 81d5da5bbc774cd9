"""An ``mlflow server`` for concurrent runs: start it, wait until it answers, stop it.

Parallel or distributed grids log through a tracking server instead of
writing SQLite directly: SQLite takes one writer at a time, and many
processes that each open the database fight over its lock ("database is
locked"). A server with one worker process serialises every write in one
place; a PostgreSQL backend (clusters) takes concurrent writers itself.

The server also serves artifacts (``--serve-artifacts``) from
``--artifacts-destination``, so workers on other machines upload through
HTTP and need no shared filesystem for experiments created through the
server (their artifact root is ``mlflow-artifacts:/``). Experiments created
earlier straight on the SQLite store keep their ``file://`` artifact root,
which only processes on the machine that holds the store can write.

The server runs in its own process group (``start_new_session``) so that
:meth:`MlflowServer.stop` ends the uvicorn worker it forks as well. The group
is led by a guard (:mod:`robustemg.orchestration.guard`) that ends it when the
process that started the server is gone, even after a SIGKILL no handler sees:
a server never outlives its starter, nor holds its port afterwards. A server
log in the temporary folder is removed when the server stops.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO

from ..core.paths import repo_root
from ..experiment.tracking import (
    absolute_sqlite,
    artifact_root,
    default_tracking_uri,
    mask_credentials,
    sqlite_db_path,
    uri_password,
)
from .guard import guard_command

__all__ = [
    "LOOPBACK",
    "ServerError",
    "free_port",
    "port_in_use",
    "default_artifacts_destination",
    "server_command",
    "server_environment",
    "is_healthy",
    "wait_until_healthy",
    "MlflowServer",
    "start_server",
]

#: The host every helper defaults to: reachable from this machine only.
LOOPBACK = "127.0.0.1"
# Environment the server starts with unless the caller's environment sets it:
# MLflow 3's job runner forks about seven huey consumers the grid never uses,
# which slows the start on a small machine.
_SERVER_ENV_DEFAULTS = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
# What uvicorn prints when the port was taken between free_port() and bind().
_PORT_TAKEN = ("address already in use", "errno 98", "errno 48")
_LOG_TAIL_CHARS = 3000


class ServerError(RuntimeError):
    """The server exited, never answered, or cannot be started with these settings."""


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that is free on ``host`` right now (the OS picks it).

    Another process may take it before the caller binds it; :func:`start_server`
    retries with a new port when that happens.

    Parameters
    ----------
    host : str
        Interface to probe, default loopback.

    Returns
    -------
    int
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def port_in_use(host: str, port: int) -> bool:
    """Whether something listens on ``host:port`` now (a socket in TIME_WAIT does not count)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            sock.bind((LOOPBACK if host in ("0.0.0.0", "") else host, int(port)))
        except OSError:
            return True
    return False


def default_artifacts_destination(backend_store_uri: str) -> Path:
    """Where a server on ``backend_store_uri`` stores proxied artifacts.

    ``artifacts/`` next to a SQLite database (the project's ``mlruns/artifacts``
    for the default store), else ``<repo>/mlruns/artifacts``.
    """
    root = artifact_root(backend_store_uri)
    return root if root is not None else repo_root() / "mlruns" / "artifacts"


def server_command(
    backend_store_uri: str,
    *,
    host: str = LOOPBACK,
    port: int = 5000,
    artifacts_destination: str | os.PathLike | None = None,
    workers: int | None = None,
    extra_args: Sequence[str] = (),
) -> list[str]:
    """The ``mlflow server`` command line (argv list) for these settings.

    Parameters
    ----------
    backend_store_uri : str
        ``sqlite:///<abs path>`` or a database URL such as
        ``postgresql://user:pw@host/db``.
    host : str
        Interface to bind; ``0.0.0.0`` makes it reachable from other machines.
    port : int
        1..65535.
    artifacts_destination : path or URI, optional
        Root of served artifacts (default :func:`default_artifacts_destination`).
    workers : int, optional
        Server worker processes; default 1 for SQLite (one writer, no lock
        contention between server processes) and 4 otherwise.
    extra_args : sequence of str
        Appended verbatim (e.g. ``["--allowed-hosts", "gpu1,gpu2"]``).

    Returns
    -------
    list of str

    Raises
    ------
    ValueError
        For an empty URI, a port outside 1..65535 or fewer than 1 worker.
    """
    if not backend_store_uri:
        raise ValueError(f"backend_store_uri = {backend_store_uri!r}: expected a database URI")
    if not 1 <= int(port) <= 65535:
        raise ValueError(f"port = {port}: expected 1..65535")
    is_sqlite = backend_store_uri.startswith("sqlite:")
    n_workers = (1 if is_sqlite else 4) if workers is None else int(workers)
    if n_workers < 1:
        raise ValueError(f"workers = {workers}: expected at least 1")
    destination = artifacts_destination or default_artifacts_destination(backend_store_uri)
    destination = str(destination)
    if "://" not in destination:  # a local folder: absolute, since the server's cwd differs
        destination = str(Path(destination).resolve())
    # The backend URI (it may hold a database password) goes through the environment,
    # never argv, which any user can read with ps: see server_environment.
    return [
        sys.executable, "-m", "mlflow", "server",
        "--serve-artifacts",
        "--artifacts-destination", destination,
        "--host", host,
        "--port", str(int(port)),
        "--workers", str(n_workers),
        *extra_args,
    ]


def server_environment(backend_store_uri: str) -> dict[str, str]:
    """The environment that gives ``mlflow server`` its backend store (``MLFLOW_BACKEND_STORE_URI``).

    ``mlflow server`` reads ``--backend-store-uri`` from this variable; the environment of a
    process is readable by its owner only (``/proc/PID/environ`` is mode 0400), its argv by all.
    """
    return {"MLFLOW_BACKEND_STORE_URI": backend_store_uri}


def is_healthy(url: str, timeout_s: float = 2.0) -> bool:
    """Whether ``GET <url>/health`` answers 200 within ``timeout_s`` seconds."""
    try:
        with urllib.request.urlopen(f"{url.rstrip('/')}/health", timeout=timeout_s) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def wait_until_healthy(
    url: str,
    timeout_s: float = 120.0,
    *,
    process: subprocess.Popen | None = None,
    poll_s: float = 0.25,
) -> float:
    """Poll ``<url>/health`` until it answers; returns the seconds waited.

    Parameters
    ----------
    url : str
        ``http://host:port`` of the server.
    timeout_s : float
        Give up after this long.
    process : subprocess.Popen, optional
        The server process: if it exits first, waiting stops at once.
    poll_s : float
        Pause between polls.

    Raises
    ------
    ServerError
        If ``process`` exited, or nothing answered within ``timeout_s``.
    """
    if timeout_s <= 0:
        raise ValueError(f"timeout_s = {timeout_s}: expected a value > 0")
    start = time.monotonic()
    while True:
        if process is not None and process.poll() is not None:
            raise ServerError(f"the MLflow server at {url} exited with status {process.returncode} before answering")
        if is_healthy(url, timeout_s=min(2.0, timeout_s)):
            return time.monotonic() - start
        if time.monotonic() - start > timeout_s:
            raise ServerError(f"the MLflow server at {url} did not answer /health within {timeout_s:g} s")
        time.sleep(poll_s)


class MlflowServer:
    """A running ``mlflow server`` started by :func:`start_server`; a context manager.

    Attributes
    ----------
    backend_store_uri : str
    host : str
    port : int
    artifacts_destination : str
    process : subprocess.Popen
    log_path : Path
        The server's stdout and stderr.
    startup_s : float
        Seconds from start until ``/health`` answered.
    remove_log : bool
        Whether :meth:`stop` removes the log (a temporary file).
    """

    def __init__(
        self,
        *,
        backend_store_uri: str,
        host: str,
        port: int,
        artifacts_destination: str,
        process: subprocess.Popen,
        log_path: Path,
        log_file: IO[bytes] | None = None,
        startup_s: float = 0.0,
        remove_log: bool = False,
    ):
        self.backend_store_uri = backend_store_uri
        self.host = host
        self.port = port
        self.artifacts_destination = artifacts_destination
        self.process = process
        self.log_path = log_path
        self.startup_s = startup_s
        self.remove_log = remove_log
        self._log_file = log_file

    @property
    def url(self) -> str:
        """``http://host:port``, the tracking URI clients use (0.0.0.0 is reached via loopback)."""
        host = LOOPBACK if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"

    @property
    def running(self) -> bool:
        """Whether the server process is still alive."""
        return self.process.poll() is None

    def log_tail(self, n_chars: int = _LOG_TAIL_CHARS) -> str:
        """The end of the server's log (for error messages)."""
        try:
            return self.log_path.read_text(errors="replace")[-n_chars:]
        except OSError:
            return ""

    def stop(self, timeout_s: float = 15.0) -> int | None:
        """Stop the server and its worker processes; returns the exit status.

        SIGTERM goes to the whole process group (uvicorn's worker too); what is
        still alive after ``timeout_s`` gets SIGKILL. A temporary log is removed.
        Stopping twice is harmless.
        """
        if self.process.poll() is None:
            _signal_group(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                _signal_group(self.process.pid, signal.SIGKILL)
                self.process.wait(timeout=timeout_s)
        # The group may outlive its leader (a uvicorn worker that ignored SIGTERM).
        _signal_group(self.process.pid, signal.SIGKILL)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        if self.remove_log:
            self.log_path.unlink(missing_ok=True)
        return self.process.returncode

    def __enter__(self) -> MlflowServer:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.stop()

    @property
    def masked_backend_store_uri(self) -> str:
        """The backend store URI with its password (if any) shown as ``***``, for messages."""
        return mask_credentials(self.backend_store_uri)

    def __repr__(self) -> str:
        state = "running" if self.running else f"exited ({self.process.returncode})"
        return f"MlflowServer({self.url}, backend={self.masked_backend_store_uri!r}, {state})"


def _signal_group(pid: int, sig: signal.Signals) -> None:
    try:
        os.killpg(pid, sig)  # the leader's pid is the group id (start_new_session)
    except (ProcessLookupError, PermissionError):
        pass


def start_server(
    backend_store_uri: str | None = None,
    *,
    host: str = LOOPBACK,
    port: int | None = None,
    artifacts_destination: str | os.PathLike | None = None,
    workers: int | None = None,
    startup_timeout_s: float = 120.0,
    log_path: str | os.PathLike | None = None,
    env: Mapping[str, str] | None = None,
    extra_args: Sequence[str] = (),
    max_port_tries: int = 3,
) -> MlflowServer:
    """Start ``mlflow server`` and return once it answers ``/health``.

    Parameters
    ----------
    backend_store_uri : str, optional
        Default: the project's SQLite store (``mlruns/mlflow.db``). A SQLite
        store's folder is created if missing.
    host : str
        Interface to bind (default loopback).
    port : int, optional
        Default: a free port (retried up to ``max_port_tries`` times if another
        process takes it first). An explicit port that something already
        listens on raises at once (its ``/health`` might answer for a server
        that is not this one).
    artifacts_destination : path or URI, optional
        See :func:`server_command`.
    workers : int, optional
        See :func:`server_command`.
    startup_timeout_s : float
        How long to wait for ``/health`` (a loaded machine needs tens of seconds).
    log_path : path, optional
        Server log (default: a temporary file, removed when the server stops;
        a failed start quotes its end in the error).
    env : mapping, optional
        Extra environment variables of the server process.
    extra_args : sequence of str
        Appended to the command line.
    max_port_tries : int

    Returns
    -------
    MlflowServer
        Stop it with :meth:`MlflowServer.stop` (or use it as a context manager).

    Raises
    ------
    ServerError
        If the port is taken, or the server exits or does not answer in time
        (the message ends with its log).
    """
    # A relative SQLite path would be read against the server's cwd (the log folder).
    uri = absolute_sqlite(backend_store_uri) if backend_store_uri else default_tracking_uri()
    db = sqlite_db_path(uri)
    if db is not None:
        db.parent.mkdir(parents=True, exist_ok=True)
    destination = artifacts_destination or default_artifacts_destination(uri)
    if "://" not in str(destination):
        Path(destination).mkdir(parents=True, exist_ok=True)
    if port is not None and port_in_use(host, port):
        raise ServerError(
            f"port {port} on {host} is already in use (another server, perhaps one left running); "
            "stop it or choose another --port"
        )
    tries = 1 if port is not None else max(1, int(max_port_tries))
    last_error: ServerError | None = None
    for _ in range(tries):
        chosen = int(port) if port is not None else free_port(LOOPBACK if host in ("0.0.0.0", "") else host)
        server = _launch(uri, host, chosen, destination, workers, log_path, env, extra_args)
        try:
            server.startup_s = wait_until_healthy(server.url, startup_timeout_s, process=server.process)
            return server
        except ServerError as err:
            tail = server.log_tail()
            where = "" if server.remove_log else f" {server.log_path}"
            server.stop()
            secrets = [uri_password(uri) or ""]
            last_error = ServerError(mask_credentials(f"{err}; backend {uri}; log{where}:\n{tail}", secrets))
            if port is None and any(m in tail.lower() for m in _PORT_TAKEN):
                continue  # someone took the free port first: try another
            raise last_error from None
    assert last_error is not None
    raise last_error


def _launch(
    uri: str,
    host: str,
    port: int,
    destination: str | os.PathLike,
    workers: int | None,
    log_path: str | os.PathLike | None,
    env: Mapping[str, str] | None,
    extra_args: Sequence[str],
) -> MlflowServer:
    command = server_command(
        uri, host=host, port=port, artifacts_destination=destination, workers=workers, extra_args=extra_args
    )
    temporary = log_path is None
    if log_path is None:
        handle, name = tempfile.mkstemp(prefix=f"mlflow-server-{port}-", suffix=".log")
        os.close(handle)
        path = Path(name)
    else:
        path = Path(log_path)
        path.parent.mkdir(parents=True, exist_ok=True)
    full_env = {**_SERVER_ENV_DEFAULTS, **os.environ, **dict(env or {}), **server_environment(uri)}
    log_file = path.open("ab")
    # The guard leads the group and ends it if this process dies without stopping it.
    remove = [str(path)] if temporary else []
    process = subprocess.Popen(
        guard_command(os.getpid(), command, remove=remove),
        stdout=log_file,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=full_env,
        cwd=str(path.parent),  # MLflow may write ./mlartifacts or ./mlruns defaults: keep them out of the repo
        start_new_session=True,
    )
    return MlflowServer(
        backend_store_uri=uri,
        host=host,
        port=port,
        artifacts_destination=command[command.index("--artifacts-destination") + 1],
        process=process,
        log_path=path,
        log_file=log_file,
        remove_log=temporary,
    )
