"""What every grid driver shares: plan the keys, create parent and child runs, run one key, close.

A grid invocation is one MLflow parent run (tag ``kind=grid``) with one child
run (``kind=run``) per (model, augmentation, subject) key that has no FINISHED
run with its current parameters (:func:`plan_grid`, the resume rule). A driver
opens the grid with :func:`open_grid` (checks the notebook, resolves the store,
plans), creates the experiment and the parent (:func:`start_grid`,
:func:`create_parent_run`), a child per key (:func:`create_child_run`), and
hands each key to :func:`execute_run` as a plain, picklable :class:`RunTask`
(so a Dask worker can run it unchanged); :func:`close_parent` ends the parent
with the outcome table. A failing run never stops the grid.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from ..core.paths import repo_root
from ..experiment.config import Grid, RunKey, config_hash
from ..experiment.preflight import check_grid_data
from ..experiment.tracking import (
    StoreError,
    get_or_create_experiment,
    git_tags,
    make_client,
    resolve_tracking_uri,
    safe_name,
    search_all_runs,
    sqlite_db_path,
    store_operation,
)
from .kernel import KERNEL_NAME, ensure_kernel
from .notebook import (
    check_notebook,
    error_summary,
    error_text,
    execute_notebook,
    mark_notebook_failed,
)
from .notebook_html import log_notebook_html
from .resume import carry_checkpoint
from .stale import close_stale_runs, driver_tags, remove_stale_kernel_dirs

if TYPE_CHECKING:
    from mlflow import MlflowClient
    from mlflow.entities import Run

__all__ = [
    "RUN_PARAMETERS",
    "RESULT_ARTIFACT",
    "OUTCOME_STATUSES",
    "RunTask",
    "RunOutcome",
    "close_run",
    "NoResultsLogged",
    "execute_run",
    "PlannedRun",
    "has_result",
    "result_status",
    "finished_run",
    "plan_grid",
    "GridReport",
    "open_grid",
    "start_grid",
    "create_parent_run",
    "create_child_run",
    "output_root_path",
    "make_run_task",
    "outcomes_frame",
    "format_outcomes",
    "STORE_OPEN_NOTE",
    "check_store_statuses",
    "close_parent",
    "all_skipped",
]

#: Parameters the run notebook's ``parameters`` cell must declare (papermill injects them).
RUN_PARAMETERS = (
    "params_file", "model", "augmentation", "subject", "overrides", "tracking_uri", "run_id", "output_dir",
)
#: Parameters the summary notebook must declare (``run_id`` is passed too when declared).
SUMMARY_PARAMETERS = ("params_file", "tracking_uri", "output_dir")
#: The artifact every finished run must have: one row per (rate, mask), what the summary reads.
RESULT_ARTIFACT = "results/per_mask.csv"
#: Outcome statuses: MLflow's terminal statuses plus SKIPPED (a finished run was reused).
OUTCOME_STATUSES = ("FINISHED", "FAILED", "KILLED", "SKIPPED")


@dataclass(frozen=True)
class RunTask:
    """Everything one execution of the run notebook needs; plain data, picklable.

    Attributes
    ----------
    key : RunKey
    params_file : str
        Absolute path of the grid file.
    notebook : str
        Absolute path of the run notebook.
    run_id : str
        The RUNNING child run the notebook logs into; :func:`execute_run` ends it.
    tracking_uri : str
        Absolute tracking URI (the notebook runs with another cwd).
    output_dir : str
        Scratch folder of the run; the executed notebook is saved there.
    overrides : dict
        ``{"train.epochs": 2}`` style overrides passed to the notebook.
    kernel_name : str
    cell_timeout_s : float or None
    start_timeout_s : float
    max_kernel_tries : int
    log_output : bool
    """

    key: RunKey
    params_file: str
    notebook: str
    run_id: str
    tracking_uri: str
    output_dir: str
    overrides: dict = field(default_factory=dict)
    kernel_name: str = KERNEL_NAME
    cell_timeout_s: float | None = None
    start_timeout_s: float = 60.0
    max_kernel_tries: int = 3
    log_output: bool = False
    previous_run_id: str | None = None

    def parameters(self) -> dict[str, Any]:
        """The papermill parameters (the names of :data:`RUN_PARAMETERS`, and ``session`` where the key has one)."""
        out = {
            "params_file": self.params_file,
            "model": self.key.model,
            "augmentation": self.key.augmentation,
            "subject": int(self.key.subject),
            "overrides": dict(self.overrides),
            "tracking_uri": self.tracking_uri,
            "run_id": self.run_id,
            "output_dir": self.output_dir,
        }
        if self.key.session is not None:  # a session-less run's parameters stay as they were
            out["session"] = int(self.key.session)
        return out

    @property
    def output_notebook(self) -> Path:
        """Where the executed notebook is written."""
        return Path(self.output_dir) / Path(self.notebook).name


@dataclass(frozen=True)
class RunOutcome:
    """How one key of the grid ended.

    Attributes
    ----------
    key : RunKey
    status : str
        FINISHED, FAILED, KILLED, or SKIPPED (an earlier finished run reused).
    run_id : str or None
        The child run (for SKIPPED, the reused run).
    duration_s : float
        Wall time of the execution (0 when skipped).
    error : str or None
        The error report of a FAILED or KILLED run.
    notebook_path : str or None
        The executed notebook on local disk.
    store_status : str or None
        What the MLflow store still shows for the run when it could not record ``status``
        (a full or read-only store: RUNNING or SCHEDULED, until the next grid's sweep ends
        it KILLED); None when the store agrees (see :func:`check_store_statuses`).
    """

    key: RunKey
    status: str
    run_id: str | None
    duration_s: float = 0.0
    error: str | None = None
    notebook_path: str | None = None
    store_status: str | None = None

    def __post_init__(self) -> None:
        if self.status not in OUTCOME_STATUSES:
            raise ValueError(f"status = {self.status!r}: expected one of {list(OUTCOME_STATUSES)}")

    @property
    def minutes(self) -> float:
        """Wall time in minutes."""
        return self.duration_s / 60.0

    @property
    def ok(self) -> bool:
        """FINISHED or SKIPPED."""
        return self.status in ("FINISHED", "SKIPPED")


def close_run(
    client: MlflowClient, run_id: str, notebook: Path, status: str, err: BaseException | None
) -> tuple[str, str | None]:
    """Log the executed notebook (and the error), then end the run; returns (status, error)."""
    from papermill import PapermillExecutionError

    error = None if err is None else error_text(err)
    problems = []
    if err is not None and error is not None and not isinstance(err, PapermillExecutionError):
        try:
            mark_notebook_failed(notebook, error)
        except Exception as mark_err:  # a half-written notebook is still worth attaching
            problems.append(f"could not mark the notebook as failed: {mark_err}")
    try:
        if notebook.is_file():
            client.log_artifact(run_id, str(notebook), artifact_path="notebook")
            log_notebook_html(client, run_id, notebook)
        if err is not None and error is not None:
            client.log_text(run_id, error, "error.txt")
            client.set_tag(run_id, "error", error_summary(err))
    except Exception as log_err:
        # The notebook ran, but the run is incomplete without its notebook.
        problems.append(f"logging the notebook to MLflow failed: {error_summary(log_err)}")
        if status == "FINISHED":
            status = "FAILED"
    if problems:
        error = "\n".join([error or "", *problems]).strip() + "\n"
    try:
        client.set_terminated(run_id, status=status)
    except Exception as end_err:
        error = (error or "") + f"ending the MLflow run failed: {error_summary(end_err)}\n"
        if status == "FINISHED":
            status = "FAILED"
    return status, error


class NoResultsLogged(RuntimeError):
    """A run notebook ended without error but logged no :data:`RESULT_ARTIFACT`."""


def execute_run(task: RunTask) -> RunOutcome:
    """Execute the run notebook for one key and end its child run.

    The child run (``task.run_id``) must exist and be RUNNING. On success it
    ends FINISHED if it logged its :data:`RESULT_ARTIFACT`, else FAILED ("no results
    logged": the summary and the resume rule would find nothing); on any failure (an error in a cell, kernel death, a
    timeout) it ends FAILED with the executed notebook (error cell at the
    top) and ``error.txt`` attached, and the outcome is returned, not raised.
    On KeyboardInterrupt the run ends KILLED and the interrupt propagates.

    Parameters
    ----------
    task : RunTask

    Returns
    -------
    RunOutcome
    """
    start = time.monotonic()
    client = make_client(task.tracking_uri)
    notebook = task.output_notebook
    Path(task.output_dir).mkdir(parents=True, exist_ok=True)
    try:
        carry_checkpoint(client, task)
        ensure_kernel(task.kernel_name)
        execute_notebook(
            task.notebook,
            notebook,
            task.parameters(),
            cwd=Path(task.notebook).parent,
            kernel_name=task.kernel_name,
            cell_timeout_s=task.cell_timeout_s,
            start_timeout_s=task.start_timeout_s,
            max_tries=task.max_kernel_tries,
            log_output=task.log_output,
        )
    except KeyboardInterrupt as interrupt:
        close_run(client, task.run_id, notebook, "KILLED", interrupt)
        raise
    except Exception as err:
        status, error = close_run(client, task.run_id, notebook, "FAILED", err)
    else:
        if has_result(client, task.run_id):
            status, error = close_run(client, task.run_id, notebook, "FINISHED", None)
        else:  # a notebook that ran to its end but logged nothing the summary could read
            status, error = close_run(client, task.run_id, notebook, "FAILED", NoResultsLogged(
                f"no results logged: the notebook {Path(task.notebook).name} ran to its end but run "
                f"{task.run_id} has no {RESULT_ARTIFACT} (a run notebook logs it with "
                "RunLogger.log_dataframe(per_mask, 'results/per_mask.csv'))"))
    return RunOutcome(
        key=task.key,
        status=status,
        run_id=task.run_id,
        duration_s=time.monotonic() - start,
        error=error,
        notebook_path=str(notebook) if notebook.is_file() else None,
    )


# --------------------------------------------------------------------------- planning


@dataclass(frozen=True)
class PlannedRun:
    """What the grid will do with one key.

    Attributes
    ----------
    key : RunKey
    param_hash : str
        ``config_hash`` of the key's resolved config.
    action : str
        ``"run"`` or ``"skip"``.
    reason : str
        Why, in words.
    previous_run_id : str or None
        The latest earlier run of the key with the same hash.
    """

    key: RunKey
    param_hash: str
    action: str
    reason: str
    previous_run_id: str | None = None


def result_status(client: MlflowClient, run_id: str) -> tuple[bool | None, str]:
    """Whether run ``run_id`` has its :data:`RESULT_ARTIFACT`, and why not when it cannot tell.

    Returns
    -------
    (True, "") or (False, "")
        The artifact is there, or it is not (an artifacts folder may be deleted; a
        folder that does not exist is "not there" whether the artifact store lists it
        as empty or raises ``FileNotFoundError`` / MLflow's ``RESOURCE_DOES_NOT_EXIST``).
    (None, cause)
        The artifact store could not be read (an outage, permissions): cannot tell.
    """
    from mlflow.exceptions import MlflowException

    folder = RESULT_ARTIFACT.rpartition("/")[0]
    try:
        return any(f.path == RESULT_ARTIFACT for f in client.list_artifacts(run_id, folder)), ""
    except FileNotFoundError:
        return False, ""
    except MlflowException as err:
        if getattr(err, "error_code", None) == "RESOURCE_DOES_NOT_EXIST":
            return False, ""
        return None, f"{type(err).__name__}: {err.message}"
    except Exception as err:  # the artifact store's own errors (OSError, botocore, HTTP...)
        return None, f"{type(err).__name__}: {err}"


def has_result(client: MlflowClient, run_id: str) -> bool | None:
    """:func:`result_status` without the cause: True, False, or None when it cannot tell."""
    return result_status(client, run_id)[0]


def plan_grid(grid: Grid, tracking_uri: str, *, force: bool = False) -> list[PlannedRun]:
    """Decide, per key, whether to run it or reuse a finished run.

    A key is skipped when its latest child run with the current
    ``param_hash`` is FINISHED, still has its :data:`RESULT_ARTIFACT` (and
    ``force`` is off). Its latest run being FAILED, KILLED or still RUNNING
    (a driver that died, or another driver now) means run again. Reading a
    SQLite store that does not exist yet creates nothing.

    Raises
    ------
    StoreError
        If the store cannot be read.
    """
    db = sqlite_db_path(tracking_uri)
    runs = []
    client = None
    if db is None or db.exists():
        with store_operation(tracking_uri, "read the grid's runs"):
            client = make_client(tracking_uri)
            experiment = client.get_experiment_by_name(grid.name)
            if experiment is not None:
                runs = search_all_runs(client, [experiment.experiment_id], "tags.kind = 'run'")
    by_key: dict[tuple, list] = {}
    for run in runs:  # newest first
        tags = run.data.tags
        ident = (tags.get("model"), tags.get("augmentation"), tags.get("subject"), tags.get("session", ""))
        by_key.setdefault(ident, []).append(run)

    plan = []
    for key in grid.runs:
        param_hash = config_hash(grid.run_config(key))
        history = by_key.get(key.ident, [])
        same = [r for r in history if r.data.tags.get("param_hash") == param_hash]
        previous = same[0] if same else None
        previous_id = previous.info.run_id if previous else None
        if previous is not None and previous.info.status == "FINISHED":
            previous_id = str(previous.info.run_id)
            assert client is not None  # the runs were read through it
            if force:
                plan.append(PlannedRun(key, param_hash, "run", "--force", previous_id))
            elif (status := result_status(client, previous_id))[0] is False:
                reason = (f"finished run {previous_id[:8]} has no {RESULT_ARTIFACT} "
                          "(its artifacts are gone): run again")
                plan.append(PlannedRun(key, param_hash, "run", reason, previous_id))
            elif status[0] is None:
                # A store outage must not make finished runs look unfinished (and rerun them).
                reason = (f"finished in run {previous_id[:8]}, but whether it still has its "
                          f"{RESULT_ARTIFACT} cannot be told ({status[1]}): not rerun; "
                          "use --force to run it again")
                plan.append(PlannedRun(key, param_hash, "skip", reason, previous_id))
            else:
                reason = f"finished in run {previous_id[:8]} with the same parameters"
                plan.append(PlannedRun(key, param_hash, "skip", reason, previous_id))
        elif previous is not None:
            reason = f"last run {previous.info.run_id[:8]} with these parameters is {previous.info.status}"
            plan.append(PlannedRun(key, param_hash, "run", reason, previous_id))
        elif history:
            plan.append(PlannedRun(key, param_hash, "run", "parameters changed since the last run"))
        else:
            plan.append(PlannedRun(key, param_hash, "run", "no run yet"))
    return plan


def finished_run(
    client: MlflowClient, experiment_id: str, planned: PlannedRun, *, since_ms: int | None = None
) -> Run | None:
    """The latest FINISHED run of ``planned``'s key and hash that has its result, or None.

    With ``since_ms``, only a run started at or after that time counts (another
    driver's ``--force`` rerun, not the run this one was asked to replace).
    Used after a claim is taken: another driver may have finished the key
    between this driver's plan and its claim. A run whose result cannot be told
    (:func:`result_status` None: the artifact store is down) counts as finished, as
    in :func:`plan_grid`: an outage does not rerun finished work.
    """
    key = planned.key
    query = (f"tags.kind = 'run' and attributes.status = 'FINISHED' and tags.model = '{key.model}' "
             f"and tags.augmentation = '{key.augmentation}' and tags.subject = '{key.subject}' "
             f"and tags.param_hash = '{planned.param_hash}'")
    for run in search_all_runs(client, [experiment_id], query):  # newest first
        if run.data.tags.get("session", "") != key.ident[3]:
            continue
        if since_ms is not None and (run.info.start_time or 0) < since_ms:
            return None
        if has_result(client, run.info.run_id) is not False:
            return run
    return None


def create_parent_run(
    client: MlflowClient, experiment_id: str, grid: Grid, *, force: bool = False, n_to_run: int = 0
) -> str:
    """Create the RUNNING parent run of one grid invocation; returns its id.

    Tagged ``kind=grid`` with the grid, the git tags and the driver's identity.
    """
    tags = {
        "kind": "grid",
        "grid": grid.name,
        "grid_file": str(grid.path),
        "n_runs": str(len(grid.runs)),
        "n_to_run": str(n_to_run),
        "force": str(bool(force)).lower(),
        **git_tags(),
        **driver_tags(),
    }
    run = client.create_run(experiment_id, tags=tags, run_name=f"grid {time.strftime('%Y-%m-%d %H:%M:%S')}")
    client.log_artifact(run.info.run_id, str(grid.path), artifact_path="grid")
    return run.info.run_id


def create_child_run(
    client: MlflowClient,
    experiment_id: str,
    grid: Grid,
    key: RunKey,
    *,
    parent_run_id: str,
    param_hash: str | None = None,
) -> str:
    """Create the RUNNING child run of ``key`` under ``parent_run_id``; returns its id.

    Tags: ``mlflow.parentRunId``, ``kind=run``, ``model``, ``augmentation``,
    ``subject``, ``run_key``, ``grid``, ``grid_file``, ``param_hash``, the
    git tags and the driver's identity (:func:`robustemg.orchestration.stale.driver_tags`).
    """
    tags = {
        "mlflow.parentRunId": parent_run_id,
        "kind": "run",
        "grid": grid.name,
        "grid_file": str(grid.path),
        **key.tags,  # model, augmentation, subject (and session where the key has one)
        "run_key": key.name,
        "param_hash": param_hash or config_hash(grid.run_config(key)),
        **git_tags(),
        **driver_tags(),
    }
    return client.create_run(experiment_id, tags=tags, run_name=key.name).info.run_id


@dataclass
class GridReport:
    """What one grid invocation did.

    Attributes
    ----------
    grid_name : str
    tracking_uri : str
    plan : list of PlannedRun
    outcomes : list of RunOutcome
        One per key reached (all of them unless interrupted); empty for a dry run.
    experiment_id, parent_run_id : str or None
        None for a dry run.
    interrupted : bool
        True after Ctrl-C or a terminate signal (the running child and the
        parent are KILLED).
    signal : int or None
        The terminate signal that stopped the grid (None: Ctrl-C, or not stopped).
    store_error : str or None
        Why the grid stopped early when the store failed (one line); the runs
        it left open are closed by the next grid's stale sweep.
    stale_closed : list of str
        Runs of dead drivers this invocation ended KILLED before planning.
    stopped : str or None
        Why the grid stopped early (its first runs all failed the same way).
    parent_store_status : str or None
        What the store still shows for the parent run when it could not end it (RUNNING).
    """

    grid_name: str
    tracking_uri: str
    plan: list[PlannedRun]
    outcomes: list[RunOutcome] = field(default_factory=list)
    experiment_id: str | None = None
    parent_run_id: str | None = None
    interrupted: bool = False
    signal: int | None = None
    store_error: str | None = None
    stale_closed: list[str] = field(default_factory=list)
    stopped: str | None = None
    parent_store_status: str | None = None

    @property
    def failed(self) -> list[RunOutcome]:
        """Outcomes that are FAILED or KILLED."""
        return [o for o in self.outcomes if not o.ok]

    @property
    def status(self) -> str:
        """The parent run's status: KILLED if interrupted, FAILED if any run or the store failed."""
        if self.interrupted:
            return "KILLED"
        return "FAILED" if self.failed or self.store_error else "FINISHED"


def outcomes_frame(outcomes: Iterable[RunOutcome]) -> pd.DataFrame:
    """The outcome table: columns key, status, minutes, run_id."""
    return pd.DataFrame(
        [
            {"key": o.key.name, "status": o.status, "minutes": round(o.minutes, 2), "run_id": o.run_id or ""}
            for o in outcomes
        ],
        columns=["key", "status", "minutes", "run_id"],
    )


#: Footnote of an outcome table whose runs the store could not end (the status is marked ``*``).
STORE_OPEN_NOTE = (
    "* the store could not record this end: MLflow still shows the run {statuses}; the next grid "
    "start closes it KILLED (tag stale=true), or run `python -m robustemg runs --close-stale`"
)


def format_outcomes(outcomes: Iterable[RunOutcome]) -> str:
    """The outcome table as text: key, status, minutes, run_id.

    A run the store still shows open (``store_status``) has its status marked ``*`` and a
    footnote says what MLflow shows and who closes it.
    """
    outcomes = list(outcomes)
    frame = outcomes_frame(outcomes)
    if frame.empty:
        return "(no runs)"
    open_in_store = sorted({o.store_status for o in outcomes if o.store_status})
    if open_in_store:
        frame["status"] = [o.status + ("*" if o.store_status else "") for o in outcomes]
    text = frame.to_string(index=False, formatters={"minutes": "{:.2f}".format})
    if open_in_store:
        text += "\n" + STORE_OPEN_NOTE.format(statuses=" or ".join(open_in_store))
    return text


def check_store_statuses(report: GridReport) -> None:
    """After a store failure: mark the outcomes (and the parent) the store still shows open.

    A full or read-only store cannot record a run's end, so the outcome table would say
    FAILED or KILLED where MLflow shows RUNNING. Each outcome's run (and the parent) is
    read back from the store (reads still work on a full or read-only store); one the
    store shows RUNNING or SCHEDULED gets ``store_status``. A store that cannot even be
    read is left as it is: the next grid's sweep ends what it left open either way.
    """
    from .stale import OPEN_STATUSES

    try:
        client = make_client(report.tracking_uri)
        shown = {}
        for run_id in {o.run_id for o in report.outcomes if o.run_id and o.status != "SKIPPED"}:
            shown[run_id] = client.get_run(run_id).info.status
        parent = client.get_run(report.parent_run_id).info.status if report.parent_run_id else None
    except Exception:  # the store cannot be read either: nothing to compare with
        return
    report.outcomes = [
        dataclasses.replace(o, store_status=shown[o.run_id])
        if o.run_id in shown and shown[o.run_id] in OPEN_STATUSES and o.status not in OPEN_STATUSES else o
        for o in report.outcomes
    ]
    if parent in OPEN_STATUSES:
        report.parent_store_status = parent


def output_root_path(output_root: str | os.PathLike[str] | None) -> Path:
    """The scratch root: ``output_root`` made absolute, default ``<repo>/outputs``."""
    return Path(output_root).resolve() if output_root is not None else repo_root() / "outputs"


def make_run_task(
    grid: Grid,
    key: RunKey,
    run_id: str,
    tracking_uri: str,
    *,
    output_root: str | os.PathLike[str] | None = None,
    overrides: Mapping[str, Any] | None = None,
    **options: Any,
) -> RunTask:
    """The :class:`RunTask` of ``key`` logging into child run ``run_id``.

    Its scratch folder is ``<output_root>/<grid>/<key>-<run id[:8]>`` (default
    root ``<repo>/outputs``); ``options`` are further :class:`RunTask` fields
    (``kernel_name``, ``cell_timeout_s``, ...).
    """
    folder = output_root_path(output_root) / safe_name(grid.name) / f"{key.name}-{run_id[:8]}"
    return RunTask(
        key=key,
        params_file=str(grid.path),
        notebook=str(grid.notebook),
        run_id=run_id,
        tracking_uri=tracking_uri,
        output_dir=str(folder),
        overrides=dict(overrides or {}),
        **options,
    )


def close_parent(client: MlflowClient, report: GridReport, *, best_effort: bool = False) -> str | None:
    """Log the outcome table and ``n_<status>`` counts on the parent run, then end it.

    Returns None, or with ``best_effort`` the :class:`StoreError` message
    instead of raising it (the stale sweep of the next grid then ends the parent).
    """
    from mlflow.entities import Metric

    if report.parent_run_id is None:
        return None
    try:
        with store_operation(report.tracking_uri, "end the parent run"):
            counts = {s: sum(o.status == s for o in report.outcomes) for s in OUTCOME_STATUSES}
            client.log_text(report.parent_run_id, outcomes_frame(report.outcomes).to_csv(index=False),
                            "outcomes.csv")
            now_ms = int(time.time() * 1000)
            client.log_batch(
                report.parent_run_id,
                metrics=[Metric(f"n_{s.lower()}", float(n), now_ms, 0) for s, n in counts.items()],
            )
            client.set_terminated(report.parent_run_id, status=report.status)
    except StoreError as err:
        if not best_effort:
            raise
        return str(err)
    return None


def open_grid(
    grid: Grid, tracking_uri: str | None = None, *, force: bool = False, dry_run: bool = False
) -> GridReport:
    """The opening every driver shares: check the run notebook, resolve the store, sweep, plan.

    Unless ``dry_run``, runs of this grid left open by drivers that no longer
    exist are ended KILLED first (:func:`robustemg.orchestration.stale.close_stale_runs`),
    with the kernel folders such drivers left. A dry run creates and changes nothing.

    Parameters
    ----------
    grid : Grid
    tracking_uri : str, optional
        Resolved with :func:`robustemg.experiment.tracking.resolve_tracking_uri`.
    force : bool
        Rerun keys that already finished.
    dry_run : bool
        Only plan.

    Returns
    -------
    GridReport
        With its plan and ``stale_closed``, no outcomes yet.

    Raises
    ------
    NotebookError
        If the run notebook is missing or its parameters cell is.
    StoreError
        If the store cannot be read or the sweep cannot write.
    """
    check_notebook(grid.notebook, RUN_PARAMETERS)
    check_grid_data(grid)
    uri = resolve_tracking_uri(tracking_uri, grid)
    stale: list[str] = []
    db = sqlite_db_path(uri)
    if not dry_run and (db is None or db.exists()):
        remove_stale_kernel_dirs()
        with store_operation(uri, "close the runs of drivers that no longer exist"):
            client = make_client(uri)
            experiment = client.get_experiment_by_name(grid.name)
            if experiment is not None:
                closed_by = f"the grid started at {time.strftime('%Y-%m-%d %H:%M:%S')}"
                stale = [o.run.info.run_id for o in
                         close_stale_runs(client, [experiment.experiment_id], closed_by=closed_by)]
    report = GridReport(grid_name=grid.name, tracking_uri=uri, plan=plan_grid(grid, uri, force=force))
    report.stale_closed = stale
    return report


def start_grid(report: GridReport, kernel_name: str = KERNEL_NAME) -> str:
    """Register the kernel and create (or find) the grid's experiment on the store itself.

    Created on the store, not through a tracking server, so a SQLite store keeps
    its file artifact root whichever driver runs the grid. Sets
    ``report.experiment_id`` and returns it.

    Raises
    ------
    StoreError
        If the store cannot create the experiment.
    """
    ensure_kernel(kernel_name)  # once here: concurrent runs would race to register it
    with store_operation(report.tracking_uri, f"create the experiment {report.grid_name!r}"):
        report.experiment_id = get_or_create_experiment(report.grid_name, report.tracking_uri)
    return report.experiment_id


def all_skipped(report: GridReport) -> GridReport:
    """End a grid with nothing to run: every key SKIPPED, and no parent run created.

    A rerun that only confirms a finished grid would otherwise add an empty
    parent run to the experiment each time.
    """
    report.outcomes = [RunOutcome(p.key, "SKIPPED", p.previous_run_id) for p in report.plan]
    return report
