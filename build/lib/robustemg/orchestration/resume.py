"""Continue a key's interrupted run from its previous attempt's last checkpoint.

Each attempt of a key writes to its own scratch folder
``<root>/<grid>/<key>-<run id[:8]>/`` and the trainer saves an exact
checkpoint there after every epoch (``checkpoint.pt``). When the key's latest
run with the same parameters ended FAILED or KILLED (or was left RUNNING by a
driver that died), :func:`carry_checkpoint` copies that checkpoint into the
new attempt's folder, where the trainer picks it up and continues at the
next epoch; the new run is tagged with where it resumed from.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mlflow import MlflowClient

__all__ = ["CHECKPOINT_NAME", "RESUMABLE_STATUSES", "previous_folder", "checkpoint_epoch", "carry_checkpoint"]

#: The file the run notebook passes to the trainer as its checkpoint.
CHECKPOINT_NAME = "checkpoint.pt"
#: Statuses of a previous attempt whose checkpoint is worth continuing.
RESUMABLE_STATUSES = ("FAILED", "KILLED", "RUNNING", "SCHEDULED")


def previous_folder(output_dir: str | Path, run_key: str, previous_run_id: str) -> Path:
    """The scratch folder the previous attempt of ``run_key`` used (a sibling of ``output_dir``)."""
    return Path(output_dir).parent / f"{run_key}-{previous_run_id[:8]}"


def checkpoint_epoch(path: str | Path) -> int | None:
    """Epochs completed in a trainer checkpoint, or None if it cannot be read."""
    import torch

    try:
        payload = torch.load(Path(path), map_location="cpu", weights_only=False)
        return int(payload["epoch"])
    except Exception:  # a damaged checkpoint is not resumed from; the run starts afresh
        return None


def carry_checkpoint(client: MlflowClient, task: Any) -> int | None:
    """Copy the previous attempt's checkpoint into ``task.output_dir`` when it did not finish.

    ``task`` is a :class:`robustemg.orchestration.runs.RunTask` (not imported:
    ``runs`` imports this module).

    Tags the run ``resumed_from_run`` (the previous run id) and
    ``resumed_from_epoch`` (epochs already done) when it does. Nothing happens
    when the task has no previous run, the previous run finished (``--force``
    reruns from scratch), its folder has no checkpoint, or ``task.output_dir``
    already holds one (a retried task continues its own).

    Returns
    -------
    int or None
        The epoch the run continues from, or None when it starts afresh.
    """
    if not task.previous_run_id:
        return None
    target = Path(task.output_dir) / CHECKPOINT_NAME
    source = previous_folder(task.output_dir, task.key.name, task.previous_run_id) / CHECKPOINT_NAME
    if target.exists() or not source.is_file():
        return None
    if client.get_run(task.previous_run_id).info.status not in RESUMABLE_STATUSES:
        return None
    epoch = checkpoint_epoch(source)
    if epoch is None:
        return None
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(source, target)
    client.set_tag(task.run_id, "resumed_from_run", task.previous_run_id)
    client.set_tag(task.run_id, "resumed_from_epoch", str(epoch))
    return epoch
