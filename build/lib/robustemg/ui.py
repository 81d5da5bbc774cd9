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
import subprocess
import sys
import time
import urllib.request

__all__ = ["ui_workers", "ui_command", "wait_until_up", "experiment_links", "main"]


def ui_workers(n_cores: int | None = None) -> int:
    """Uvicorn workers for a machine of ``n_cores`` (default: this one): one per two cores, 1..4."""
    n = n_cores if n_cores is not None else (os.cpu_count() or 1)
    return max(1, min(4, n // 2))


def ui_command(tracking_uri: str, artifact_root: str | None, host: str, port: int, workers: int) -> list[str]:
    """The ``mlflow ui`` command line."""
    command = [sys.executable, "-m", "mlflow", "ui", "--host", host, "--port", str(port),
               "--workers", str(workers), "--backend-store-uri", tracking_uri]
    if artifact_root is not None:
        command += ["--default-artifact-root", artifact_root]
    return command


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
    from .tracking import make_client, runs_table_url, sqlite_db_path

    db = sqlite_db_path(tracking_uri)
    if db is not None and not db.exists():
        return []
    client = make_client(tracking_uri)
    lines = []
    for experiment in client.search_experiments():
        if experiment.name == "Default" and not client.search_runs([experiment.experiment_id], max_results=1):
            continue
        lines.append(f"  {experiment.name}: {runs_table_url(url, experiment.experiment_id)}")
    return lines


def main(tracking_uri: str | None = None, host: str = "127.0.0.1", port: int = 5000,
         workers: int | None = None) -> int:
    """Serve the UI until Ctrl-C; returns an exit status."""
    from .tracking import artifact_root, resolve_tracking_uri

    uri = resolve_tracking_uri(tracking_uri)
    root = artifact_root(uri)
    n = workers or ui_workers()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    from .orchestration.signals import terminate_as_interrupt

    # Its own process group: `mlflow ui` starts uvicorn workers, which must stop with it.
    process = subprocess.Popen(ui_command(uri, None if root is None else str(root), host, port, n), env=env,
                               start_new_session=True)
    url = f"http://{host}:{port}"
    with terminate_as_interrupt():
        return _serve(process, uri, url, n)


def _serve(process: subprocess.Popen, uri: str, url: str, n: int) -> int:
    try:
        seconds = wait_until_up(url, process)
        print(f"MLflow UI up on {url} after {seconds:.0f} s ({n} worker(s), store {uri})")
        links = experiment_links(uri, url)
        if links:
            print("runs tables (the grid's runs, acc_* under Columns; a grid's runs under its parent row):")
            print("\n".join(links))
        print("Ctrl-C stops it", flush=True)
        return process.wait()
    except KeyboardInterrupt:
        return 0
    except RuntimeError as err:
        print(f"robustemg ui: error: {err}", file=sys.stderr)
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
