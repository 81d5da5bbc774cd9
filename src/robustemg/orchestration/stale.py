"""Runs whose driver is gone: tell them apart from live ones and end them KILLED.

A driver that is killed (SIGKILL, a machine reboot, an out-of-memory kill)
cannot end its runs: they stay RUNNING or SCHEDULED forever. Every run a driver
creates carries the driver's identity (:func:`driver_tags`: host, pid and the
process's start time, so a recycled pid is not mistaken for the driver).
:func:`close_stale_runs` ends KILLED, with the tags ``stale=true`` and
``error`` (why), every open run whose driver ran on this host and no longer
exists; runs of drivers on other hosts, and runs without the tags, are left
alone (there is no way to tell from here). Grids sweep their experiment when
they start; ``python -m robustemg runs --close-stale`` sweeps on demand.
:func:`remove_stale_kernel_dirs` removes the kernel connection folders that
killed drivers left in the temporary folder.
"""

from __future__ import annotations

import math
import os
import shutil
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..experiment.tracking import search_all_runs
from .notebook import KERNEL_DIR_PREFIX

if TYPE_CHECKING:
    from mlflow import MlflowClient
    from mlflow.entities import Run

__all__ = [
    "OPEN_STATUSES",
    "DRIVER_TAGS",
    "driver_tags",
    "driver_state",
    "OpenRun",
    "open_runs",
    "close_stale_runs",
    "remove_stale_kernel_dirs",
]

#: MLflow statuses of a run that has not ended.
OPEN_STATUSES = ("RUNNING", "SCHEDULED")
#: Tags naming the process that created a run.
DRIVER_TAGS = ("driver_host", "driver_pid", "driver_started")
# Process start times are compared to this precision (psutil reports float seconds).
_START_TOLERANCE_S = 1.0


def _start_time(pid: int) -> float | None:
    import psutil

    try:
        return psutil.Process(pid).create_time()
    except (psutil.NoSuchProcess, psutil.AccessDenied, ValueError):
        return None


def driver_tags() -> dict[str, str]:
    """This process's identity as run tags: ``driver_host``, ``driver_pid``, ``driver_started``."""
    pid = os.getpid()
    return {
        "driver_host": socket.gethostname(),
        "driver_pid": str(pid),
        "driver_started": f"{_start_time(pid) or 0.0:.2f}",
    }


def driver_state(tags: dict[str, str]) -> str:
    """``"alive"``, ``"gone"`` or ``"unknown"`` (no driver tags, or another host) for a run's tags."""
    host, pid, started = (tags.get(name) for name in DRIVER_TAGS)
    if not host or not pid or host != socket.gethostname():
        return "unknown"
    try:
        number, since = int(pid), float(started or "nan")
    except ValueError:
        return "unknown"
    now = _start_time(number)
    if now is None:
        return "gone"
    # The pid exists: the driver, unless the pid was recycled by another process.
    return "alive" if math.isnan(since) or abs(now - since) <= _START_TOLERANCE_S else "gone"


@dataclass(frozen=True)
class OpenRun:
    """A RUNNING or SCHEDULED run and the state of the driver that created it.

    Attributes
    ----------
    run : mlflow.entities.Run
    experiment_name : str
    driver : str
        ``alive``, ``gone`` or ``unknown`` (see :func:`driver_state`).
    """

    run: Run
    experiment_name: str
    driver: str

    def describe(self) -> str:
        """One line: run id, experiment, kind, name, status, driver."""
        tags = self.run.data.tags
        who = (f"driver pid {tags['driver_pid']} on {tags['driver_host']}"
               if tags.get("driver_pid") else "no driver tags")
        return (f"{self.run.info.run_id}  {self.experiment_name}  {tags.get('kind', '?'):8} "
                f"{self.run.info.run_name or '':28} {self.run.info.status:9}  {who}: {self.driver}")


def open_runs(client: MlflowClient, experiment_ids: list[str] | None = None) -> list[OpenRun]:
    """Every RUNNING or SCHEDULED run of ``experiment_ids`` (default: all experiments), newest first."""
    from mlflow.entities import ViewType

    experiments = {e.experiment_id: e.name for e in client.search_experiments(view_type=ViewType.ALL)}
    ids = list(experiments) if experiment_ids is None else [i for i in experiment_ids if i in experiments]
    if not ids:
        return []
    found = []
    for status in OPEN_STATUSES:
        for run in search_all_runs(client, ids, f"attributes.status = '{status}'"):
            found.append(OpenRun(run, experiments[run.info.experiment_id], driver_state(run.data.tags)))
    return sorted(found, key=lambda o: -(o.run.info.start_time or 0))


def close_stale_runs(client: MlflowClient, experiment_ids: list[str] | None = None, *,
                     closed_by: str) -> list[OpenRun]:
    """End KILLED every open run whose driver is gone; returns those runs.

    Parameters
    ----------
    client : MlflowClient
    experiment_ids : list of str, optional
        Default: every experiment of the store.
    closed_by : str
        Who closes them, for the ``error`` tag (e.g. "the grid started at ...").
    """
    stale = [o for o in open_runs(client, experiment_ids) if o.driver == "gone"]
    for item in stale:
        tags = item.run.data.tags
        run_id = item.run.info.run_id
        client.set_tag(run_id, "stale", "true")
        client.set_tag(
            run_id, "error",
            f"left {item.run.info.status} by driver pid {tags['driver_pid']} on {tags['driver_host']}, "
            f"which no longer exists; closed by {closed_by}",
        )
        client.set_terminated(run_id, status="KILLED")
    return stale


def remove_stale_kernel_dirs(folder: str | os.PathLike | None = None) -> list[Path]:
    """Remove kernel connection folders of processes that no longer exist; returns them.

    :func:`robustemg.orchestration.notebook.execute_notebook` keeps each
    kernel's connection file (it holds the kernel's signing key) in a folder
    named after the driver's pid and removes it when the notebook ends; a
    killed driver cannot.
    """
    import psutil

    root = Path(folder) if folder is not None else Path(tempfile.gettempdir())
    removed = []
    for path in root.glob(f"{KERNEL_DIR_PREFIX}*"):
        pid = path.name[len(KERNEL_DIR_PREFIX):].split("-", 1)[0]
        if path.is_dir() and pid.isdigit() and not psutil.pid_exists(int(pid)):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed
