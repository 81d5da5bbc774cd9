"""A grid's results: load its finished runs' per-mask accuracies, and run the summary notebook.

:func:`load_grid_results` picks, per key of the grid, the latest FINISHED
child run with the key's current parameters and concatenates their
``results/per_mask.csv``; the summary notebook reads it. :func:`run_summary`
executes that notebook into a summary run (tag ``kind=summary``) and logs
every file it wrote.
"""

from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from ..experiment.config import ConfigError, Grid, RunKey, config_hash, load_grid
from ..experiment.tracking import (
    get_or_create_experiment,
    git_tags,
    make_client,
    quiet_artifact_downloads,
    resolve_tracking_uri,
    safe_name,
    search_all_runs,
    search_runs_frame,
    sqlite_db_path,
    store_operation,
)
from .kernel import KERNEL_NAME, ensure_kernel
from .notebook import check_notebook, execute_notebook
from .progress import StageWatcher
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
    "summary_run_name",
    "summary_run_tags",
    "summary_output_dir",
    "open_summary_run",
    "open_summary",
    "finish_summary",
    "log_headline",
    "FAULT_ARTIFACTS",
    "load_fault_results",
    "OFFSET_ARTIFACT",
    "load_offset_results",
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


# The name run_lookup imports; the context manager lives in tracking (report/ uses it too).
_quiet_downloads = quiet_artifact_downloads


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
    frame = frame.drop(columns=[c for c in ("model", "augmentation", "subject", "train_session")
                                if c in frame.columns])
    frame.insert(0, "model", key.model)
    frame.insert(1, "augmentation", key.augmentation)
    frame.insert(2, "subject", int(key.subject))
    if key.session is not None:  # a grid with sessions: which session the run trained on
        frame.insert(3, "train_session", int(key.session))
    return frame


def _empty_per_mask() -> pd.DataFrame:
    # The report's column list is the one definition; its module pulls in matplotlib, so it is
    # imported only for a grid without results.
    from ..report.tables import PER_MASK_COLUMNS

    return pd.DataFrame({c: pd.Series(dtype=t) for c, t in zip(
        PER_MASK_COLUMNS, ("object", "object", "int64", "float64", "int64", "float64", "int64"), strict=True
    )})


def _key_session(grid: Grid, key: RunKey) -> int:
    """The training session of a run of a grid with a session axis."""
    if key.session is None:
        raise ValueError(f"{grid.path}: run {key.name} has no session; expected one in a grid with a "
                         "'session' axis")
    return int(key.session)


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
        with store_operation(uri, "read the grid's finished runs"):
            client = make_client(uri)
            experiment = client.get_experiment_by_name(grid.name)
            if experiment is not None:
                runs = search_all_runs(
                    client, [experiment.experiment_id], "tags.kind = 'run' and attributes.status = 'FINISHED'"
                )
    # Newest first, so the first match per (key, hash) is the latest run.
    # (model, augmentation, subject, session, param_hash) tags -> run; a tag may be missing
    latest: dict[tuple[str | None, str | None, str | None, str, str | None], Run] = {}
    for run in runs:
        tags = run.data.tags
        ident = (tags.get("model"), tags.get("augmentation"), tags.get("subject"), tags.get("session", ""),
                 tags.get("param_hash"))
        latest.setdefault(ident, run)

    chosen: list[tuple[RunKey, Run]] = []
    missing: list[RunKey] = []
    for key in grid.runs:
        ident = (*key.ident, config_hash(grid.run_config(key)))
        if ident in latest:
            chosen.append((key, latest[ident]))
        else:
            missing.append(key)

    frame = search_runs_frame([run for _, run in chosen])
    frame.insert(0, "model", [k.model for k, _ in chosen])
    frame.insert(1, "augmentation", [k.augmentation for k, _ in chosen])
    frame.insert(2, "subject", pd.Series([int(k.subject) for k, _ in chosen], dtype="int64"))
    frame.insert(3, "run_key", [k.name for k, _ in chosen])
    if "session" in grid.axes:
        frame.insert(3, "train_session", pd.Series([_key_session(grid, k) for k, _ in chosen], dtype="int64"))

    if chosen:
        assert client is not None  # runs (hence chosen) stay empty when no store was opened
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
    with store_operation(tracking_uri, "read the grid's finished runs"):
        client = make_client(tracking_uri)
        experiment = client.get_experiment_by_name(grid.name)
        if experiment is None:
            return []
        runs = search_all_runs(
            client, [experiment.experiment_id], "tags.kind = 'run' and attributes.status = 'FINISHED'"
        )
    wanted = {(*k.ident, config_hash(grid.run_config(k))) for k in grid.runs}
    return [
        r.info.run_id for r in runs
        if (*(r.data.tags.get(t) for t in ("model", "augmentation", "subject")), r.data.tags.get("session", ""),
            r.data.tags.get("param_hash")) in wanted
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


def summary_run_name() -> str:
    """``summary YYYY-MM-DD HH:MM:SS``: the summary run's name, whoever starts it."""
    return f"summary {time.strftime('%Y-%m-%d %H:%M:%S')}"


def summary_run_tags(grid: Grid, launcher: str | None = None) -> dict[str, str]:
    """The summary run's tags (``kind=summary``, the grid, git, the driver; ``launcher`` when not the CLI)."""
    tags = {"kind": "summary", "grid": grid.name, "grid_file": str(grid.path), **git_tags(), **driver_tags()}
    if launcher is not None:
        tags["launcher"] = launcher
    return tags


def summary_output_dir(grid: Grid, run_id: str, output_root: str | Path | None = None) -> Path:
    """``<output root>/<grid>/summary-<run id[:8]>``: where a summary writes its tables and plots."""
    return output_root_path(output_root) / safe_name(grid.name) / f"summary-{run_id[:8]}"


def open_summary_run(grid: Grid, *, tracking_uri: str | None = None, run_id: str | None = None,
                     output_dir: str | Path | None = None):
    """The summary notebook's run and output folder, the same whether the CLI or a person starts it.

    With ``run_id`` (the ``summary`` command) the notebook logs into that run; without
    it (JupyterLab, nbconvert, papermill by hand) a run is created here with the CLI's
    name (:func:`summary_run_name`) and tags, ``launcher`` saying what started it.

    Returns
    -------
    (RunLogger, Path)
        The run's logger (``owns_run`` True when created here: the notebook logs its
        outputs and ends it) and the output folder (created;
        default :func:`summary_output_dir`).
    """
    from ..experiment.tracking import RunLogger
    from .notebook_run import papermill_output_path

    uri = resolve_tracking_uri(tracking_uri, grid)
    if run_id:
        logger = RunLogger.open(tracking_uri=uri, run_id=run_id, experiment_name=grid.name)
    else:
        launcher = "papermill" if papermill_output_path() is not None else "jupyter"
        logger = RunLogger.open(tracking_uri=uri, experiment_name=grid.name, run_name=summary_run_name(),
                                tags=summary_run_tags(grid, launcher))
    out = Path(output_dir) if output_dir else summary_output_dir(grid, logger.run_id)
    out.mkdir(parents=True, exist_ok=True)
    return logger, out


def open_summary(params_file: str | Path, *, tracking_uri: str | None = None, run_id: str | None = None,
                 output_dir: str | Path | None = None):
    """The summary notebook's first step: read the grid's finished runs and open the summary run.

    Prints how many of the grid's runs are finished and which are missing. Run by hand
    (JupyterLab, nbconvert) it creates the run the ``summary`` command would
    (:func:`open_summary_run`); the statistical unit is logged as the parameter ``stats.unit``.

    Returns
    -------
    robustemg.report.summary_sections.SummaryInputs
        What the notebook's sections read (``results`` is the :class:`GridResults`).

    Raises
    ------
    RuntimeError
        If no run of the grid is finished (checked before a summary run is opened, so
        nothing is left RUNNING); the message says which command runs the grid.
    """
    from ..report.summary_sections import summary_inputs
    from .standalone import resolve_params_file

    grid = load_grid(resolve_params_file(params_file))
    results = load_grid_results(grid, tracking_uri=tracking_uri)
    per_mask = results.per_mask
    print(f"{len(results.runs)} finished runs of {len(grid.runs)} in the grid '{grid.name}'")
    if len(results.missing):
        print("missing (not run, failed, or run with other settings):", *[k.name for k in results.missing], sep="\n  ")
    if per_mask.empty:
        raise RuntimeError(f"no finished run of grid '{grid.name}' to summarise: run "
                           f"`python -m robustemg grid {grid.path}` first, then rerun this notebook")
    logger, out = open_summary_run(grid, tracking_uri=tracking_uri, run_id=run_id, output_dir=output_dir)
    print(f"MLflow run {logger.run_id} (experiment '{grid.name}'); tables and plots in {out}")
    logger.log_params({"stats.unit": grid.stats.unit})
    return summary_inputs(grid, per_mask, out=out, logger=logger, results=results,
                          load_offsets=lambda: load_offset_results(results),
                          load_faults=lambda: load_fault_results(results))


def finish_summary(inputs: Any) -> str:
    """The summary notebook's last step: write ``per_mask.csv``; run by hand, log the outputs and end the run.

    Under the ``summary`` command the command logs the output folder itself. Returns the
    line the notebook prints.
    """
    out, logger = inputs.out, inputs.logger
    inputs.per_mask.to_csv(out / "per_mask.csv", index=False)
    if logger.owns_run:
        for path in sorted(out.rglob("*")):
            if path.is_file():
                logger.log_artifact(str(path), "summary")
        logger.close()
    return f"tables and plots in {out} (MLflow run {logger.run_id})"


def log_headline(logger: Any, grid: Grid, per_mask: pd.DataFrame) -> str:
    """Log the headline accuracies into the summary run and return the headline table's text.

    The metrics are :func:`robustemg.report.headline.headline_metrics`
    (``acc_<model>_aug<augmentation>_<rate>``); the experiment's saved view
    :data:`robustemg.experiment.tracking.SUMMARY_VIEW` shows the summary runs with the
    combined-augmentation columns (every column when the grid has no combined model).
    """
    from ..experiment.tracking import (
        SUMMARY_VIEW,
        get_or_create_experiment,
        set_saved_view,
        summary_view_state,
    )
    from ..report.headline import format_headline, headline_metrics

    metrics = headline_metrics(per_mask)
    logger.log_metrics(metrics)
    shown = [m for m in metrics if "_augcombined_" in m] or list(metrics)
    experiment_id = get_or_create_experiment(grid.name, logger.tracking_uri)
    set_saved_view(logger.client, experiment_id, SUMMARY_VIEW, "summary: headline accuracy",
                   summary_view_state(shown))
    return format_headline(per_mask, unit=grid.stats.unit)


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
        run = client.create_run(experiment_id, tags=summary_run_tags(grid), run_name=summary_run_name())
    run_id = run.info.run_id
    out_dir = summary_output_dir(grid, run_id, output_root)
    out_dir.mkdir(parents=True, exist_ok=True)
    notebook = out_dir / grid.summary_notebook.name
    parameters: dict[str, Any] = {"params_file": str(grid.path), "tracking_uri": uri, "output_dir": str(out_dir)}
    if "run_id" in declared:
        parameters["run_id"] = run_id
    start = time.monotonic()

    def stage(text: str) -> None:
        # A line per stage (the notebook's section headings): a summary runs for half a minute or more.
        print(f"summary '{grid.name}': {text} ({time.monotonic() - start:.0f} s)", file=sys.stderr, flush=True)

    stage(f"executing {grid.summary_notebook.name} into run {run_id[:8]} (kernel start)")
    try:
        with StageWatcher(notebook, client, run_id, stage, interval_s=1.0):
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
        stage(f"logging {sum(p.is_file() for p in out_dir.rglob('*'))} files to run {run_id[:8]}")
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


FAULT_ARTIFACTS = ("faults/per_mask.csv", "faults/detection.csv")


def load_fault_results(results: Any) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The fault protocol's per-mask accuracies and detector counts of a grid's chosen runs.

    Parameters
    ----------
    results : GridResults

    Returns
    -------
    per_mask, detection : DataFrame
        ``faults/per_mask.csv`` and ``faults/detection.csv`` of every run that
        has them (runs without a fault protocol are left out), with columns
        ``model, augmentation, subject`` (and ``train_session`` in a grid with
        ``grid.session``) from the run's key.
    """
    from mlflow.exceptions import MlflowException

    from ..experiment.tracking import make_client, quiet_artifact_downloads

    frames: dict[str, list[pd.DataFrame]] = {a: [] for a in FAULT_ARTIFACTS}
    if len(results.runs) == 0:
        return pd.DataFrame(), pd.DataFrame()
    client = make_client(results.tracking_uri)
    with tempfile.TemporaryDirectory() as tmp, quiet_artifact_downloads():
        has_session = "train_session" in results.runs.columns  # a grid with grid.session
        for i, row in enumerate(results.runs.itertuples(index=False)):
            for artifact in FAULT_ARTIFACTS:
                dst = Path(tmp) / f"{i}-{artifact.replace('/', '-')}"
                dst.mkdir()
                try:
                    local = client.download_artifacts(row.run_id, artifact, dst_path=str(dst))
                except (MlflowException, OSError):
                    continue
                frame = pd.read_csv(local).drop(columns=["model", "augmentation", "subject"], errors="ignore")
                frame.insert(0, "model", row.model)
                frame.insert(1, "augmentation", str(row.augmentation))
                frame.insert(2, "subject", int(row.subject))
                if has_session:
                    frame.insert(3, "train_session", int(row.train_session))
                frames[artifact].append(frame)
    per_mask, detection = (pd.concat(f, ignore_index=True) if f else pd.DataFrame() for f in frames.values())
    return per_mask, detection


#: Each run's clean accuracy per (test session, shift offset).
OFFSET_ARTIFACT = "results/per_offset.csv"


def load_offset_results(results: Any) -> pd.DataFrame:
    """The runs' clean per-offset scores (:data:`OFFSET_ARTIFACT`), with their keys.

    Parameters
    ----------
    results : robustemg.orchestration.summary.GridResults

    Returns
    -------
    DataFrame
        Columns ``model, augmentation, subject[, train_session], test_session, row, col,
        centre, accuracy, train_offsets``; empty when no run logged the artifact.
    """
    from mlflow.exceptions import MlflowException

    from ..experiment.tracking import make_client

    if len(results.runs) == 0:
        return pd.DataFrame()
    client = make_client(results.tracking_uri)
    parts = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, row in enumerate(results.runs.to_dict("records")):
            dst = Path(tmp) / str(i)
            dst.mkdir()
            try:
                local = client.download_artifacts(row["run_id"], OFFSET_ARTIFACT, dst_path=str(dst))
            except (MlflowException, OSError):
                continue
            frame = pd.read_csv(local).drop(columns=["model", "augmentation", "subject"], errors="ignore")
            frame.insert(0, "model", row["model"])
            frame.insert(1, "augmentation", str(row["augmentation"]))
            frame.insert(2, "subject", int(row["subject"]))
            if "train_session" in row:
                frame.insert(3, "train_session", int(row["train_session"]))
            parts.append(frame)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
