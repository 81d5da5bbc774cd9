"""Notebooks as papermill runs them: read the ``parameters`` cell, execute, report errors.

:func:`execute_notebook` retries a kernel that fails to start (a port race
between concurrent kernels, a slow start) but never an error inside a cell;
:func:`error_text`, :func:`error_summary` and :func:`mark_notebook_failed`
turn a failure into the report a run keeps.
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import tempfile
import threading
import time
import traceback
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .kernel import KERNEL_NAME, kernel_extra_arguments

__all__ = [
    "KERNEL_DIR_PREFIX",
    "NotebookError",
    "notebook_parameters",
    "check_notebook",
    "execute_notebook",
    "kernel_tracking_uri",
    "error_text",
    "error_summary",
    "mark_notebook_failed",
]

# Failures that mean the kernel never started (a port race between concurrent
# kernels, a slow start): worth a fresh kernel, unlike an error in a cell.
_KERNEL_START_ERRORS = (
    "Address already in use",
    "Kernel didn't respond",
    "Kernel died before replying to kernel_info",
)
#: Prefix of the temporary folder that holds a kernel's connection file: ``<prefix><driver pid>-``.
KERNEL_DIR_PREFIX = "robustemg-kernel-"
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_ERROR_TAG_CHARS = 500


class NotebookError(ValueError):
    """A notebook is missing, unreadable or lacks its ``parameters`` cell or names."""



def notebook_parameters(path: str | Path) -> list[str]:
    """Names assigned in the notebook's ``parameters``-tagged cell, in order.

    Raises
    ------
    NotebookError
        If the file is missing or not a notebook, no cell is tagged
        ``parameters``, or that cell is not valid Python.
    """
    import json

    path = Path(path)
    if not path.is_file():
        raise NotebookError(f"notebook = {str(path)!r}: no such file")
    # Plain JSON, not nbformat: importing nbformat (jsonschema and its format grammars) takes
    # 10 s on a loaded 2-core machine, most of what a finished grid's "nothing to do" cost.
    try:
        nb = json.loads(path.read_text(encoding="utf-8"))
        if nb.get("nbformat") != 4 or not isinstance(nb.get("cells"), list):
            raise ValueError(f"expected nbformat 4 with a list of cells, found nbformat {nb.get('nbformat')!r}")
    except (OSError, ValueError, AttributeError) as err:
        raise NotebookError(f"notebook = {str(path)!r}: not a readable .ipynb ({err})") from err
    cells = [c for c in nb["cells"] if isinstance(c, dict) and "parameters" in c.get("metadata", {}).get("tags", [])]
    if not cells:
        raise NotebookError(
            f"notebook = {str(path)!r}: no cell is tagged 'parameters'; papermill injects the run's "
            "parameters after that cell (in JupyterLab: select the cell, open the property "
            "inspector, add the tag 'parameters')"
        )
    source = cells[0].get("source", "")
    try:
        tree = ast.parse(source if isinstance(source, str) else "".join(source))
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
    first cell; an error inside a cell is never retried. The kernel's
    connection file (it holds the kernel's signing key) lives in a private
    temporary folder named after this process, removed when the notebook
    ends however it ends; one a killed process left is removed by
    :func:`robustemg.orchestration.stale.remove_stale_kernel_dirs`.

    Parameters
    ----------
    input_path, output_path : path
        The notebook and where the executed copy goes (written cell by cell).
    parameters : mapping
        Injected after the ``parameters`` cell; a ``tracking_uri`` holding a password is
        injected as None and reaches the kernel as ``$MLFLOW_TRACKING_URI`` instead.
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
    from traitlets.config import Config

    if max_tries < 1:
        raise ValueError(f"max_tries = {max_tries}: expected at least 1")
    output_path = Path(output_path)
    extra_arguments = kernel_extra_arguments(kernel_name)
    _absolute_pythonpath()
    parameters, secret_uri = _credential_free(parameters)
    folder = tempfile.mkdtemp(prefix=f"{KERNEL_DIR_PREFIX}{os.getpid()}-")
    config = Config({"KernelManager": {"connection_file": os.path.join(folder, "kernel.json")}})
    try:
        with _kill_kernels_on_signal(folder), kernel_tracking_uri(secret_uri):
            return _execute(pm, input_path, output_path, parameters, cwd, kernel_name, cell_timeout_s,
                            start_timeout_s, max_tries, log_output, extra_arguments, config)
    finally:
        # A kernel start cut short by an interrupt leaves a kernel running that writes its
        # connection file when it comes up: stop it before removing the folder.
        _stop_kernels_using(folder)
        shutil.rmtree(folder, ignore_errors=True)


def _kernels_using(folder: str) -> list:
    """This process's child processes whose command line names ``folder`` (the kernel of this notebook)."""
    import psutil

    found = []
    for child in psutil.Process().children(recursive=True):
        try:
            if any(folder in part for part in child.cmdline()):
                found.append(child)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return found


def _keep_record(record: Any) -> bool:
    """False for asyncio's "Task exception was never retrieved" about a DeadKernelError (a logging filter)."""
    exc = record.exc_info[1] if record.exc_info else None
    return not (type(exc).__name__ == "DeadKernelError" and "never retrieved" in record.getMessage())


def _quiet_dead_kernel_task() -> None:
    """Drop asyncio's report of nbclient's cell task that a killed kernel failed (5 lines at exit).

    The kernel was killed on purpose (:func:`_kill_kernels_on_signal`); the run says KILLED.
    """
    import logging

    log = logging.getLogger("asyncio")
    if _keep_record not in log.filters:
        log.addFilter(_keep_record)


@contextmanager
def _kill_kernels_on_signal(folder: str) -> Iterator[None]:
    """On Ctrl-C, SIGTERM or SIGHUP kill this notebook's kernel first, then do what the signal did.

    Otherwise nbclient shuts the kernel down gracefully mid-cell, and the kernel logs
    the reply it can no longer send as a 14-line ``ZMQError: Socket operation on
    non-socket`` traceback on the terminal. The run is being ended KILLED anyway.
    Only in the main thread (signal handlers live there; a Dask worker's thread keeps
    the default behaviour).
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    previous = {s: signal.getsignal(s) for s in signals}

    def handler(signum, frame):
        kernels = _kernels_using(folder)
        if kernels:
            _quiet_dead_kernel_task()
        for kernel in kernels:
            try:
                kernel.kill()
            except Exception:  # gone already
                pass
        before = previous[signum]
        if callable(before):
            return before(signum, frame)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt  # Python's default for SIGINT
        signal.signal(signum, signal.SIG_DFL)  # the others' default ends the process: let it
        os.kill(os.getpid(), signum)
        return None

    for s in signals:
        if previous[s] is not None and previous[s] != signal.SIG_IGN:
            signal.signal(s, handler)
    try:
        yield
    finally:
        for s in signals:
            if previous[s] is not None and previous[s] != signal.SIG_IGN:
                signal.signal(s, previous[s])
def _credential_free(parameters: Mapping[str, Any]) -> tuple[dict[str, Any], str | None]:
    """``parameters`` with a ``tracking_uri`` that holds a password replaced by None, and that URI.

    Papermill writes the parameters into the executed notebook (kept in outputs/, logged as an
    artifact and as HTML): a database password there is readable by anyone who can read the
    run. The notebooks' ``tracking_uri = None`` means ``$MLFLOW_TRACKING_URI``, which the
    kernel gets instead (:func:`kernel_tracking_uri`).
    """
    from ..experiment.tracking import has_credentials

    parameters = dict(parameters)
    uri = parameters.get("tracking_uri")
    if isinstance(uri, str) and has_credentials(uri):
        parameters["tracking_uri"] = None
        return parameters, uri
    return parameters, None


# Kernels inherit this process's environment when they start: MLFLOW_TRACKING_URI is set while
# any notebook that needs it runs (a worker with several threads runs several at once).
_KERNEL_URI = threading.Condition()
_KERNEL_URI_STATE: dict[str, Any] = {"uri": None, "users": 0, "previous": None}


@contextmanager
def kernel_tracking_uri(uri: str | None) -> Iterator[None]:
    """``MLFLOW_TRACKING_URI=uri`` in this process's environment inside the block (None: unchanged).

    The environment of a process is readable by its owner only (``/proc/PID/environ``), unlike
    its argv or a notebook's parameters cell. Notebooks of one URI share the setting; one with
    another URI waits until they are done, so no kernel starts with another store's URI.
    The previous value comes back when the last one ends.
    """
    if uri is None:
        yield
        return
    state = _KERNEL_URI_STATE
    with _KERNEL_URI:
        _KERNEL_URI.wait_for(lambda: state["users"] == 0 or state["uri"] == uri)
        if state["users"] == 0:
            state["uri"], state["previous"] = uri, os.environ.get("MLFLOW_TRACKING_URI")
            os.environ["MLFLOW_TRACKING_URI"] = uri
        state["users"] += 1
    try:
        yield
    finally:
        with _KERNEL_URI:
            state["users"] -= 1
            if state["users"] == 0:
                if state["previous"] is None:
                    os.environ.pop("MLFLOW_TRACKING_URI", None)
                else:
                    os.environ["MLFLOW_TRACKING_URI"] = state["previous"]
                state["uri"] = state["previous"] = None
                _KERNEL_URI.notify_all()


def _stop_kernels_using(folder: str, timeout_s: float = 10.0) -> None:
    """Terminate (then kill) this process's child processes whose command line names ``folder``."""
    import psutil

    kernels = []
    for child in psutil.Process().children(recursive=True):
        try:
            if any(folder in part for part in child.cmdline()):
                kernels.append(child)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    for kernel in kernels:
        try:
            kernel.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(kernels, timeout=timeout_s)
    for kernel in alive:
        try:
            kernel.kill()
        except psutil.NoSuchProcess:
            pass


def _absolute_pythonpath() -> None:
    """Make this process's ``PYTHONPATH`` entries absolute, for the kernels it starts.

    A kernel runs in the notebook's folder: a relative entry (``PYTHONPATH=src``)
    would point at another folder there, and the kernel would import another
    copy of the package than the driver.
    """
    value = os.environ.get("PYTHONPATH")
    if value:
        os.environ["PYTHONPATH"] = os.pathsep.join(
            os.path.abspath(entry) if entry else entry for entry in value.split(os.pathsep)
        )


def _execute(pm, input_path, output_path, parameters, cwd, kernel_name, cell_timeout_s,
             start_timeout_s, max_tries, log_output, extra_arguments, config) -> int:
    """The retry loop of :func:`execute_notebook`; returns the tries used."""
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
                config=config,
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


def error_text(err: BaseException) -> str:
    """A readable error report: papermill's cell traceback, or the Python traceback."""
    from papermill import PapermillExecutionError

    if isinstance(err, PapermillExecutionError):
        return _ANSI.sub("", str(err)).strip() + "\n"
    return "".join(traceback.format_exception(err))


def error_summary(err: BaseException) -> str:
    from papermill import PapermillExecutionError

    if isinstance(err, PapermillExecutionError):
        text = f"{err.ename}: {_ANSI.sub('', str(err.evalue))} (cell {err.exec_count})"
    else:
        text = f"{type(err).__name__}: {err}"
    return text if len(text) <= _ERROR_TAG_CHARS else text[: _ERROR_TAG_CHARS - 3] + "..."


def mark_notebook_failed(path: Path, message: str) -> None:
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

