"""An executed notebook as HTML, which the MLflow artifact viewer renders (it shows .ipynb as JSON)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mlflow import MlflowClient

__all__ = ["HIDDEN_INPUT_TAGS", "notebook_to_html", "log_notebook_html"]

# nbconvert's classic page with its <head> scripts dropped: jQuery, require.js, mermaid and MathJax
# load from CDNs (offline the page waits for each to time out) and these notebooks use none of them
# (no widgets, no mermaid diagrams, no math); the CSS stays inlined.
_TEMPLATE = "robustemg_no_cdn.html.j2"
_NO_CDN = """{%- extends 'index.html.j2' -%}
{%- block html_head_js -%}{%- endblock html_head_js -%}
{%- block html_head_js_mathjax -%}{%- endblock html_head_js_mathjax -%}
"""


#: Cell tags whose code the HTML page leaves out (their outputs stay): papermill's parameter
#: cells and the notebooks' own ``plumbing`` cells.
HIDDEN_INPUT_TAGS = ("parameters", "injected-parameters", "plumbing")


def notebook_to_html(notebook: str | Path, html_path: str | Path) -> Path:
    """Convert an executed notebook to a self-contained HTML page with nbconvert (no CDN scripts).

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
    from jinja2 import DictLoader
    from nbconvert import HTMLExporter
    from nbconvert.preprocessors import TagRemovePreprocessor

    nb = nbformat.read(Path(notebook), as_version=4)
    exporter = HTMLExporter(template_name="classic", extra_loaders=[DictLoader({_TEMPLATE: _NO_CDN})],
                            template_file=_TEMPLATE)
    # The page leads with the tables and plots: the plumbing cells (parameters, opening and
    # closing the run) show their output but not their code, which the .ipynb beside it keeps.
    exporter.register_preprocessor(TagRemovePreprocessor(remove_input_tags=set(HIDDEN_INPUT_TAGS)), enabled=True)
    body, _ = exporter.from_notebook_node(nb)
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
