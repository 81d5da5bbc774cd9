"""What a running run is doing, for the grid's status line: its notebook's stage and its epoch.

Papermill saves the output notebook when a cell starts (the cell's
``metadata.papermill.status`` is ``"running"``), so the stage is the heading of the
markdown cell above the running cell (``Training``, ``Dropout protocol``...). The
epoch is the last step of the run's ``train_loss`` metric, which
:func:`robustemg.experiment.run.train_model` logs after every epoch. A
:class:`StageWatcher` thread polls both every few seconds and hands a short
status text (``Training, epoch 3/20``) to a callback (the grid's bar postfix).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["notebook_stage", "run_epoch", "stage_text", "StageWatcher"]

#: The metric whose last step is the epoch count (logged once per epoch).
EPOCH_METRIC = "train_loss"


def notebook_stage(path: str | Path) -> str | None:
    """The stage of a notebook papermill is executing, or None (not started, unreadable, done).

    Parameters
    ----------
    path : path
        The output notebook papermill writes.

    Returns
    -------
    str or None
        The text of the last section heading (``##`` or deeper) above the running
        cell, without the ``#``; ``"starting"`` above the first one.
    """
    try:
        cells = json.loads(Path(path).read_text(encoding="utf-8"))["cells"]
    except (OSError, ValueError, KeyError, TypeError):  # absent or half-written: no stage yet
        return None
    heading = None
    for cell in cells:
        if cell.get("cell_type") == "markdown":
            source = "".join(cell.get("source", ""))
            for line in source.splitlines():
                if line.startswith("##"):  # section headings; the notebook's title says no stage
                    heading = line.lstrip("#").strip()
                    break
        status = cell.get("metadata", {}).get("papermill", {}).get("status")
        if status == "running":
            return heading or "starting"
    return None


def run_epoch(client: Any, run_id: str) -> int | None:
    """Epochs the run has finished (the last step of :data:`EPOCH_METRIC`), or None before the first."""
    try:
        history = client.get_metric_history(run_id, EPOCH_METRIC)
    except Exception:  # a store busy with the run's own writes: try again next poll
        return None
    return max((m.step for m in history), default=None)


def stage_text(stage: str | None, epoch: int | None, epochs: int | None) -> str | None:
    """``"Training, epoch 3/20"`` (epochs only while training), ``"Dropout protocol"``, or None."""
    if stage is None:
        return None
    if epoch is not None and stage.lower().startswith("train"):
        return f"{stage}, epoch {epoch}" + (f"/{epochs}" if epochs else "")
    return stage


class StageWatcher:
    """Poll one running run's stage and epoch in a daemon thread; call ``on_status(text)`` on change.

    Parameters
    ----------
    notebook : path
        The output notebook papermill writes for the run.
    client : MlflowClient
    run_id : str
    on_status : callable
        Called with the new status text (from the watcher thread).
    epochs : int, optional
        The run's epoch count, shown as ``epoch k/epochs``.
    interval_s : float
        Seconds between polls.

    Use as a context manager around the run; leaving it stops the thread.
    """

    def __init__(self, notebook: str | Path, client: Any, run_id: str, on_status: Callable[[str], None],
                 *, epochs: int | None = None, interval_s: float = 3.0):
        self.notebook, self.client, self.run_id = Path(notebook), client, run_id
        self.on_status, self.epochs, self.interval_s = on_status, epochs, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"stage-{run_id[:8]}", daemon=True)
        self.last: str | None = None

    def poll(self) -> str | None:
        """One poll: the status now (and ``on_status`` called when it changed)."""
        stage = notebook_stage(self.notebook)
        epoch = run_epoch(self.client, self.run_id) if stage and stage.lower().startswith("train") else None
        text = stage_text(stage, epoch, self.epochs)
        if text is not None and text != self.last:
            self.last = text
            self.on_status(text)
        return text

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.poll()
            except Exception:  # the status line is a convenience: never disturb the run
                pass

    def __enter__(self) -> StageWatcher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=self.interval_s + 5)
