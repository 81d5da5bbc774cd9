"""The MLflow UI on the project's store, sized for the machine, with direct links once it is up.

``make ui`` runs :func:`main` (``python -m robustemg ui``): ``mlflow ui`` on
127.0.0.1 with uvicorn workers from the core count (one per two cores, 1 to 4)
and MLflow's job runner off (it serves GenAI judges this project has none
of, and starts a consumer per core). When ``/health`` answers it prints the
UI's address and each experiment's runs-table link
(``#/experiments/<id>/runs``), which skips MLflow's GenAI overview page.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.request

__all__ = ["ui_workers", "ui_command", "ui_environment", "wait_until_up", "experiment_links", "port_in_use", "existing_ui",
           "is_noise", "main"]

# Lines `mlflow ui` prints that say nothing to a user of this project: the registry store
# (the same SQLite file), the default security middleware (localhost only, as wanted),
# and uvicorn's access log (one line per request the page makes).
_NOISE = (
    re.compile(r"^Registry store URI not provided"),
    re.compile(r"^\[MLflow\] Security middleware enabled with default settings"),
    re.compile(r"StarletteDeprecationWarning|^\s+from starlette\.middleware\.wsgi import"),
    re.compile(r"INFO:\s+\S+:\d+ - \"[A-Z]+ "),
)
# starlette.middleware.wsgi's deprecation, raised when MLflow's app imports it (every worker).
_QUIET_WARNINGS = "ignore:starlette.middleware.wsgi is deprecated"


def ui_workers(n_cores: int | None = None) -> int:
    """Uvicorn workers for a machine of ``n_cores`` (default: this one): one per two cores, 1..4."""
    n = n_cores if n_cores is not None else (os.cpu_count() or 1)
    return max(1, min(4, n // 2))


def ui_command(tracking_uri: str, artifact_root: str | None, host: str, port: int, workers: int) -> list[str]:
    """The ``mlflow ui`` command line; its store comes from :func:`ui_environment`.

    The store URI (a database URL may hold a password) is never on the command line,
    which every user can read with ``ps``; ``tracking_uri`` is checked, not passed.
    """
    if not tracking_uri:
        raise ValueError(f"tracking_uri = {tracking_uri!r}: expected the store to show")
    command = [sys.executable, "-m", "mlflow", "ui", "--host", host, "--port", str(port),
               "--workers", str(workers)]
    if artifact_root is not None:
        command += ["--default-artifact-root", artifact_root]
    return command


def ui_environment(tracking_uri: str) -> dict[str, str]:
    """What gives ``mlflow ui`` its store: ``MLFLOW_BACKEND_STORE_URI`` and ``MLFLOW_REGISTRY_STORE_URI``.

    The environment is readable by the owner only, unlike argv.
    """
    # The registry store is the same file; named, so mlflow does not print that it is missing.
    return {"MLFLOW_BACKEND_STORE_URI": tracking_uri, "MLFLOW_REGISTRY_STORE_URI": tracking_uri}


def wait_until_up(url: str, process: subprocess.Popen, timeout_s: float = 180.0) -> float:
    """Seconds until ``url/health`` answers; raises RuntimeError if the server exits or times out."""
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        if process.poll() is not None:
            raise RuntimeError(f"mlflow ui exited with status {process.returncode} before answering")
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as response:
                if response.status == 200:
                    return time.monotonic() - start
        except OSError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"mlflow ui did not answer {url}/health within {timeout_s:.0f} s")


def experiment_links(tracking_uri: str, url: str) -> list[str]:
    """One ``name: runs-table link`` line per experiment with runs (none for a missing store)."""
    from ..experiment.tracking import make_client, runs_table_url, set_accuracy_view, sqlite_db_path

    db = sqlite_db_path(tracking_uri)
    if db is not None and not db.exists():
        return []
    client = make_client(tracking_uri)
    lines = []
    for experiment in client.search_experiments():
        if experiment.name == "Default" and not client.search_runs([experiment.experiment_id], max_results=1):
            continue
        try:  # an experiment made before the saved view existed gets it (the link opens it)
            set_accuracy_view(client, experiment.experiment_id)
        except Exception:  # a read-only store: the link still opens the plain table
            pass
        lines.append(f"  {experiment.name}: {runs_table_url(url, experiment.experiment_id)}")
    return lines


def port_in_use(host: str, port: int, timeout_s: float = 1.0) -> bool:
    """Whether something accepts TCP connections on ``host:port``."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _get(url: str, timeout_s: float = 3.0) -> str | None:
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response:
            return response.read(100_000).decode("utf-8", "replace") if response.status == 200 else None
    except (OSError, ValueError):
        return None


def existing_ui(url: str, tracking_uri: str) -> str:
    """What answers on ``url``: ``"ours"`` (an MLflow UI on this store), ``"mlflow"`` (another store), ``"other"``.

    An MLflow server answers ``/health`` with ``OK``; it shows this store when its
    experiments (id, name and creation time: two stores share ids and names) are this store's.
    """
    import json

    if (_get(f"{url}/health") or "").strip() != "OK":
        return "other"
    body = _get(f"{url}/ajax-api/2.0/mlflow/experiments/search?max_results=1000")
    if body is None:
        return "mlflow"
    try:
        theirs = {(e["experiment_id"], e["name"], int(e.get("creation_time", -1)))
                  for e in json.loads(body).get("experiments", [])}
    except (ValueError, KeyError, TypeError):
        return "mlflow"
    from ..experiment.tracking import make_client, sqlite_db_path

    db = sqlite_db_path(tracking_uri)
    if db is not None and not db.exists():
        return "mlflow"
    ours = {(e.experiment_id, e.name, int(e.creation_time or -1)) for e in make_client(tracking_uri).search_experiments()}
    return "ours" if theirs == ours else "mlflow"


def is_noise(line: str) -> bool:
    """Whether a line of `mlflow ui` output is one of the known uninformative ones (see ``_NOISE``)."""
    return any(p.search(line) for p in _NOISE)


def _echo_filtered(stream, out=None) -> None:
    """Copy the server's output to ``out`` (stderr), dropping :func:`is_noise` lines."""
    out = out or sys.stderr
    for raw in iter(stream.readline, b""):
        line = raw.decode("utf-8", "replace")
        if not is_noise(line):
            out.write(line)
            out.flush()


def main(tracking_uri: str | None = None, host: str = "127.0.0.1", port: int = 5000,
         workers: int | None = None) -> int:
    """Serve the UI until Ctrl-C; returns an exit status.

    When ``host:port`` is taken: by this store's UI, its links are printed and 0 is
    returned; by anything else, one line says so and suggests ``--port`` (exit 1).
    """
    from ..experiment.tracking import artifact_root, resolve_tracking_uri

    uri = resolve_tracking_uri(tracking_uri)
    url = f"http://{host}:{port}"
    if port_in_use(host, port):
        what = existing_ui(url, uri)
        if what == "ours":
            print(f"MLflow UI already up on {url} (store {uri}); not starting another")
            _print_links(uri, url)
            return 0
        who = "another MLflow UI (of another store)" if what == "mlflow" else "something else (not an MLflow UI)"
        print(f"robustemg ui: error: {host}:{port} is taken by {who}; start it on a free port with "
              f"--port {port + 1}, or stop what holds {port}", file=sys.stderr)
        return 1
    root = artifact_root(uri)
    n = workers or ui_workers()
    warnings = ",".join(filter(None, [os.environ.get("PYTHONWARNINGS"), _QUIET_WARNINGS]))
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "PYTHONWARNINGS": warnings,
           **ui_environment(uri)}
    from .signals import terminate_as_interrupt

    # Its own process group: `mlflow ui` starts uvicorn workers, which must stop with it.
    process = subprocess.Popen(ui_command(uri, None if root is None else str(root), host, port, n), env=env,
                               start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    threading.Thread(target=_echo_filtered, args=(process.stdout,), daemon=True).start()
    with terminate_as_interrupt():
        return _serve(process, uri, url, n)


def _print_links(uri: str, url: str) -> None:
    links = experiment_links(uri, url)
    if links:
        print("runs tables (the accuracy view: every training run with its acc_* columns):")
        print("\n".join(links))


def _serve(process: subprocess.Popen, uri: str, url: str, n: int) -> int:
    from ..experiment.tracking import mask_credentials, uri_password

    try:
        seconds = wait_until_up(url, process)
        print(f"MLflow UI up on {url} after {seconds:.0f} s ({n} worker(s), store {mask_credentials(uri)})")
        _print_links(uri, url)
        print("Ctrl-C stops it", flush=True)
        return process.wait()
    except KeyboardInterrupt:
        return 0
    except RuntimeError as err:
        print(f"robustemg ui: error: {mask_credentials(str(err), [uri_password(uri) or ''])}", file=sys.stderr)
        return 1
    finally:
        _stop_group(process)


def _stop_group(process: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGTERM the server's process group, then SIGKILL what is left after ``timeout_s``."""
    import signal

    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            return
        try:
            process.wait(timeout=timeout_s)
            return
        except subprocess.TimeoutExpired:
            continue
