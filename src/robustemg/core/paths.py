"""Where the project's files live: the repository root that relative paths start from.

Grid files name notebooks and data folders relative to the repository; the
default MLflow store (``mlruns/``) and the scratch folder (``outputs/``) live
in it. This is the one definition of that root.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["repo_root"]


def repo_root() -> Path:
    """The repository root: ``src/robustemg/../..`` when it is a checkout, else the cwd.

    An editable install (or ``PYTHONPATH=src``) runs from the checkout, so the
    store lands next to the code whatever directory a command runs in
    (papermill runs notebooks from ``notebooks/``). A non-editable install
    lives in ``site-packages``, which has no ``pyproject.toml`` beside a ``src/robustemg``:
    there the project is wherever the command runs, the cwd.

    Returns
    -------
    Path
        Absolute.
    """
    candidate = Path(__file__).resolve().parents[3]  # src/robustemg/core/paths.py
    if (candidate / "pyproject.toml").is_file() and (candidate / "src" / "robustemg").is_dir():
        return candidate
    return Path.cwd().resolve()
