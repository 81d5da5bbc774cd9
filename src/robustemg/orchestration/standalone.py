"""Runs started outside a grid (papermill, JupyterLab, ``run --track``) as first-class runs.

Whatever starts it, a run of (model, augmentation, subject) logs to the
experiment of its grid file (the file's ``name``), is named like a grid's
child (``cnn3d-aug0.5-s1``) and carries the same tags (``kind=run``,
``param_hash``, ``run_key``, ...), so ``summary`` and the resume rule count it
exactly as a grid run. Only the parent is missing (no grid invocation) and the
tag ``launcher`` says what started it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from ..core.paths import repo_root
from ..experiment.config import ConfigError, config_hash, run_key

__all__ = ["LAUNCHERS", "resolve_params_file", "standalone_run_tags", "open_standalone_run"]

#: Values of the ``launcher`` tag of a run started outside a grid.
LAUNCHERS = ("papermill", "jupyter", "run")


def resolve_params_file(path: str | os.PathLike, *, cwd: str | os.PathLike | None = None) -> Path:
    """Find a grid file named relative to the working directory, the repository or ``notebooks/``.

    A notebook is executed from the repository root (papermill's default
    working directory is wherever it was started), from ``notebooks/``
    (JupyterLab, ``papermill --cwd notebooks``) or elsewhere; a relative name
    is tried against the working directory first, then the repository root,
    then its ``notebooks/`` folder (so ``../params/demo.yaml`` still works).

    Raises
    ------
    ConfigError
        Naming every place looked in.
    """
    p = Path(path).expanduser()
    if p.is_absolute():
        candidates = [p]
    else:
        here = Path(cwd) if cwd is not None else Path.cwd()
        root = repo_root()
        candidates = [here / p, root / p, root / "notebooks" / p]
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
    looked = ", ".join(dict.fromkeys(str(c.resolve()) for c in candidates))
    raise ConfigError(f"params_file = {str(path)!r}: parameter file not found (looked in {looked})")


def standalone_run_tags(cfg: dict[str, Any], grid_file: str | os.PathLike, launcher: str) -> dict[str, str]:
    """The tags of a grid's child run, for a run started by ``launcher`` (no parent)."""
    from ..experiment.tracking import git_tags

    if launcher not in LAUNCHERS:
        raise ValueError(f"launcher = {launcher!r}: expected one of {list(LAUNCHERS)}")
    key = run_key(cfg)
    return {
        "kind": "run",
        "grid": cfg["grid"],
        "grid_file": str(grid_file),
        **key.tags,  # model, augmentation, subject (and session where the run has one)
        "run_key": key.name,
        "param_hash": config_hash(cfg),
        "launcher": launcher,
        **git_tags(),
    }


def open_standalone_run(cfg: dict[str, Any], grid_file: str | os.PathLike, *, tracking_uri: str | None,
                        launcher: str):
    """Create a RUNNING first-class run of ``cfg`` in its grid's experiment; returns its RunLogger.

    The tracking URI resolves as for the grid (explicit, ``$MLFLOW_TRACKING_URI``,
    the grid file's ``tracking_uri``, the project's store).
    """
    from ..experiment.config import load_grid
    from ..experiment.tracking import RunLogger, resolve_tracking_uri

    uri = resolve_tracking_uri(tracking_uri, load_grid(grid_file))
    key = run_key(cfg)
    return RunLogger.open(uri, experiment_name=cfg["grid"], run_name=key.name,
                          tags=standalone_run_tags(cfg, grid_file, launcher))
