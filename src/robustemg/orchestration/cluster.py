"""The cluster driver: the grid's keys as tasks on a ``dask.distributed`` cluster.

:func:`run_grid_on_cluster` does what the sequential driver
(:func:`robustemg.orchestration.local.run_grid`) does, with the runs executed
as Dask tasks: ``--scheduler tcp://HOST:8786`` connects to a running cluster,
``--workers N`` starts a :class:`distributed.LocalCluster` of N
single-threaded worker processes on this machine. Each task is
:func:`run_task` on a picklable :class:`DistributedTask`; it calls
:func:`robustemg.orchestration.runs.execute_run` (papermill, with its
kernel-start retries) on the worker.

Tracking
--------
Concurrent runs log through an ``mlflow server`` (:mod:`robustemg.orchestration.server`),
never straight into SQLite. With a ``sqlite:///`` tracking URI the driver
creates the experiment on the store itself (so its artifact root is the
store's ``artifacts/`` folder, as for sequential grids), starts a server on
that store (loopback, free port, one server process), passes the server's
``http://`` URI to every task and stops the server at the end. An ``http(s)``
URI (a shared server: PostgreSQL backend for clusters) or a database URL is
used as given. The driver creates the experiment, the parent run and one
SCHEDULED child per key before it submits any task.

Attempts and MLflow states
--------------------------
One *attempt* (one execution of a task on a worker) logs into one MLflow run.
All attempts of a key carry the tag ``task_id`` = the id of the key's first
child, which the driver created SCHEDULED. Dask runs a task's attempts one
after another: when a worker dies the scheduler resubmits the task elsewhere
(up to ``distributed.scheduler.allowed-failures`` times, default 3, then the
future fails with ``KilledWorker``); an exception raised by the task is
resubmitted ``retries`` times. An attempt begins by reading the attempts of
its key (:func:`claim_attempt`):

1. one is FINISHED: an earlier attempt completed and its worker died before
   reporting; that run is the result and nothing runs again;
2. one ended FAILED or KILLED by itself (a cell error, a timeout): that is
   the key's result, as in a sequential grid (cell errors are not retried);
3. RUNNING ones were claimed by an attempt that is gone (its worker died):
   each is ended FAILED with the tags ``lost=true`` and ``error``;
4. the first child still SCHEDULED is claimed (set RUNNING); otherwise a new
   child is created with the first one's tags plus ``attempt`` and
   ``retry_of``, and the attempt runs in it.

A run becomes FINISHED only when ``execute_run`` ended it after the whole
notebook ran and was logged; a lost attempt is FAILED. When all futures are
done the driver ends whatever is still SCHEDULED or RUNNING for a failed
future FAILED (``lost=true``), and should two attempts of a key have finished
(only possible if Dask ran them at once, after a network partition) ends all
but the reported one FAILED (``duplicate=true``). So each key ends with at
most one FINISHED child, and :func:`robustemg.orchestration.runs.plan_grid` (the resume
rule, applied before submission) skips it next time.

Threads
-------
A worker with ``nthreads`` threads runs that many tasks at once, so a task
gets ``nthreads // concurrent`` threads (:func:`worker_threads`): 1 for
``dask worker --nthreads 1``. Submitting with ``run_resource="run"`` to
workers started with ``--resources run=1 --nthreads K`` gives each run K
threads. The count reaches the notebook as the override ``train.num_threads``
(``torch.set_num_threads``) and the kernel's ``OMP_NUM_THREADS``/BLAS
variables, so two workers on two cores do not oversubscribe them.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import sys
import time
import warnings
from collections.abc import Iterable, Iterator, MutableMapping
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..core.paths import repo_root
from ..experiment.config import Grid
from ..experiment.tracking import (
    TERMINAL_STATUSES,
    StoreError,
    artifact_root,
    make_client,
    mask_credentials,
    safe_name,
    search_all_runs,
    sqlite_db_path,
    store_error,
    store_operation,
)
from .claims import KeyClaims
from .failstop import DEFAULT_STOP_AFTER, FailureStreak
from .kernel import KERNEL_NAME
from .runs import (
    GridReport,
    PlannedRun,
    RunOutcome,
    RunTask,
    all_skipped,
    check_store_statuses,
    close_parent,
    create_child_run,
    create_parent_run,
    execute_run,
    finished_run,
    make_run_task,
    open_grid,
    start_grid,
)
from .server import LOOPBACK, MlflowServer, start_server
from .signals import Terminated

if TYPE_CHECKING:
    from distributed import Client, LocalCluster
    from mlflow import MlflowClient
    from mlflow.entities import Run

__all__ = [
    "TASK_TAG",
    "DEFAULT_RETRIES",
    "THREAD_ENV_VARS",
    "DistributedTask",
    "Attempt",
    "worker_threads",
    "attempts_of",
    "claim_attempt",
    "run_task",
    "open_cluster",
    "close_local_cluster",
    "tracking_for_tasks",
    "run_grid_on_cluster",
]

#: Tag shared by every attempt of one key: the id of the key's first child run.
TASK_TAG = "task_id"
#: Resubmissions of a task that raised (worker deaths are counted by the scheduler).
DEFAULT_RETRIES = 2
#: How a task's outcome says that the store failed under it (the driver then stops the grid).
STORE_ERROR_PREFIX = "StoreError: "
#: glibc's heap-trim threshold, which a Dask nanny sets for its worker (see drop_nanny_malloc_trim).
MALLOC_TRIM_VAR = "MALLOC_TRIM_THRESHOLD_"
#: Thread-count variables the kernel inherits (torch's OpenMP pool and BLAS).
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
# Tags that describe one attempt, not the key: not copied to a retry's run.
_ATTEMPT_TAGS = ("attempt", "retry_of", "lost", "duplicate", "error", "worker", "worker_host",
                 "worker_pid", "torch_threads")
_LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
# With an http:// tracking URI MLflow prints two "View run ... at" lines (and
# makes one more request) for every run it ends: a line pair per run and
# attempt, from the driver and every worker, would bury the outcome table.
_QUIET_MLFLOW = {"MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT": "true"}
#: HTTP retries of the driver and its workers against the server the driver started on a
#: SQLite store. MLflow's defaults (7 retries, backoff factor 2) wait minutes per call on a
#: server whose store is full or read-only, and a loopback server does not come back by
#: waiting: 2 quick retries, then the store error is reported (seconds, not 8 minutes).
_LOCAL_SERVER_RETRIES = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1"}


@dataclass(frozen=True)
class DistributedTask:
    """One key of the grid as a Dask task; plain data, picklable.

    Attributes
    ----------
    run : RunTask
        The template: key, notebook, grid file, tracking URI (the server's),
        kernel settings and ``run_id`` = the key's first child (SCHEDULED).
        Each attempt replaces ``run_id``, ``output_dir`` (computed on the
        worker) and ``overrides`` (plus the thread count).
    experiment_id : str
    grid_name : str
    output_root : str or None
        Scratch root; None: ``<repo>/outputs`` of the worker's checkout.
    driver_root : str
        The driver's repository root: a worker whose checkout is elsewhere
        finds the notebook and grid file at the same relative paths.
    threads : int or None
        Threads per run; None: from the worker (:func:`worker_threads`).
    run_resource : str or None
        The Dask resource each run holds one unit of (see :func:`worker_threads`).
    """

    run: RunTask
    experiment_id: str
    grid_name: str
    output_root: str | None
    driver_root: str
    threads: int | None = None
    run_resource: str | None = None

    @property
    def task_id(self) -> str:
        """The key's first child run id (the ``task_id`` tag of every attempt)."""
        return self.run.run_id


@dataclass(frozen=True)
class Attempt:
    """What :func:`claim_attempt` decided.

    Attributes
    ----------
    run_id : str
        The run this attempt logs into, or the run that already holds the
        result when ``result`` is set.
    number : int
        1 for the first attempt.
    result : str or None
        FINISHED, FAILED or KILLED when an earlier attempt already ended the
        key (nothing is executed); None when this attempt runs.
    lost : tuple of str
        Runs of vanished attempts that were just ended FAILED.
    """

    run_id: str
    number: int
    result: str | None = None
    lost: tuple[str, ...] = ()


# --------------------------------------------------------------------------- worker side


def worker_threads(worker: Any = None, run_resource: str | None = None) -> int:
    """Threads one run may use on ``worker``: its threads over the runs it holds at once.

    Parameters
    ----------
    worker : distributed.Worker, optional
        Default: the worker running the current task.
    run_resource : str, optional
        A resource each run holds one unit of; a worker with ``--resources
        run=1 --nthreads 4`` runs one run at a time with 4 threads. Without
        it a worker runs ``nthreads`` tasks at once, one thread each.

    Returns
    -------
    int
        At least 1.
    """
    if worker is None:
        from distributed import get_worker

        worker = get_worker()
    state = getattr(worker, "state", worker)
    nthreads = int(state.nthreads)
    if nthreads < 1:
        raise ValueError(f"worker nthreads = {nthreads}: expected at least 1")
    concurrent = nthreads
    if run_resource is not None:
        slots = (state.total_resources or {}).get(run_resource)
        if slots:
            concurrent = max(1, min(nthreads, int(slots)))
    return max(1, nthreads // concurrent)


def attempts_of(client: MlflowClient, experiment_id: str, task_id: str) -> list[Run]:
    """Every run of one key's task (tag ``task_id``), newest first."""
    return search_all_runs(client, [experiment_id], f"tags.{TASK_TAG} = '{task_id}'")


def _attempt_number(run: Run) -> int:
    try:
        return int(run.data.tags.get("attempt", "1"))
    except ValueError:
        return 1


def claim_attempt(client: MlflowClient, task: DistributedTask, *, worker: str = "") -> Attempt:
    """Apply the attempt rule of the module docstring; returns the run to execute in.

    Parameters
    ----------
    client : MlflowClient
        On the task's tracking URI.
    task : DistributedTask
    worker : str
        Where this attempt runs (tagged on its run).

    Returns
    -------
    Attempt

    Raises
    ------
    ValueError
        If the task's first child run does not exist.
    """
    runs = attempts_of(client, task.experiment_id, task.task_id)
    by_id = {r.info.run_id: r for r in runs}
    if task.task_id not in by_id:
        raise ValueError(
            f"task_id = {task.task_id!r}: no run with tag {TASK_TAG}={task.task_id} in experiment "
            f"{task.experiment_id} ({task.run.tracking_uri}); the driver creates it before submitting"
        )
    number = 1 + max((_attempt_number(r) for r in runs if r.info.status != "SCHEDULED"), default=0)
    finished = [r for r in runs if r.info.status == "FINISHED"]
    if finished:
        return Attempt(finished[0].info.run_id, _attempt_number(finished[0]), result="FINISHED")
    ended = [
        r for r in runs
        if r.info.status in TERMINAL_STATUSES and r.data.tags.get("lost") != "true"
    ]
    if ended:
        return Attempt(ended[0].info.run_id, _attempt_number(ended[0]), result=ended[0].info.status)

    lost = []
    for run in runs:
        if run.info.status == "RUNNING":
            who = run.data.tags.get("worker", "an unknown worker")
            client.set_tag(run.info.run_id, "lost", "true")
            client.set_tag(
                run.info.run_id, "error",
                f"attempt {_attempt_number(run)} on {who} stopped without ending its run "
                "(the worker died); the task was retried",
            )
            client.set_terminated(run.info.run_id, status="FAILED")
            lost.append(run.info.run_id)

    tags = {
        "attempt": str(number),
        "worker": worker,
        "worker_host": socket.gethostname(),
        "worker_pid": str(os.getpid()),
    }
    first = by_id[task.task_id]
    if first.info.status == "SCHEDULED":
        for name, value in tags.items():
            client.set_tag(task.task_id, name, value)
        client.update_run(task.task_id, status="RUNNING")
        return Attempt(task.task_id, number, lost=tuple(lost))

    inherited = {
        k: v for k, v in first.data.tags.items()
        if k not in _ATTEMPT_TAGS and (not k.startswith("mlflow.") or k == "mlflow.parentRunId")
    }
    previous = lost[0] if lost else runs[0].info.run_id
    run = client.create_run(
        task.experiment_id,
        tags={**inherited, **tags, "retry_of": previous},
        run_name=first.info.run_name,
    )
    return Attempt(run.info.run_id, number, lost=tuple(lost))


def _localise(path: str, driver_root: str) -> str:
    """``path`` if it exists here, else the same path relative to this worker's checkout."""
    if Path(path).exists():
        return path
    try:
        relative = Path(path).relative_to(driver_root)
    except ValueError:
        return path
    candidate = repo_root() / relative
    return str(candidate) if candidate.exists() else path


def _attempt_output_dir(task: DistributedTask, run_id: str) -> str:
    root = Path(task.output_root) if task.output_root else repo_root() / "outputs"
    return str(root / safe_name(task.grid_name) / f"{task.run.key.name}-{run_id[:8]}")


def run_task(task: DistributedTask) -> RunOutcome:
    """Execute one key on the current Dask worker (or in-process, outside one).

    Claims an attempt (:func:`claim_attempt`), sets the thread count, runs
    :func:`robustemg.orchestration.runs.execute_run` in the attempt's run and returns its
    outcome. A key an earlier attempt already ended returns that result.

    Parameters
    ----------
    task : DistributedTask

    Returns
    -------
    RunOutcome
    """
    start = time.monotonic()
    try:
        from distributed import get_worker

        worker = get_worker()
        where = str(worker.address)
    except ValueError:  # not inside a Dask task: a direct call (tests, debugging)
        worker, where = None, f"{socket.gethostname()}:{os.getpid()}"
    if task.threads is not None:
        threads = int(task.threads)
    elif worker is not None:
        threads = worker_threads(worker, task.run_resource)
    else:
        threads = 1
    if threads < 1:
        raise ValueError(f"threads = {threads}: expected at least 1")

    for name, value in _QUIET_MLFLOW.items():
        os.environ.setdefault(name, value)
    try:
        with store_operation(task.run.tracking_uri, f"start the run of {task.run.key.name} on {where}"):
            client = make_client(task.run.tracking_uri)
            attempt = claim_attempt(client, task, worker=where)
            if attempt.result is not None:
                error = None
                if attempt.result != "FINISHED":
                    error = client.get_run(attempt.run_id).data.tags.get("error", attempt.result)
                return RunOutcome(task.run.key, attempt.result, attempt.run_id, time.monotonic() - start, error)
            client.set_tag(attempt.run_id, "torch_threads", str(threads))
    except StoreError as err:
        if isinstance(err.__cause__, ValueError):  # no first child: a driver bug, not the store
            raise err.__cause__ from None
        # A store that cannot take the claim (full, read-only) is not helped by Dask retrying the
        # task (nor by a "Compute Failed" traceback per try): the driver stops on it in one line.
        # What failed and why, apart: the driver words the line for the store behind this URI.
        return RunOutcome(task.run.key, "FAILED", task.task_id, time.monotonic() - start,
                          error=f"{STORE_ERROR_PREFIX}{err.what}\t{err.cause}" if err.what else
                          STORE_ERROR_PREFIX + str(err))
    # The kernel is a child of this process and inherits its environment; every
    # task of this worker computes the same count, so concurrent tasks agree.
    for name in THREAD_ENV_VARS:
        os.environ[name] = str(threads)
    drop_nanny_malloc_trim()
    run = dataclasses.replace(
        task.run,
        run_id=attempt.run_id,
        notebook=_localise(task.run.notebook, task.driver_root),
        params_file=_localise(task.run.params_file, task.driver_root),
        output_dir=_attempt_output_dir(task, attempt.run_id),
        overrides={**task.run.overrides, "train.num_threads": threads},
    )
    return execute_run(run)


def drop_nanny_malloc_trim(environ: MutableMapping[str, str] | None = None) -> bool:
    """Remove the nanny's ``MALLOC_TRIM_THRESHOLD_`` from the environment a run's kernel inherits.

    A Dask nanny starts its worker with ``MALLOC_TRIM_THRESHOLD_=65536``
    (``distributed.nanny.pre-spawn-environ``), so that the worker hands freed memory back to
    the OS. A kernel that inherits it does the same after every large free: torch's
    temporaries of each layer are then faulted in afresh at every allocation. Measured on a
    demo CNN3D run (2 epochs, one thread): 30.7 s wall, 17.8 s of it system time, 6.0 M page
    faults, against 13.3 s, 0.9 s and 0.28 M without it; the demo grid on ``--workers 2`` took
    2.3x longer than it should. The variable is dropped only where it holds the nanny's
    value (the ``distributed`` config's), so one a user set to something else is kept.

    Parameters
    ----------
    environ : mutable mapping, optional
        The environment to edit; ``os.environ`` by default.

    Returns
    -------
    bool
        Whether it was removed.
    """
    environ = os.environ if environ is None else environ
    value = environ.get(MALLOC_TRIM_VAR)
    if value is None:
        return False
    try:
        import dask
        import distributed  # noqa: F401  (registers the distributed.* config the nanny reads)

        nanny_value = (dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {}).get(MALLOC_TRIM_VAR)
    except ImportError:  # no dask: no nanny set it
        return False
    if nanny_value is None or str(nanny_value) != value:
        return False
    del environ[MALLOC_TRIM_VAR]
    return True


# --------------------------------------------------------------------------- driver side


@contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables the caller has not set, restoring them afterwards."""
    added = [name for name in values if name not in os.environ]
    os.environ.update({name: values[name] for name in added})
    try:
        yield
    finally:
        for name in added:
            os.environ.pop(name, None)


@contextmanager
def open_cluster(
    scheduler: str | None = None,
    workers: int | None = None,
    *,
    host: str = LOOPBACK,
    connect_timeout_s: float = 30.0,
    worker_timeout_s: float = 120.0,
) -> Iterator[tuple[Client, LocalCluster | None]]:
    """A Dask client on ``scheduler``, or on a new LocalCluster of ``workers`` processes.

    The LocalCluster has single-threaded worker processes (each run's
    notebook is a kernel process of its worker) on ``host``, no dashboard,
    and is closed on exit.

    Yields
    ------
    (distributed.Client, distributed.LocalCluster or None)

    Raises
    ------
    ValueError
        Unless exactly one of ``scheduler`` and ``workers`` is given, or for
        ``workers < 1``.
    TimeoutError
        If no worker joins within ``worker_timeout_s``.
    """
    from distributed import Client, LocalCluster

    if (scheduler is None) == (workers is None):
        raise ValueError(
            f"scheduler = {scheduler!r}, workers = {workers!r}: expected exactly one "
            "(a tcp://HOST:8786 address or a number of local workers)"
        )
    with ExitStack() as stack:
        cluster = None
        if workers is not None:
            if int(workers) < 1:
                raise ValueError(f"workers = {workers}: expected at least 1")
            with warnings.catch_warnings():
                # Without a dashboard the scheduler still serves /health on 8787 or,
                # when that is taken, on a free port: the warning about it is noise.
                warnings.filterwarnings("ignore", message="Port .* is already in use", category=UserWarning)
                cluster = stack.enter_context(
                    LocalCluster(
                        n_workers=int(workers), threads_per_worker=1, processes=True,
                        host=host, dashboard_address=None,
                    )
                )
            client = stack.enter_context(Client(cluster, timeout=f"{connect_timeout_s}s"))
            # Runs before the Client and the LocalCluster exits (which are then no-ops).
            stack.callback(close_local_cluster, client, cluster)
        else:
            client = stack.enter_context(Client(scheduler, timeout=f"{connect_timeout_s}s"))
        try:
            client.wait_for_workers(1, timeout=worker_timeout_s)
        except TimeoutError as err:
            raise TimeoutError(
                f"no Dask worker joined {client.scheduler.address} within {worker_timeout_s:g} s; "
                "start some with `dask worker tcp://HOST:8786 --nthreads 1 --nworkers K`"
            ) from err
        yield client, cluster


@contextmanager
def _quiet_loggers(*prefixes: str) -> Iterator[None]:
    """Only CRITICAL records from the loggers named ``prefix`` or ``prefix.*`` inside the block."""
    import logging

    names = [name for name in logging.root.manager.loggerDict
             if any(name == p or name.startswith(p + ".") for p in prefixes)]
    loggers = [logging.getLogger(name) for name in {*prefixes, *names}]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


def _silence_this_worker() -> None:
    """Run on a local worker as its cluster closes: nothing it or its task prints reaches the terminal.

    A worker stopped mid-run logs its cancelled task, a heartbeat to a scheduler that is
    gone, and papermill's DeadKernelError / ZMQError tracebacks when its kernel goes; after
    an interrupt the driver says what happened in one line. Its stdout and stderr (the
    driver's, inherited) become /dev/null and logging is off for the rest of its life.
    """
    import logging

    logging.disable(logging.CRITICAL)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in (1, 2):
            os.dup2(devnull, fd)
    finally:
        os.close(devnull)


def close_local_cluster(client: Client, cluster: LocalCluster, *, cancel: Iterable[Any] = (),
                        silence_timeout_s: float = 5.0) -> None:
    """Close a LocalCluster this driver started, quietly, leaving none of its kernels or kernel folders.

    The workers are silenced first (:func:`_silence_this_worker`; a worker that does not
    answer within ``silence_timeout_s`` is closed anyway), the futures ``cancel`` cancelled, the
    client and the cluster closed with the driver's ``distributed`` loggers quiet (the nanny
    kills a worker whose task still runs after 4 s, and says so). A worker killed mid-run
    cannot remove its kernel's connection folder (it holds the kernel's signing key, see
    :func:`robustemg.orchestration.notebook.execute_notebook`): the kernels of this
    process's workers still alive are stopped, and the folders of processes that no longer
    exist removed (:func:`robustemg.orchestration.stale.remove_stale_kernel_dirs`). Closing
    twice does nothing the second time.
    """
    import psutil

    from .notebook import KERNEL_DIR_PREFIX
    from .stale import remove_stale_kernel_dirs

    if getattr(cluster, "_robustemg_closed", False):
        return
    # Our own marker on distributed's LocalCluster, which declares no such attribute.
    cluster._robustemg_closed = True  # type: ignore[attr-defined]
    kernels = []
    for process in psutil.Process().children(recursive=True):
        try:
            if any(KERNEL_DIR_PREFIX in part for part in process.cmdline()):
                kernels.append(process)
        except psutil.Error:
            continue
    with _quiet_loggers("distributed", "tornado", "asyncio"):
        pool = ThreadPoolExecutor(max_workers=1)
        try:
            pool.submit(client.run, _silence_this_worker, on_error="ignore").result(timeout=silence_timeout_s)
        except Exception:  # a worker that hangs or is gone: close it loudly rather than wait
            pass
        finally:
            pool.shutdown(wait=False)
        if cancel:
            try:
                client.cancel(list(cancel), force=True)
            except Exception:  # closing the cluster below ends them anyway
                pass
        client.close()
        cluster.close()
    for kernel in kernels:
        try:
            kernel.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(kernels, timeout=10)
    for kernel in alive:
        try:
            kernel.kill()
        except psutil.NoSuchProcess:
            pass
    remove_stale_kernel_dirs()


def tracking_for_tasks(
    tracking_uri: str,
    *,
    server_host: str = LOOPBACK,
    server_log: str | os.PathLike | None = None,
    startup_timeout_s: float = 120.0,
) -> tuple[str, MlflowServer | None]:
    """The URI tasks log to: a server started on a SQLite store, else ``tracking_uri``.

    Parameters
    ----------
    tracking_uri : str
        The grid's resolved tracking URI.
    server_host : str
        Interface of a server started here.
    server_log : path, optional
        Its log file.
    startup_timeout_s : float

    Returns
    -------
    (str, MlflowServer or None)
        The URI, and the server started here (the caller stops it), if any.
    """
    if sqlite_db_path(tracking_uri) is None:
        return tracking_uri, None
    server = start_server(
        tracking_uri,
        host=server_host,
        artifacts_destination=artifact_root(tracking_uri),
        log_path=server_log,
        startup_timeout_s=startup_timeout_s,
    )
    return server.url, server


def _is_loopback_address(address: str) -> bool:
    host = address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in _LOOPBACK_NAMES


def _end_open_attempts(client: MlflowClient, experiment_id: str, task_id: str, status: str, why: str) -> None:
    """End every SCHEDULED or RUNNING attempt of a task (``lost=true`` for FAILED)."""
    for run in attempts_of(client, experiment_id, task_id):
        if run.info.status in ("SCHEDULED", "RUNNING"):
            if status == "FAILED":
                client.set_tag(run.info.run_id, "lost", "true")
            client.set_tag(run.info.run_id, "error", why)
            client.set_terminated(run.info.run_id, status=status)


def _drop_duplicates(client: MlflowClient, experiment_id: str, task_id: str, kept: str | None) -> None:
    """End FAILED every FINISHED attempt of a task but ``kept`` (see the module docstring)."""
    finished = [r for r in attempts_of(client, experiment_id, task_id) if r.info.status == "FINISHED"]
    if kept is None and finished:
        kept = finished[-1].info.run_id  # the oldest: the first to complete
    for run in finished:
        if run.info.run_id != kept:
            client.set_tag(run.info.run_id, "duplicate", "true")
            client.set_tag(run.info.run_id, "error", f"another attempt of this key finished first ({kept})")
            client.set_terminated(run.info.run_id, status="FAILED")


def _future_error(future: Any) -> str:
    """The traceback of a failed future (or why it has none: cancelled, lost)."""
    import traceback

    try:
        err = future.exception()
        tb = future.traceback()
    except Exception as why:  # a cancelled future raises instead of returning its error
        return f"{type(why).__name__}: {why} (future {future.key} is {future.status})\n"
    if err is None:
        return f"future {future.key} ended {future.status} without an error\n"
    return "".join(traceback.format_exception(type(err), err, tb))


def run_grid_on_cluster(
    grid: Grid,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    tracking_uri: str | None = None,
    force: bool = False,
    dry_run: bool = False,
    output_root: str | os.PathLike | None = None,
    progress: bool = True,
    kernel_name: str = KERNEL_NAME,
    cell_timeout_s: float | None = None,
    log_output: bool = False,
    retries: int = DEFAULT_RETRIES,
    threads_per_task: int | None = None,
    run_resource: str | None = None,
    server_host: str = LOOPBACK,
    server_log: str | os.PathLike | None = None,
    timeout_s: float | None = None,
    stop_after: int = DEFAULT_STOP_AFTER,
) -> GridReport:
    """Run the grid's keys as Dask tasks; the report matches the sequential driver's.

    Parameters
    ----------
    grid : Grid
    scheduler : str, optional
        ``tcp://HOST:8786`` of a running scheduler.
    workers : int, optional
        Start a LocalCluster with this many single-threaded worker processes
        (exactly one of ``scheduler`` and ``workers``).
    tracking_uri : str, optional
        As for :func:`robustemg.orchestration.local.run_grid`; a SQLite store gets a tracking server for the
        duration of the grid (see the module docstring).
    force, dry_run, output_root, progress, kernel_name, cell_timeout_s, log_output
        As for ``run_grid``. ``output_root`` must be writable on every worker
        (default: each worker's ``<repo>/outputs``).
    retries : int
        Resubmissions of a task that raised.
    threads_per_task : int, optional
        Fixed threads per run (default: from each worker).
    run_resource : str, optional
        Dask resource each run holds one unit of (``--resources run=1`` workers).
    server_host : str
        Interface of the server started for a SQLite store; loopback serves
        only workers on this machine.
    server_log : path, optional
        That server's log file (default: a temporary file).
    timeout_s : float, optional
        Stop waiting after this long: unfinished runs end KILLED and the
        report is ``interrupted``.
    stop_after : int
        Stop when the first ``stop_after`` runs to complete all failed with
        the same error (0: never), as the sequential driver does: the runs
        not yet finished are cancelled and end KILLED, ``report.stopped``
        says why.

    Returns
    -------
    GridReport
        Outcomes in grid order; the parent run is tagged ``executor=dask``,
        ``scheduler`` and ``tracking_server``.
    """
    if (scheduler is None) == (workers is None):
        raise ValueError(
            f"scheduler = {scheduler!r}, workers = {workers!r}: expected exactly one "
            "(a tcp://HOST:8786 address or a number of local workers)"
        )
    if workers is not None and int(workers) < 1:
        raise ValueError(f"workers = {workers}: expected at least 1")
    if retries < 0:
        raise ValueError(f"retries = {retries}: expected 0 or more")
    if threads_per_task is not None and threads_per_task < 1:
        raise ValueError(f"threads_per_task = {threads_per_task}: expected at least 1")
    if stop_after < 0:
        raise ValueError(f"stop_after = {stop_after}: expected 0 (never stop) or more")
    # The resume rule and the stale sweep, before anything is submitted.
    report = open_grid(grid, tracking_uri, force=force, dry_run=dry_run)
    uri = report.tracking_uri
    if dry_run:
        return report
    if scheduler is not None and not _is_loopback_address(scheduler) and sqlite_db_path(uri) is not None \
            and server_host in _LOOPBACK_NAMES:
        warnings.warn(
            f"scheduler {scheduler} may have workers on other machines, but the tracking server for "
            f"{uri} listens on {server_host} only; give --tracking-uri http://HOST:PORT of a shared "
            "server (python -m robustemg server --host 0.0.0.0) for remote workers",
            stacklevel=2,
        )
    experiment_id = start_grid(report, kernel_name)  # once here: local workers would race to register the kernel
    claims = KeyClaims(uri, experiment_id)
    try:
        to_run = _claim_keys(report, claims, since_ms=int(time.time() * 1000) if force else None)
        if not to_run:
            return all_skipped(report)
        _run_on_cluster(report, grid, to_run, scheduler=scheduler, workers=workers, force=force,
                        server_host=server_host, server_log=server_log, submission=dict(
                            output_root=output_root, progress=progress, kernel_name=kernel_name,
                            cell_timeout_s=cell_timeout_s, log_output=log_output, retries=retries,
                            threads_per_task=threads_per_task, run_resource=run_resource,
                            timeout_s=timeout_s, stop_after=stop_after))
    finally:
        claims.close()
        if report.store_error:  # read on the store itself: the server is stopped by now
            check_store_statuses(report)
    return report


def _claim_keys(report: GridReport, claims: KeyClaims, *, since_ms: int | None) -> list[PlannedRun]:
    """Claim every key to run, waiting for those another driver holds; returns the keys still to run.

    A key the other driver finished meanwhile becomes a skip in ``report.plan``.
    """
    assert report.experiment_id is not None  # run_grid_on_cluster called start_grid first
    to_run = []
    client = None
    for i, planned in enumerate(report.plan):
        if planned.action != "run":
            continue
        if not claims.claim(planned.key, planned.param_hash):
            print(f"{planned.key.name}: claimed by {claims.holder(planned.key, planned.param_hash)}; waiting",
                  file=sys.stderr, flush=True)
            claims.claim(planned.key, planned.param_hash, wait=True)
        with store_operation(report.tracking_uri, f"read the runs of {planned.key.name}"):
            client = client or make_client(report.tracking_uri)
            done = finished_run(client, report.experiment_id, planned, since_ms=since_ms)
        if done is None:
            to_run.append(planned)
        else:
            report.plan[i] = PlannedRun(planned.key, planned.param_hash, "skip",
                                        "finished meanwhile by another driver", done.info.run_id)
    return to_run


def _run_on_cluster(report: GridReport, grid: Grid, to_run: list[PlannedRun], *, scheduler: str | None,
                    workers: int | None, force: bool, server_host: str, server_log: str | os.PathLike | None,
                    submission: dict[str, Any]) -> None:
    """Start the server and the cluster, create the parent, run the tasks, stop everything."""
    assert report.experiment_id is not None  # run_grid_on_cluster called start_grid first
    uri = report.tracking_uri

    # The server and the cluster start in parallel (each takes seconds); the
    # cluster is closed before the server stops, so no task outlives its server.
    pool = ThreadPoolExecutor(max_workers=1)
    starting = pool.submit(tracking_for_tasks, uri, server_host=server_host, server_log=server_log)
    server = None
    try:
        local_server = _LOCAL_SERVER_RETRIES if sqlite_db_path(uri) is not None else {}
        with _environment({**_QUIET_MLFLOW, **local_server}), \
                open_cluster(scheduler, workers) as (dask_client, cluster):
            task_uri, server = starting.result()
            with store_operation(task_uri, "create the parent run", store=uri):
                client = make_client(task_uri)
                report.parent_run_id = create_parent_run(
                    client, report.experiment_id, grid, force=force, n_to_run=len(to_run)
                )
                for name, value in {
                    "executor": "dask",
                    "scheduler": str(dask_client.scheduler.address),
                    "n_workers": str(len(dask_client.scheduler_info().get("workers", {}))),
                    "tracking_server": mask_credentials(task_uri),  # tags are read by every UI user
                }.items():
                    client.set_tag(report.parent_run_id, name, value)
            try:
                _run_tasks(report, _Submission(
                    grid=grid, to_run=to_run, client=client, dask_client=dask_client, cluster=cluster,
                    task_uri=task_uri, store_uri=uri, **submission,
                ))
            except BaseException:
                report.interrupted = True  # the parent ends KILLED, not FINISHED
                raise
            finally:
                problem = close_parent(client, report, best_effort=True)
                report.store_error = report.store_error or problem
    finally:
        if server is None:  # the cluster failed first: the server may still come up
            try:
                server = starting.result()[1]
            except Exception:
                server = None
        if server is not None:
            server.stop()
        pool.shutdown(wait=False)


def _worker_store_error(error: str, job: _Submission) -> StoreError:
    """The worker's store failure (``StoreError: what<TAB>cause``) as the driver's one line."""
    what, tab, cause = error[len(STORE_ERROR_PREFIX):].partition("\t")
    if not tab:  # worded on the worker already
        return StoreError(what)
    return store_error(job.task_uri, what, cause, store=job.store_uri)


@dataclass(frozen=True)
class _Submission:
    """What :func:`_run_tasks` needs besides the report: the keys, the clients, the run settings."""

    grid: Grid
    to_run: list[PlannedRun]
    client: MlflowClient
    dask_client: Client
    cluster: LocalCluster | None
    task_uri: str
    store_uri: str  # the store the user named (task_uri may be this driver's server in front of it)
    output_root: str | os.PathLike | None
    progress: bool
    kernel_name: str
    cell_timeout_s: float | None
    log_output: bool
    retries: int
    threads_per_task: int | None
    run_resource: str | None
    timeout_s: float | None
    stop_after: int


def _run_tasks(report: GridReport, job: _Submission) -> None:
    """Create the SCHEDULED children, submit, collect outcomes, reconcile (fills ``report``).

    A store that fails under the driver (full, read-only) sets ``report.store_error`` and
    ends the runs not yet done as far as the store lets (the next grid's sweep ends the rest).
    """
    from tqdm.auto import tqdm

    outcomes: dict[Any, RunOutcome] = {
        p.key: RunOutcome(p.key, "SKIPPED", p.previous_run_id) for p in report.plan if p.action == "skip"
    }
    bar = tqdm(
        total=len(report.plan), desc=job.grid.name, unit="run", disable=not job.progress, file=sys.stderr
    )
    bar.update(len(outcomes))
    tasks: dict[Any, DistributedTask] = {}
    futures: dict[Any, Any] = {}
    streak = FailureStreak(job.stop_after)
    root = str(Path(job.output_root).resolve()) if job.output_root is not None else None
    try:
        _submit_and_collect(report, job, tasks, futures, outcomes, streak, root, bar)
    except StoreError as err:
        # The store failed under the driver (full, read-only): stop in one line, keep the table.
        report.store_error = str(err)
        try:
            _end_unfinished(report, job, tasks, futures, outcomes, f"stopped: {err}"[:500])
        except Exception:  # the store fails for these too: the next grid's sweep ends them
            for key, task in tasks.items():
                outcomes.setdefault(key, RunOutcome(key, "KILLED", task.task_id, error=str(err)))
    finally:
        bar.close()
    report.outcomes = [outcomes[p.key] for p in report.plan if p.key in outcomes]


def _submit_and_collect(report: GridReport, job: _Submission, tasks: dict, futures: dict, outcomes: dict,
                        streak: FailureStreak, root: str | None, bar: Any) -> None:
    """Create the SCHEDULED children, submit the tasks, collect their outcomes (store calls wrapped)."""
    from distributed import TimeoutError as DaskTimeoutError
    from distributed import as_completed

    # run_grid_on_cluster called start_grid, and _run_on_cluster created the parent, before this.
    assert report.experiment_id is not None and report.parent_run_id is not None

    try:
        for planned in job.to_run:
            with store_operation(job.task_uri, f"create the child run of {planned.key.name}", store=job.store_uri):
                first = create_child_run(
                    job.client, report.experiment_id, job.grid, planned.key,
                    parent_run_id=report.parent_run_id, param_hash=planned.param_hash,
                )
                job.client.set_tag(first, TASK_TAG, first)
                job.client.update_run(first, status="SCHEDULED")
            tasks[planned.key] = DistributedTask(
                run=make_run_task(
                    job.grid, planned.key, first, job.task_uri, output_root=job.output_root,
                    kernel_name=job.kernel_name, cell_timeout_s=job.cell_timeout_s, log_output=job.log_output,
                    previous_run_id=planned.previous_run_id,
                ),
                experiment_id=report.experiment_id,
                grid_name=job.grid.name,
                output_root=root,
                driver_root=str(repo_root()),
                threads=job.threads_per_task,
                run_resource=job.run_resource,
            )
        for key, task in tasks.items():
            futures[key] = job.dask_client.submit(
                run_task, task, pure=False, retries=job.retries,
                key=f"robustemg-{safe_name(key.name)}-{task.task_id[:8]}",
                resources=None if job.run_resource is None else {job.run_resource: 1},
            )
        key_of = {future.key: key for key, future in futures.items()}
        for future in as_completed(list(futures.values()), timeout=job.timeout_s):
            key = key_of[future.key]
            task = tasks[key]
            with store_operation(job.task_uri, f"record the outcome of {key.name}", store=job.store_uri):
                if future.status == "finished":
                    outcome = future.result()
                    if outcome.status == "FAILED" and (outcome.error or "").startswith(STORE_ERROR_PREFIX):
                        raise _worker_store_error(outcome.error, job)  # its run is ended below
                else:  # KilledWorker after allowed-failures, or an exception after the retries
                    error = _future_error(future)
                    _end_open_attempts(job.client, report.experiment_id, task.task_id, "FAILED",
                                       error.strip().splitlines()[-1][:500])
                    done = [r for r in attempts_of(job.client, report.experiment_id, task.task_id)
                            if r.info.status == "FINISHED"]
                    if done:  # an attempt finished, then its worker died before reporting
                        outcome = RunOutcome(key, "FINISHED", done[-1].info.run_id, error=None)
                    else:
                        outcome = RunOutcome(key, "FAILED", task.task_id, error=error)
                outcomes[key] = outcome
                _drop_duplicates(job.client, report.experiment_id, task.task_id,
                                 outcome.run_id if outcome.status == "FINISHED" else None)
            bar.update(1)
            if job.progress:
                bar.write(f"{key.name}: {outcome.status} ({outcome.minutes:.2f} min)")
            if streak.add(outcome.status, outcome.error):
                report.stopped = streak.message()
                _end_unfinished(report, job, tasks, futures, outcomes, report.stopped)
                break
    except (KeyboardInterrupt, DaskTimeoutError, TimeoutError) as stop:
        report.interrupted = True
        report.signal = stop.signum if isinstance(stop, Terminated) else None
        why = (f"interrupted ({stop!r})" if isinstance(stop, KeyboardInterrupt)
               else f"grid timeout after {job.timeout_s} s")
        _end_unfinished(report, job, tasks, futures, outcomes, why)



def _end_unfinished(report: GridReport, job: _Submission, tasks: dict, futures: dict,
                    outcomes: dict, why: str) -> None:
    """Cancel the tasks without an outcome and end their runs KILLED with ``why`` (fills ``outcomes``)."""
    assert report.experiment_id is not None  # run_grid_on_cluster called start_grid first
    if job.cluster is not None:
        # Its workers and their kernels exit, quietly, and leave no kernel folders.
        close_local_cluster(job.dask_client, job.cluster, cancel=[f for k, f in futures.items() if k not in outcomes])
    else:
        job.dask_client.cancel([f for k, f in futures.items() if k not in outcomes], force=True)
    for key, task in tasks.items():
        if key in outcomes:
            continue
        # A store that fails here (full, read-only) is a StoreError like any other: one line.
        with store_operation(job.task_uri, f"end the run of {key.name}", store=job.store_uri):
            # On a cluster this driver does not own, a run already started may
            # still finish and end itself; SCHEDULED ones never start.
            if job.cluster is not None:
                _end_open_attempts(job.client, report.experiment_id, task.task_id, "KILLED", why)
            else:
                for run in attempts_of(job.client, report.experiment_id, task.task_id):
                    if run.info.status == "SCHEDULED":
                        job.client.set_tag(run.info.run_id, "error", why)
                        job.client.set_terminated(run.info.run_id, status="KILLED")
        outcomes[key] = RunOutcome(key, "KILLED", task.task_id, error=why)
