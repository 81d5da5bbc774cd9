"""The grid runner: one papermill execution of the run notebook per (model, augmentation, subject).

The driver (:func:`run_grid`) plans the grid against the MLflow store (a key
whose latest run with the current parameters FINISHED is skipped), creates the
experiment and a parent run, and then, per key, a RUNNING child run that
:func:`execute_run` fills: it executes the notebook with papermill, logs the
executed notebook and ends the child FINISHED, FAILED or KILLED. A failing run
never stops the grid.

:func:`execute_run` takes a plain, picklable :class:`RunTask` and returns a
:class:`RunOutcome`, so a Dask worker can call it unchanged (issue 7).
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import time
import traceback
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from .config import Grid, RunKey, config_hash
from .tracking import (
    get_or_create_experiment,
    git_tags,
    make_client,
    repo_root,
    resolve_tracking_uri,
    safe_name,
    search_all_runs,
    sqlite_db_path,
)

if TYPE_CHECKING:
    from mlflow import MlflowClient

__all__ = [
    "KERNEL_NAME",
    "RUN_PARAMETERS",
    "SUMMARY_PARAMETERS",
    "NotebookError",
    "ensure_kernel",
    "notebook_parameters",
    "check_notebook",
    "execute_notebook",
    "RunTask",
    "RunOutcome",
    "execute_run",
    "PlannedRun",
    "plan_grid",
    "create_parent_run",
    "create_child_run",
    "make_run_task",
    "GridReport",
    "run_grid",
    "format_outcomes",
    "SummaryOutcome",
    "run_summary",
]

#: The Jupyter kernel every notebook runs on: the project's venv.
KERNEL_NAME = "robustemg"
KERNEL_DISPLAY_NAME = "Python (robustemg)"
#: Parameters the run notebook's ``parameters`` cell must declare (papermill injects them).
RUN_PARAMETERS = (
    "params_file", "model", "augmentation", "subject", "overrides", "tracking_uri", "run_id", "output_dir",
)
#: Parameters the summary notebook must declare (``run_id`` is passed too when declared).
SUMMARY_PARAMETERS = ("params_file", "tracking_uri", "output_dir")
#: Outcome statuses: MLflow's terminal statuses plus SKIPPED (a finished run was reused).
OUTCOME_STATUSES = ("FINISHED", "FAILED", "KILLED", "SKIPPED")
# Failures that mean the kernel never started (a port race between concurrent
# kernels, a slow start): worth a fresh kernel, unlike an error in a cell.
_KERNEL_START_ERRORS = (
    "Address already in use",
    "Kernel didn't respond",
    "Kernel died before replying to kernel_info",
)
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_ERROR_TAG_CHARS = 500


class NotebookError(ValueError):
    """A notebook is missing, unreadable or lacks its ``parameters`` cell or names."""


# --------------------------------------------------------------------------- kernel


def ensure_kernel(name: str = KERNEL_NAME) -> str:
    """Make sure Jupyter knows kernel ``name``; register this interpreter's if not.

    The kernel is installed with ``python -m ipykernel install --sys-prefix``
    from the running interpreter (the project's venv), which is what ``make
    install`` does. A registered kernel whose interpreter no longer exists is
    re-registered.

    Returns
    -------
    str
        The kernel spec's folder.
    """
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    manager = KernelSpecManager()
    try:
        spec = manager.get_kernel_spec(name)
        exe = Path(spec.argv[0]) if spec.argv else None
        if exe is None or not exe.is_absolute() or exe.exists():
            return spec.resource_dir
    except NoSuchKernel:
        pass
    command = [
        sys.executable, "-m", "ipykernel", "install", "--sys-prefix",
        "--name", name, "--display-name", KERNEL_DISPLAY_NAME if name == KERNEL_NAME else name,
    ]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(
            f"kernel {name!r} is not registered and `{' '.join(command)}` failed: {done.stderr.strip()}"
        )
    return KernelSpecManager().get_kernel_spec(name).resource_dir


# --------------------------------------------------------------------------- notebooks


def notebook_parameters(path: str | Path) -> list[str]:
    """Names assigned in the notebook's ``parameters``-tagged cell, in order.

    Raises
    ------
    NotebookError
        If the file is missing or not a notebook, no cell is tagged
        ``parameters``, or that cell is not valid Python.
    """
    import nbformat

    path = Path(path)
    if not path.is_file():
        raise NotebookError(f"notebook = {str(path)!r}: no such file")
    try:
        nb = nbformat.read(path, as_version=4)
    except Exception as err:  # nbformat raises several unrelated types for a bad file
        raise NotebookError(f"notebook = {str(path)!r}: not a readable .ipynb ({err})") from err
    cells = [c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    if not cells:
        raise NotebookError(
            f"notebook = {str(path)!r}: no cell is tagged 'parameters'; papermill injects the run's "
            "parameters after that cell (in JupyterLab: select the cell, open the property "
            "inspector, add the tag 'parameters')"
        )
    try:
        tree = ast.parse(cells[0].source)
    except SyntaxError as err:
        raise NotebookError(f"notebook = {str(path)!r}: the parameters cell is not valid Python ({err})") from err
    names: list[str] = []
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        for target in targets:
            if isinstance(target, ast.Name) and target.id not in names:
                names.append(target.id)
    return names


def check_notebook(path: str | Path, required: Iterable[str] = ()) -> list[str]:
    """Check that a notebook exists, has a ``parameters`` cell and declares ``required``.

    Returns
    -------
    list of str
        The declared parameter names.

    Raises
    ------
    NotebookError
        Naming the notebook and the missing names.
    """
    names = notebook_parameters(path)
    absent = [n for n in required if n not in names]
    if absent:
        raise NotebookError(
            f"notebook = {str(path)!r}: the parameters cell does not declare {absent}; "
            f"expected all of {list(required)} (declared: {names})"
        )
    return names


def _kernel_extra_arguments(kernel_name: str) -> list[str]:
    """Silence an IPython kernel's own warnings (one TCP-encryption warning per start).

    Twelve identical warnings per grid would bury the outcome table; errors
    still show. Other kernels get no extra arguments.
    """
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        argv = KernelSpecManager().get_kernel_spec(kernel_name).argv
    except NoSuchKernel:
        return []
    return ["--IPKernelApp.log_level=ERROR"] if any("ipykernel" in a for a in argv) else []


def _cells_started(output_path: Path) -> bool:
    """Whether papermill began any cell (it records ``start_time`` in each cell's metadata)."""
    import nbformat

    if not output_path.is_file():
        return False
    try:
        nb = nbformat.read(output_path, as_version=4)
    except Exception:  # a half-written file: treat as started, never retry blindly
        return True
    return any(c.get("metadata", {}).get("papermill", {}).get("start_time") for c in nb.cells)


def _is_kernel_start_failure(err: BaseException, output_path: Path) -> bool:
    from nbclient.exceptions import DeadKernelError

    if _cells_started(output_path):
        return False
    return isinstance(err, DeadKernelError) or any(m in str(err) for m in _KERNEL_START_ERRORS)


def execute_notebook(
    input_path: str | Path,
    output_path: str | Path,
    parameters: Mapping[str, Any],
    *,
    cwd: str | Path,
    kernel_name: str = KERNEL_NAME,
    cell_timeout_s: float | None = None,
    start_timeout_s: float = 60.0,
    max_tries: int = 3,
    log_output: bool = False,
) -> int:
    """Execute a notebook with papermill, retrying a kernel that fails to start.

    A kernel start is retried (up to ``max_tries`` in all) on ZMQ "Address
    already in use", "Kernel didn't respond" or a kernel that died before its
    first cell; an error inside a cell is never retried.

    Parameters
    ----------
    input_path, output_path : path
        The notebook and where the executed copy goes (written cell by cell).
    parameters : mapping
        Injected after the ``parameters`` cell.
    cwd : path
        Working directory of the kernel.
    kernel_name : str
    cell_timeout_s : float, optional
        Per-cell execution limit (default: none).
    start_timeout_s : float
        Kernel start limit per try.
    max_tries : int
    log_output : bool
        Echo the notebook's output to the log.

    Returns
    -------
    int
        The number of tries used.

    Raises
    ------
    papermill.exceptions.PapermillExecutionError
        A cell raised (the saved notebook has papermill's error cell at the top).
    Exception
        Kernel death, a cell timeout, or the last kernel start failure.
    """
    import papermill as pm

    if max_tries < 1:
        raise ValueError(f"max_tries = {max_tries}: expected at least 1")
    output_path = Path(output_path)
    extra_arguments = _kernel_extra_arguments(kernel_name)
    for attempt in range(1, max_tries + 1):
        output_path.unlink(missing_ok=True)  # a stale copy would fool _cells_started
        try:
            pm.execute_notebook(
                str(input_path),
                str(output_path),
                parameters=dict(parameters),
                kernel_name=kernel_name,
                cwd=str(cwd),
                progress_bar=False,
                log_output=log_output,
                start_timeout=int(start_timeout_s),
                execution_timeout=None if cell_timeout_s is None else int(cell_timeout_s),
                extra_arguments=extra_arguments,
            )
            return attempt
        except pm.PapermillExecutionError:
            raise
        except Exception as err:
            if attempt < max_tries and _is_kernel_start_failure(err, output_path):
                time.sleep(0.5 * attempt)  # let the racing process take its port first
                continue
            raise
    raise AssertionError("unreachable: the loop returns or raises")


def _error_text(err: BaseException) -> str:
    """A readable error report: papermill's cell traceback, or the Python traceback."""
    from papermill import PapermillExecutionError

    if isinstance(err, PapermillExecutionError):
        return _ANSI.sub("", str(err)).strip() + "\n"
    return "".join(traceback.format_exception(err))


def _error_summary(err: BaseException) -> str:
    from papermill import PapermillExecutionError

    if isinstance(err, PapermillExecutionError):
        text = f"{err.ename}: {_ANSI.sub('', str(err.evalue))} (cell {err.exec_count})"
    else:
        text = f"{type(err).__name__}: {err}"
    return text if len(text) <= _ERROR_TAG_CHARS else text[: _ERROR_TAG_CHARS - 3] + "..."


def _mark_notebook_failed(path: Path, message: str) -> None:
    """Put an error cell at the top, as papermill does for cell errors.

    Papermill only adds its banner for errors raised inside a cell; a kernel
    death or a timeout would otherwise leave a notebook that looks unfinished
    but not failed.
    """
    import nbformat

    if not path.is_file():
        return
    nb = nbformat.read(path, as_version=4)
    cell = nbformat.v4.new_markdown_cell(
        '<span style="color:red; font-family:Helvetica Neue, Helvetica, Arial, sans-serif; '
        'font-size:2em;">Execution failed</span>\n\n```\n' + message.strip() + "\n```"
    )
    cell.metadata["tags"] = ["robustemg-error"]
    nb.cells.insert(0, cell)
    nbformat.write(nb, path)


# --------------------------------------------------------------------------- one run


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

    def parameters(self) -> dict[str, Any]:
        """The papermill parameters (the names of :data:`RUN_PARAMETERS`)."""
        return {
            "params_file": self.params_file,
            "model": self.key.model,
            "augmentation": self.key.augmentation,
            "subject": int(self.key.subject),
            "overrides": dict(self.overrides),
            "tracking_uri": self.tracking_uri,
            "run_id": self.run_id,
            "output_dir": self.output_dir,
        }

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
    """

    key: RunKey
    status: str
    run_id: str | None
    duration_s: float = 0.0
    error: str | None = None
    notebook_path: str | None = None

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


def _close_child(
    client: MlflowClient, run_id: str, notebook: Path, status: str, err: BaseException | None
) -> tuple[str, str | None]:
    """Log the executed notebook (and the error), then end the run; returns (status, error)."""
    from papermill import PapermillExecutionError

    error = None if err is None else _error_text(err)
    problems = []
    if err is not None and not isinstance(err, PapermillExecutionError):
        try:
            _mark_notebook_failed(notebook, error)
        except Exception as mark_err:  # a half-written notebook is still worth attaching
            problems.append(f"could not mark the notebook as failed: {mark_err}")
    try:
        if notebook.is_file():
            client.log_artifact(run_id, str(notebook), artifact_path="notebook")
        if err is not None:
            client.log_text(run_id, error, "error.txt")
            client.set_tag(run_id, "error", _error_summary(err))
    except Exception as log_err:
        # The notebook ran, but the run is incomplete without its notebook.
        problems.append(f"logging the notebook to MLflow failed: {_error_summary(log_err)}")
        if status == "FINISHED":
            status = "FAILED"
    if problems:
        error = "\n".join([error or "", *problems]).strip() + "\n"
    try:
        client.set_terminated(run_id, status=status)
    except Exception as end_err:
        error = (error or "") + f"ending the MLflow run failed: {_error_summary(end_err)}\n"
        if status == "FINISHED":
            status = "FAILED"
    return status, error


def execute_run(task: RunTask) -> RunOutcome:
    """Execute the run notebook for one key and end its child run.

    The child run (``task.run_id``) must exist and be RUNNING. On success it
    ends FINISHED; on any failure (an error in a cell, kernel death, a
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
        _close_child(client, task.run_id, notebook, "KILLED", interrupt)
        raise
    except Exception as err:
        status, error = _close_child(client, task.run_id, notebook, "FAILED", err)
    else:
        status, error = _close_child(client, task.run_id, notebook, "FINISHED", None)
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


def plan_grid(grid: Grid, tracking_uri: str, *, force: bool = False) -> list[PlannedRun]:
    """Decide, per key, whether to run it or reuse a finished run.

    A key is skipped when its latest child run with the current
    ``param_hash`` is FINISHED (and ``force`` is off). Its latest run being
    FAILED, KILLED or still RUNNING (a driver that died) means run again.
    Reading a SQLite store that does not exist yet creates nothing.
    """
    db = sqlite_db_path(tracking_uri)
    runs = []
    if db is None or db.exists():
        client = make_client(tracking_uri)
        experiment = client.get_experiment_by_name(grid.name)
        if experiment is not None:
            runs = search_all_runs(client, [experiment.experiment_id], "tags.kind = 'run'")
    by_key: dict[tuple, list] = {}
    for run in runs:  # newest first
        tags = run.data.tags
        by_key.setdefault((tags.get("model"), tags.get("augmentation"), tags.get("subject")), []).append(run)

    plan = []
    for key in grid.runs:
        param_hash = config_hash(grid.run_config(key))
        history = by_key.get((key.model, key.augmentation, str(key.subject)), [])
        same = [r for r in history if r.data.tags.get("param_hash") == param_hash]
        previous = same[0] if same else None
        previous_id = previous.info.run_id if previous else None
        if previous is not None and previous.info.status == "FINISHED":
            if force:
                plan.append(PlannedRun(key, param_hash, "run", "--force", previous_id))
            else:
                reason = f"finished in run {previous_id[:8]} with the same parameters"
                plan.append(PlannedRun(key, param_hash, "skip", reason, previous_id))
        elif previous is not None:
            reason = f"last run {previous_id[:8]} with these parameters is {previous.info.status}"
            plan.append(PlannedRun(key, param_hash, "run", reason, previous_id))
        elif history:
            plan.append(PlannedRun(key, param_hash, "run", "parameters changed since the last run"))
        else:
            plan.append(PlannedRun(key, param_hash, "run", "no run yet"))
    return plan


def create_parent_run(
    client: MlflowClient, experiment_id: str, grid: Grid, *, force: bool = False, n_to_run: int = 0
) -> str:
    """Create the RUNNING parent run of one grid invocation; returns its id."""
    tags = {
        "kind": "grid",
        "grid": grid.name,
        "grid_file": str(grid.path),
        "n_runs": str(len(grid.runs)),
        "n_to_run": str(n_to_run),
        "force": str(bool(force)).lower(),
        **git_tags(),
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
    ``subject``, ``run_key``, ``grid``, ``grid_file``, ``param_hash`` and the
    git tags.
    """
    tags = {
        "mlflow.parentRunId": parent_run_id,
        "kind": "run",
        "grid": grid.name,
        "grid_file": str(grid.path),
        "model": key.model,
        "augmentation": key.augmentation,
        "subject": str(key.subject),
        "run_key": key.name,
        "param_hash": param_hash or config_hash(grid.run_config(key)),
        **git_tags(),
    }
    return client.create_run(experiment_id, tags=tags, run_name=key.name).info.run_id


# --------------------------------------------------------------------------- the grid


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
        True after Ctrl-C (the running child and the parent are KILLED).
    """

    grid_name: str
    tracking_uri: str
    plan: list[PlannedRun]
    outcomes: list[RunOutcome] = field(default_factory=list)
    experiment_id: str | None = None
    parent_run_id: str | None = None
    interrupted: bool = False

    @property
    def failed(self) -> list[RunOutcome]:
        """Outcomes that are FAILED or KILLED."""
        return [o for o in self.outcomes if not o.ok]

    @property
    def status(self) -> str:
        """The parent run's status: KILLED if interrupted, FAILED if any run failed, else FINISHED."""
        if self.interrupted:
            return "KILLED"
        return "FAILED" if self.failed else "FINISHED"


def _outcomes_frame(outcomes: Iterable[RunOutcome]) -> pd.DataFrame:
    return pd.DataFrame(
        [
            {"key": o.key.name, "status": o.status, "minutes": round(o.minutes, 2), "run_id": o.run_id or ""}
            for o in outcomes
        ],
        columns=["key", "status", "minutes", "run_id"],
    )


def format_outcomes(outcomes: Iterable[RunOutcome]) -> str:
    """The outcome table as text: key, status, minutes, run_id."""
    frame = _outcomes_frame(outcomes)
    if frame.empty:
        return "(no runs)"
    return frame.to_string(index=False, formatters={"minutes": "{:.2f}".format})


def _output_root(output_root: str | Path | None) -> Path:
    return Path(output_root).resolve() if output_root is not None else repo_root() / "outputs"


def make_run_task(
    grid: Grid,
    key: RunKey,
    run_id: str,
    tracking_uri: str,
    *,
    output_root: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    **options: Any,
) -> RunTask:
    """The :class:`RunTask` of ``key`` logging into child run ``run_id``.

    Its scratch folder is ``<output_root>/<grid>/<key>-<run id[:8]>`` (default
    root ``<repo>/outputs``); ``options`` are further :class:`RunTask` fields
    (``kernel_name``, ``cell_timeout_s``, ...).
    """
    folder = _output_root(output_root) / safe_name(grid.name) / f"{key.name}-{run_id[:8]}"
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


def run_grid(
    grid: Grid,
    *,
    tracking_uri: str | None = None,
    force: bool = False,
    dry_run: bool = False,
    output_root: str | Path | None = None,
    progress: bool = True,
    kernel_name: str = KERNEL_NAME,
    cell_timeout_s: float | None = None,
    log_output: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
    cluster_options: Mapping[str, Any] | None = None,
) -> GridReport:
    """Run every key of ``grid`` that has no finished run with its current parameters.

    Parameters
    ----------
    grid : Grid
        From :func:`robustemg.config.load_grid` (``only`` filters applied there).
    tracking_uri : str, optional
        Resolved with :func:`robustemg.tracking.resolve_tracking_uri`.
    force : bool
        Rerun keys that already finished.
    dry_run : bool
        Only plan: nothing is created or executed.
    output_root : path, optional
        Scratch root (default ``<repo>/outputs``); each run writes to
        ``<root>/<grid>/<key>-<run id[:8]>/``.
    progress : bool
        A tqdm bar over runs (on stderr).
    kernel_name, cell_timeout_s, log_output
        Passed to :func:`execute_notebook`.
    scheduler : str, optional
        ``tcp://HOST:8786``: run each key as a task on that Dask cluster
        (:func:`robustemg.distributed.run_grid_on_cluster`, issue 7).
    workers : int, optional
        Start a Dask ``LocalCluster`` of this many worker processes instead.
        Without ``scheduler`` or ``workers`` the runs go one after another here.
    cluster_options : mapping, optional
        More keyword arguments of ``run_grid_on_cluster`` (``retries``,
        ``run_resource``, ``server_host``, ...); only with a cluster.

    Returns
    -------
    GridReport
        Failures are in the report, never raised; after Ctrl-C the report has
        ``interrupted=True``.

    Raises
    ------
    NotebookError
        If the run notebook is missing or its parameters cell is (before
        anything is created).
    """
    if scheduler is not None or workers is not None:
        from .distributed import run_grid_on_cluster

        return run_grid_on_cluster(
            grid, scheduler=scheduler, workers=workers, tracking_uri=tracking_uri, force=force,
            dry_run=dry_run, output_root=output_root, progress=progress, kernel_name=kernel_name,
            cell_timeout_s=cell_timeout_s, log_output=log_output, **dict(cluster_options or {}),
        )
    if cluster_options:
        raise ValueError(
            f"cluster_options = {dict(cluster_options)!r}: only used with scheduler or workers"
        )
    from tqdm.auto import tqdm

    check_notebook(grid.notebook, RUN_PARAMETERS)
    uri = resolve_tracking_uri(tracking_uri, grid)
    plan = plan_grid(grid, uri, force=force)
    report = GridReport(grid_name=grid.name, tracking_uri=uri, plan=plan)
    if dry_run:
        return report

    ensure_kernel(kernel_name)
    client = make_client(uri)
    report.experiment_id = get_or_create_experiment(grid.name, uri)
    n_to_run = sum(p.action == "run" for p in plan)
    report.parent_run_id = create_parent_run(client, report.experiment_id, grid, force=force, n_to_run=n_to_run)
    root = _output_root(output_root)
    child_id, child_start = None, 0.0  # the child that is RUNNING right now, for Ctrl-C
    if progress:
        tqdm.write(
            f"grid '{grid.name}': {len(plan)} runs, {len(plan) - n_to_run} already finished, "
            f"{n_to_run} to run; store {uri}",
            file=sys.stderr,
        )
    bar = tqdm(plan, desc=grid.name, unit="run", disable=not progress, file=sys.stderr)
    try:
        for planned in bar:
            bar.set_postfix_str(planned.key.name)
            if planned.action == "skip":
                report.outcomes.append(RunOutcome(planned.key, "SKIPPED", planned.previous_run_id))
                continue
            child_start = time.monotonic()
            child_id = create_child_run(
                client, report.experiment_id, grid, planned.key,
                parent_run_id=report.parent_run_id, param_hash=planned.param_hash,
            )
            task = make_run_task(
                grid, planned.key, child_id, uri, output_root=root,
                kernel_name=kernel_name, cell_timeout_s=cell_timeout_s, log_output=log_output,
            )
            outcome = execute_run(task)
            child_id = None
            report.outcomes.append(outcome)
            if progress:
                bar.write(f"{outcome.key.name}: {outcome.status} ({outcome.minutes:.2f} min)")
    except KeyboardInterrupt:
        report.interrupted = True
        if child_id is not None:
            # execute_run already ended it KILLED unless Ctrl-C came before it started.
            client.set_terminated(child_id, status="KILLED")
            report.outcomes.append(RunOutcome(
                planned.key, "KILLED", child_id, duration_s=time.monotonic() - child_start,
                error="interrupted (KeyboardInterrupt)\n",
            ))
    finally:
        bar.close()
        _close_parent(client, report)
    return report


def _close_parent(client: MlflowClient, report: GridReport) -> None:
    counts = {s: sum(o.status == s for o in report.outcomes) for s in OUTCOME_STATUSES}
    client.log_text(report.parent_run_id, _outcomes_frame(report.outcomes).to_csv(index=False), "outcomes.csv")
    from mlflow.entities import Metric

    now_ms = int(time.time() * 1000)
    client.log_batch(
        report.parent_run_id,
        metrics=[Metric(f"n_{s.lower()}", float(n), now_ms, 0) for s, n in counts.items()],
    )
    client.set_terminated(report.parent_run_id, status=report.status)


# --------------------------------------------------------------------------- summary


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
    ensure_kernel(kernel_name)
    client = make_client(uri)
    experiment_id = get_or_create_experiment(grid.name, uri)
    tags = {"kind": "summary", "grid": grid.name, "grid_file": str(grid.path), **git_tags()}
    run = client.create_run(experiment_id, tags=tags, run_name=f"summary {time.strftime('%Y-%m-%d %H:%M:%S')}")
    run_id = run.info.run_id
    out_dir = _output_root(output_root) / safe_name(grid.name) / f"summary-{run_id[:8]}"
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
        _close_child(client, run_id, notebook, "KILLED", interrupt)
        raise
    except Exception as err:
        _log_outputs(client, run_id, out_dir, skip=notebook)
        status, error = _close_child(client, run_id, notebook, "FAILED", err)
    else:
        _log_outputs(client, run_id, out_dir, skip=notebook)
        status, error = _close_child(client, run_id, notebook, "FINISHED", None)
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
