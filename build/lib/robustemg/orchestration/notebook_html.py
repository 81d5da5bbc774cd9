"""An executed notebook as HTML, which the MLflow artifact viewer renders (it shows .ipynb as JSON)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mlflow import MlflowClient

__all__ = ["notebook_to_html", "log_notebook_html"]


def notebook_to_html(notebook: str | Path, html_path: str | Path) -> Path:
    """Convert an executed notebook to a self-contained HTML page with nbconvert.

    Parameters
    ----------
    notebook : path
        The ``.ipynb`` file.
    html_path : path
        Where the page is written.

    Returns
    -------
    Path
        ``html_path``.
    """
    import nbformat
    from nbconvert import HTMLExporter

    nb = nbformat.read(Path(notebook), as_version=4)
    body, _ = HTMLExporter(template_name="classic").from_notebook_node(nb)
    html_path = Path(html_path)
    html_path.write_text(body, encoding="utf-8")
    return html_path


def log_notebook_html(
    client: MlflowClient, run_id: str, notebook: str | Path, artifact_path: str = "notebook"
) -> bool:
    """Log ``notebook`` as ``<artifact_path>/<stem>.html`` on run ``run_id``.

    The ``.ipynb`` is the run's record; the page is a view of it, so a
    conversion failure warns instead of failing the run.

    Returns
    -------
    bool
        Whether the page was logged.
    """
    import warnings

    with tempfile.TemporaryDirectory(prefix="robustemg-html-") as tmp:
        try:
            page = notebook_to_html(notebook, Path(tmp) / f"{Path(notebook).stem}.html")
        except Exception as err:  # nbconvert raises template, encoding and parse errors alike
            warnings.warn(f"{notebook}: no HTML view of the notebook ({err})", stacklevel=2)
            return False
        client.log_artifact(run_id, str(page), artifact_path=artifact_path)
    return True
