"""A grid's results: load its finished runs' per-mask accuracies, and run the summary notebook.

:func:`load_grid_results` picks, per key of the grid, the latest FINISHED
child run with the key's current parameters and concatenates their
``results/per_mask.csv``; the summary notebook reads it. :func:`run_summary`
executes that notebook into a summary run (tag ``kind=summary``) and logs
every file it wrote.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from ..config import ConfigError, Grid, RunKey, config_hash
from ..tracking import (
    get_or_create_experiment,
    git_tags,
    make_client,
    resolve_tracking_uri,
    safe_name,
    search_all_runs,
    search_runs_frame,
    sqlite_db_path,
    store_operation,
)
from .kernel import KERNEL_NAME, ensure_kernel
from .notebook import check_notebook, execute_notebook
from .runs import RESULT_ARTIFACT, close_run, output_root_path
from .stale import driver_tags

if TYPE_CHECKING:
    from mlflow import MlflowClient
    from mlflow.entities import Run

__all__ = [
    "PER_MASK_ARTIFACT",
    "SUMMARY_PARAMETERS",
    "GridResults",
    "load_grid_results",
    "SummaryOutcome",
    "run_summary",
    "NothingToSummarise",
    "finished_run_ids",
]

#: Artifact of each child run with one row per (rate, mask).
PER_MASK_ARTIFACT = RESULT_ARTIFACT
# Columns each run's per_mask.csv must have (the key columns come from the run's tags).
_PER_MASK_REQUIRED = ("rate", "mask", "accuracy", "n_windows")
#: Parameters the summary notebook must declare (``run_id`` is passed too when declared).
SUMMARY_PARAMETERS = ("params_file", "tracking_uri", "output_dir")


@dataclass(frozen=True)
class GridResults:
    """What a grid has produced so far, for its current parameters.

    Attributes
    ----------
    grid_name : str
        The experiment name.
    tracking_uri : str
    runs : DataFrame
        One row per grid key that has a result: the latest FINISHED child run
        whose ``param_hash`` matches the key's current config; columns
        ``model, augmentation, subject, run_key`` then the ``mlflow.search_runs``
        layout. Rows follow the grid's run order.
    per_mask : DataFrame
        Columns :data:`robustemg.report.tables.PER_MASK_COLUMNS` (plus any extra columns the runs'
        CSVs have): the concatenated ``results/per_mask.csv`` of those runs.
    missing : list of RunKey
        Keys with no finished run for the current config.
    """

    grid_name: str
    tracking_uri: str
    runs: pd.DataFrame
    per_mask: pd.DataFrame
    missing: list = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """True when every key of the grid has a result."""
        return not self.missing


@contextmanager
def _quiet_downloads() -> Iterator[None]:
    """Turn off MLflow's per-download tqdm bar (one per run would flood a notebook)."""
    name = "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"
    before = os.environ.get(name)
    os.environ[name] = "false"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = before


def _read_per_mask(client: MlflowClient, run: Run, key: RunKey, tmp: Path) -> pd.DataFrame:
    from mlflow.exceptions import MlflowException

    try:
        with _quiet_downloads():
            local = client.download_artifacts(run.info.run_id, PER_MASK_ARTIFACT, dst_path=str(tmp))
    except (MlflowException, OSError) as err:
        raise ValueError(
            f"run {run.info.run_id} ({key.name}) is FINISHED but has no artifact "
            f"{PER_MASK_ARTIFACT!r}: expected the run notebook to log it"
        ) from err
    frame = pd.read_csv(local)
    absent = [c for c in _PER_MASK_REQUIRED if c not in frame.columns]
    if absent:
        raise ValueError(
            f"run {run.info.run_id} ({key.name}): {PER_MASK_ARTIFACT} lacks columns {absent}; "
            f"expected {list(_PER_MASK_REQUIRED)}"
        )
    # The run's key is the truth (its tags); the CSV need not repeat it.
    frame = frame.drop(columns=[c for c in ("model", "augmentation", "subject") if c in frame.columns])
    frame.insert(0, "model", key.model)
    frame.insert(1, "augmentation", key.augmentation)
    frame.insert(2, "subject", int(key.subject))
    return frame


def _empty_per_mask() -> pd.DataFrame:
    # The report's column list is the one definition; its module pulls in matplotlib, so it is
    # imported only for a grid without results.
    from ..report.tables import PER_MASK_COLUMNS

    return pd.DataFrame({c: pd.Series(dtype=t) for c, t in zip(
        PER_MASK_COLUMNS, ("object", "object", "int64", "float64", "int64", "float64", "int64"), strict=True
    )})


def load_grid_results(grid: Grid, *, tracking_uri: str | None = None) -> GridResults:
    """Collect the finished runs of ``grid`` and their per-mask accuracies.

    For each key of ``grid.runs`` the latest FINISHED child run (tag
    ``kind=run``) with the key's tags and ``param_hash`` equal to
    ``config_hash(grid.run_config(key))`` is chosen; runs with other
    parameters (an older version of the grid file) are ignored.

    Parameters
    ----------
    grid : Grid
    tracking_uri : str, optional
        Resolved with :func:`resolve_tracking_uri` (explicit > env > grid file > default).

    Returns
    -------
    GridResults
    """
    uri = resolve_tracking_uri(tracking_uri, grid)
    db = sqlite_db_path(uri)
    runs: list[Run] = []
    client = None
    if db is None or db.exists():  # never create an empty store just to read it
        client = make_client(uri)
        experiment = client.get_experiment_by_name(grid.name)
        if experiment is not None:
            runs = search_all_runs(
                client, [experiment.experiment_id], "tags.kind = 'run' and attributes.status = 'FINISHED'"
            )
    # Newest first, so the first match per (key, hash) is the latest run.
    latest: dict[tuple[str, str, str, str], Run] = {}
    for run in runs:
        tags = run.data.tags
        ident = (tags.get("model"), tags.get("augmentation"), tags.get("subject"), tags.get("param_hash"))
        latest.setdefault(ident, run)

    chosen: list[tuple[RunKey, Run]] = []
    missing: list[RunKey] = []
    for key in grid.runs:
        ident = (key.model, key.augmentation, str(key.subject), config_hash(grid.run_config(key)))
        if ident in latest:
            chosen.append((key, latest[ident]))
        else:
            missing.append(key)

    frame = search_runs_frame([run for _, run in chosen])
    frame.insert(0, "model", [k.model for k, _ in chosen])
    frame.insert(1, "augmentation", [k.augmentation for k, _ in chosen])
    frame.insert(2, "subject", pd.Series([int(k.subject) for k, _ in chosen], dtype="int64"))
    frame.insert(3, "run_key", [k.name for k, _ in chosen])

    if chosen:
        with tempfile.TemporaryDirectory() as tmp:
            parts = []
            for i, (key, run) in enumerate(chosen):
                dst = Path(tmp) / str(i)  # one folder per run: every file is named per_mask.csv
                dst.mkdir()
                parts.append(_read_per_mask(client, run, key, dst))
        per_mask = pd.concat(parts, ignore_index=True)
    else:
        per_mask = _empty_per_mask()
    return GridResults(grid_name=grid.name, tracking_uri=uri, runs=frame, per_mask=per_mask, missing=missing)


class NothingToSummarise(ConfigError):
    """The grid has no finished run to summarise (checked before a summary run is created)."""


def finished_run_ids(grid: Grid, tracking_uri: str) -> list[str]:
    """Ids of the FINISHED runs (``kind=run``) that match a key of ``grid`` with its current ``param_hash``.

    Reads tags only (no artifacts), so it is cheap enough to call before
    opening anything; never creates a store.
    """
    db = sqlite_db_path(tracking_uri)
    if db is not None and not db.exists():
        return []
    client = make_client(tracking_uri)
    experiment = client.get_experiment_by_name(grid.name)
    if experiment is None:
        return []
    wanted = {(k.model, k.augmentation, str(k.subject), config_hash(grid.run_config(k))) for k in grid.runs}
    runs = search_all_runs(
        client, [experiment.experiment_id], "tags.kind = 'run' and attributes.status = 'FINISHED'"
    )
    return [
        r.info.run_id for r in runs
        if tuple(r.data.tags.get(t) for t in ("model", "augmentation", "subject", "param_hash")) in wanted
    ]


@dataclass(frozen=True)
class SummaryOutcome:
    """How the summary notebook ended.

    Attributes
    ----------
    status : str
        FINISHED or FAILED.
    run_id : str
        The summary run (tag ``kind=summary``).
    experiment_id, tracking_uri : str
    output_dir : str
        Where the notebook wrote its tables and figures (also logged as artifacts).
    notebook_path : str or None
        The executed notebook.
    artifact_uri : str
    duration_s : float
    error : str or None
    """

    status: str
    run_id: str
    experiment_id: str
    tracking_uri: str
    output_dir: str
    notebook_path: str | None
    artifact_uri: str
    duration_s: float
    error: str | None = None


def run_summary(
    grid: Grid,
    *,
    tracking_uri: str | None = None,
    output_root: str | Path | None = None,
    kernel_name: str = KERNEL_NAME,
    cell_timeout_s: float | None = None,
    log_output: bool = False,
) -> SummaryOutcome:
    """Execute the grid's summary notebook into a new summary run.

    The notebook gets ``params_file``, ``tracking_uri`` and ``output_dir``
    (and ``run_id``, the summary run, when its parameters cell declares it).
    Afterwards every file it wrote under ``output_dir`` is logged to the
    summary run (same relative paths) and the executed notebook as
    ``notebook/<name>.ipynb``. A failure ends the run FAILED and is returned;
    KeyboardInterrupt ends it KILLED and propagates.

    Raises
    ------
    NotebookError
        If the summary notebook or its parameters are missing.
    """
    declared = check_notebook(grid.summary_notebook, SUMMARY_PARAMETERS)
    uri = resolve_tracking_uri(tracking_uri, grid)
    if not finished_run_ids(grid, uri):
        raise NothingToSummarise(
            f"{grid.path}: grid '{grid.name}' has no finished run with its current parameters in "
            f"{uri}, so there is nothing to summarise; run `python -m robustemg grid {grid.path}` first"
        )
    ensure_kernel(kernel_name)
    with store_operation(uri, "create the summary run"):
        client = make_client(uri)
        experiment_id = get_or_create_experiment(grid.name, uri)
        tags = {"kind": "summary", "grid": grid.name, "grid_file": str(grid.path), **git_tags(), **driver_tags()}
        run = client.create_run(experiment_id, tags=tags, run_name=f"summary {time.strftime('%Y-%m-%d %H:%M:%S')}")
    run_id = run.info.run_id
    out_dir = output_root_path(output_root) / safe_name(grid.name) / f"summary-{run_id[:8]}"
    out_dir.mkdir(parents=True, exist_ok=True)
    notebook = out_dir / grid.summary_notebook.name
    parameters: dict[str, Any] = {"params_file": str(grid.path), "tracking_uri": uri, "output_dir": str(out_dir)}
    if "run_id" in declared:
        parameters["run_id"] = run_id
    start = time.monotonic()
    try:
        execute_notebook(
            grid.summary_notebook, notebook, parameters,
            cwd=grid.summary_notebook.parent, kernel_name=kernel_name,
            cell_timeout_s=cell_timeout_s, log_output=log_output,
        )
    except KeyboardInterrupt as interrupt:
        close_run(client, run_id, notebook, "KILLED", interrupt)
        raise
    except Exception as err:
        _log_outputs(client, run_id, out_dir, skip=notebook)
        status, error = close_run(client, run_id, notebook, "FAILED", err)
    else:
        _log_outputs(client, run_id, out_dir, skip=notebook)
        status, error = close_run(client, run_id, notebook, "FINISHED", None)
    return SummaryOutcome(
        status=status,
        run_id=run_id,
        experiment_id=experiment_id,
        tracking_uri=uri,
        output_dir=str(out_dir),
        notebook_path=str(notebook) if notebook.is_file() else None,
        artifact_uri=run.info.artifact_uri,
        duration_s=time.monotonic() - start,
        error=error,
    )


def _log_outputs(client: MlflowClient, run_id: str, folder: Path, *, skip: Path) -> None:
    """Log every file under ``folder`` (but ``skip``) at its relative path."""
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path != skip:
            parent = path.parent.relative_to(folder).as_posix()
            client.log_artifact(run_id, str(path), artifact_path=None if parent == "." else parent)
