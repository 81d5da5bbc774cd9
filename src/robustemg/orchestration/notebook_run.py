"""The run notebook's opening and closing, the same under a grid, papermill or JupyterLab.

Under a grid the notebook gets ``run_id`` (the child run the grid created and
will end). Run any other way (``papermill``, its Python API, JupyterLab) it
creates a first-class run itself (:mod:`~robustemg.orchestration.standalone`):
same experiment, name, tags and ``param_hash`` as the grid's child, a scratch
folder under ``<repo>/outputs`` whose checkpoint a later attempt resumes, and
a watcher process (:mod:`~robustemg.orchestration.notebook_watch`) that, once
the kernel exits, attaches the executed notebook (``.ipynb`` and HTML) when
papermill wrote one and ends the run FAILED or KILLED if the notebook did not
reach its last cell.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["NotebookRun", "papermill_output_path", "parse_overrides", "open_notebook_run"]


@dataclass
class NotebookRun:
    """What the notebook's cells use: the resolved config, the run's logger, the scratch folder.

    Attributes
    ----------
    config : dict
    logger : robustemg.experiment.tracking.RunLogger
    output_dir : str
    params_file : Path
    output_notebook : Path or None
        The executed notebook papermill writes (attached by the watcher).
    """

    config: dict[str, Any]
    logger: Any
    output_dir: str | None
    params_file: Path
    output_notebook: Path | None = None

    @property
    def checkpoint_path(self) -> str | None:
        """The trainer's checkpoint in the scratch folder (None without one)."""
        from .resume import CHECKPOINT_NAME

        return None if self.output_dir is None else str(Path(self.output_dir) / CHECKPOINT_NAME)

    def close(self) -> None:
        """End the run FINISHED when the notebook created it (a grid ends its own child)."""
        if self.logger.owns_run:
            self.logger.close()


def _parent_papermill_output(parent: Any) -> Path | None:
    """The output path of a ``papermill IN OUT ...`` command line (the kernel's parent process)."""
    import click
    from papermill.cli import papermill as papermill_command

    argv = parent.cmdline()
    starts = [i for i, arg in enumerate(argv) if Path(arg).name == "papermill" or arg == "papermill"]
    if not starts:
        return None
    try:
        ctx = papermill_command.make_context("papermill", list(argv[starts[-1] + 1:]), resilient_parsing=True)
    except click.ClickException:
        return None
    out = ctx.params.get("output_path")
    if not out or out == "-" or "://" in out:
        return None
    return Path(parent.cwd()) / out


def papermill_output_path(injected: str | None = None) -> Path | None:
    """Where papermill writes this kernel's executed notebook, when it can be known.

    ``injected`` is ``PM_OUTPUT_PATH`` (``papermill --inject-output-path``, or
    given as a parameter through papermill's Python API); otherwise the
    command line of the ``papermill`` process that started this kernel is read.
    """
    if injected:
        return Path(injected).resolve()
    try:
        import psutil

        parent = psutil.Process(os.getpid()).parent()
        return None if parent is None else _parent_papermill_output(parent)
    except Exception:  # no parent to read (permissions, a container): no notebook to attach
        return None


def _in_kernel() -> bool:
    """Whether this code runs inside a Jupyter kernel (papermill's or JupyterLab's)."""
    if "ipykernel" not in sys.modules:
        return False
    from IPython import get_ipython

    shell = get_ipython()
    return shell is not None and getattr(shell, "kernel", None) is not None


def _start_watcher(run_id: str, tracking_uri: str, notebook: Path | None) -> None:
    command = [sys.executable, "-m", "robustemg.orchestration.notebook_watch",
               "--kernel-pid", str(os.getpid()), "--run-id", run_id]
    if notebook is not None:
        command += ["--notebook", str(notebook)]
    # The URI (a database password, maybe) through the environment: argv is readable with ps.
    env = {**os.environ, "MLFLOW_TRACKING_URI": tracking_uri}
    # Its own session: it must outlive this kernel, whose exit it waits for.
    subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True, env=env)


def parse_overrides(value: Any) -> dict:
    """The notebook's ``overrides`` parameter as a mapping.

    ``papermill -p overrides '{"train.epochs": 1}'`` passes a string (``-y``/``-f``
    pass YAML, which arrives as a dict): a string is read as YAML (JSON is YAML) and
    must give a mapping. None and ``""`` mean no overrides.

    Raises
    ------
    ConfigError
        One line naming the parameter, what it got and the expected form.
    """
    import yaml

    from ..experiment.config import ConfigError

    expected = 'expected a mapping of settings, e.g. {"train.epochs": 2} (papermill: -p overrides \'{"train.epochs": 2}\')'
    if value is None:
        return {}
    if isinstance(value, str):
        if not value.strip():
            return {}
        try:
            parsed = yaml.safe_load(value)
        except yaml.YAMLError as err:
            first = str(err).splitlines()[0]
            raise ConfigError(f"overrides = {value!r}: not YAML/JSON ({first}); {expected}") from None
        value = parsed
    if not isinstance(value, dict):
        raise ConfigError(f"overrides = {value!r} ({type(value).__name__}): {expected}")
    bad = [k for k in value if not isinstance(k, str)]
    if bad:
        raise ConfigError(f"overrides: keys {bad} are not setting names; {expected}")
    return value


def open_notebook_run(
    params_file: str,
    *,
    model: str,
    augmentation: str,
    subject: int,
    session: int | None = None,
    overrides: dict | None = None,
    tracking_uri: str | None = None,
    run_id: str | None = None,
    output_dir: str | None = None,
    output_notebook: str | None = None,
    watch: bool | None = None,
) -> NotebookRun:
    """Resolve the notebook's parameters and open (or attach to) its MLflow run.

    Parameters
    ----------
    params_file : str
        Grid file, relative to the working directory, the repository or ``notebooks/``.
    model, augmentation, subject
        The run.
    session : int, optional
        The training session, for a grid with ``grid.session`` (None: its only one, or none).
    overrides : mapping or str, optional
        Settings to change; a YAML/JSON string (papermill ``-p``) is parsed (:func:`parse_overrides`).
    tracking_uri : str, optional
    run_id : str, optional
        The grid's child run; None creates a first-class run here.
    output_dir : str, optional
        Scratch folder (default for a run created here: ``<repo>/outputs/<grid>/<key>-<id[:8]>``).
    output_notebook : str, optional
        ``PM_OUTPUT_PATH`` when papermill injected it.
    watch : bool, optional
        Start the watcher (default: when a run is created here inside a kernel).

    Returns
    -------
    NotebookRun
    """
    from ..experiment.config import load_run_config, run_key
    from ..experiment.tracking import RunLogger, safe_name
    from .runs import output_root_path
    from .standalone import open_standalone_run, resolve_params_file

    path = resolve_params_file(params_file)
    config = load_run_config(path, model=model, augmentation=augmentation, subject=subject, session=session,
                             overrides=parse_overrides(overrides))
    if run_id:
        logger = RunLogger.open(tracking_uri=tracking_uri, run_id=run_id, experiment_name=config["grid"])
        notebook = None
    else:
        notebook = papermill_output_path(output_notebook)
        launcher = "papermill" if notebook is not None or output_notebook else "jupyter"
        logger = open_standalone_run(config, path, tracking_uri=tracking_uri, launcher=launcher)
        if output_dir is None:
            key = run_key(config)
            output_dir = str(output_root_path(None) / safe_name(config["grid"]) / f"{key.name}-{logger.run_id[:8]}")
        if watch if watch is not None else _in_kernel():
            _start_watcher(logger.run_id, logger.tracking_uri, notebook)
    if output_dir is not None:
        Path(output_dir).mkdir(parents=True, exist_ok=True)
    return NotebookRun(config=config, logger=logger, output_dir=output_dir, params_file=path,
                       output_notebook=notebook)
