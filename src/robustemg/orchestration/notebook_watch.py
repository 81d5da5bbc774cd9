"""Finish a notebook-created run after its kernel exits: attach the notebook, end an open run.

Started by :func:`robustemg.orchestration.notebook_run.open_notebook_run` as
``python -m robustemg.orchestration.notebook_watch --kernel-pid P --run-id R
[--notebook OUT.ipynb]`` with the store in ``$MLFLOW_TRACKING_URI`` (a database
password stays off the command line). Papermill writes the finished
notebook only after the kernel has shut down, so only a process outside the
kernel can attach it. Once the kernel is gone the watcher waits for
papermill's final write (``metadata.papermill.end_time``), logs the notebook
and its HTML view under ``notebook/``, and ends the run if the notebook left
it RUNNING: FAILED (with the error) when a cell raised, else KILLED.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

__all__ = ["wait_for_exit", "wait_for_final_notebook", "finish_run", "main"]


def wait_for_exit(pid: int, poll_s: float = 0.5) -> None:
    """Block until process ``pid`` has exited."""
    import psutil

    while True:
        try:
            process = psutil.Process(pid)
            if process.status() == psutil.STATUS_ZOMBIE:
                return
        except psutil.NoSuchProcess:
            return
        time.sleep(poll_s)


def wait_for_final_notebook(path: Path, timeout_s: float = 60.0, poll_s: float = 0.25):
    """The notebook once papermill has recorded its ``end_time`` (or the last copy seen)."""
    import nbformat

    deadline = time.monotonic() + timeout_s
    nb = None
    while time.monotonic() < deadline:
        if path.is_file():
            try:
                nb = nbformat.read(path, as_version=4)
                if nb.metadata.get("papermill", {}).get("end_time"):
                    return nb
            except Exception:  # caught mid-write: read again
                pass
        time.sleep(poll_s)
    return nb


def _notebook_error(nb) -> str | None:
    """The first error output of the notebook, as ``ename: evalue``."""
    for cell in nb.cells if nb is not None else []:
        for output in cell.get("outputs", []):
            if output.get("output_type") == "error":
                return f"{output.get('ename')}: {output.get('evalue')}"
    return None


def finish_run(run_id: str, tracking_uri: str, notebook: Path | None) -> str:
    """Attach the notebook (when there is one) and end the run if still open; returns its status."""
    from ..experiment.tracking import TERMINAL_STATUSES, make_client
    from .notebook_html import log_notebook_html

    client = make_client(tracking_uri)
    nb = wait_for_final_notebook(notebook) if notebook is not None else None
    if nb is not None:
        assert notebook is not None  # nb was read from it (None without one), just above
        # Named after the input notebook, as a grid run's copy is (train_evaluate.ipynb).
        name = Path(nb.metadata.get("papermill", {}).get("input_path") or notebook).name
        with tempfile.TemporaryDirectory(prefix="robustemg-watch-") as tmp:
            copy = Path(tmp) / (name if name.endswith(".ipynb") else Path(notebook).name)
            shutil.copyfile(notebook, copy)
            client.log_artifact(run_id, str(copy), artifact_path="notebook")
            log_notebook_html(client, run_id, copy)
    status = client.get_run(run_id).info.status
    if status in TERMINAL_STATUSES:
        return status
    error = _notebook_error(nb)
    if error is not None:
        client.log_text(run_id, error + "\n", "error.txt")
        client.set_tag(run_id, "error", error[:500])
        status = "FAILED"
    else:
        client.set_tag(run_id, "error", "the kernel exited before the notebook's last cell")
        status = "KILLED"
    client.set_terminated(run_id, status=status)
    return status


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: wait for the kernel, then :func:`finish_run`."""
    p = argparse.ArgumentParser(prog="python -m robustemg.orchestration.notebook_watch")
    p.add_argument("--kernel-pid", type=int, required=True)
    p.add_argument("--run-id", required=True)
    p.add_argument("--tracking-uri", help="default: $MLFLOW_TRACKING_URI (how the kernel passes it: off argv)")
    p.add_argument("--notebook")
    args = p.parse_args(argv)
    args.tracking_uri = args.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI")
    if not args.tracking_uri:
        p.error("no --tracking-uri and no $MLFLOW_TRACKING_URI: expected the run's store")
    wait_for_exit(args.kernel_pid)
    finish_run(args.run_id, args.tracking_uri, Path(args.notebook) if args.notebook else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
