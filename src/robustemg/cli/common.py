"""What the subcommands share: exit statuses, registration, argument parsers, store lines."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


_REGISTRARS: list[Callable[[Any], None]] = []


class UsageError(ValueError):
    """A command-line value that cannot be parsed; the message names the option."""


def subcommand(register: Callable[[Any], None]) -> Callable[[Any], None]:
    """Register ``register(subparsers)``, which adds one subcommand's parser."""
    _REGISTRARS.append(register)
    return register


def parse_assignments(items: Sequence[str] | None, *, option: str) -> dict[str, str]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": "1", "c": "x"}`` (later items win).

    Raises
    ------
    UsageError
        For an item without ``=`` or with an empty key, naming ``option``.
    """
    out: dict[str, str] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"{option} {item!r}: expected KEY=VALUE")
        out[key.strip()] = value.strip()
    return out


def parse_only(items: Sequence[str] | None) -> dict[str, list[str]] | None:
    """``--only`` items to load_grid's ``only``: ``["subject=1,2", "model=cnn3d"]``.

    Values are split at commas; repeating a key adds values.
    """
    if not items:
        return None
    only: dict[str, list[str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        values = [v.strip() for v in value.split(",") if v.strip()]
        if not sep or not key.strip() or not values:
            raise UsageError(f"--only {item!r}: expected KEY=VALUE[,VALUE...], e.g. subject=1,2")
        only.setdefault(key.strip(), []).extend(values)
    return only


def _error(command: str, message: str) -> None:
    print(f"robustemg {command}: error: {message}", file=sys.stderr)


def _load_grid(path: str, only: dict[str, list[str]] | None = None):
    from ..experiment.config import load_grid

    return load_grid(path, only=only)


def _store_lines(tracking_uri: str) -> list[str]:
    from ..experiment.tracking import artifact_root, mask_credentials, ui_command

    lines = [f"  MLflow store: {mask_credentials(tracking_uri)}"]
    root = artifact_root(tracking_uri)
    if root is not None:
        lines.append(f"  artifacts:    {root}")
    lines.append(f"  look:         {ui_command(tracking_uri)}; make lab (JupyterLab on the repository: "
                 "notebooks/ and the executed runs in outputs/)")
    return lines


def _runs_table_lines(report: Any, rates: Any = None, summary: bool = False) -> list[str]:
    """Where to see the grid in the MLflow UI: the runs-table link, opened on the accuracy view.

    The experiment's saved view ``accuracy`` is (re)written with the grid's ``rates``
    first, so the link opens with the grid's ``acc_*`` columns shown.
    """
    from ..experiment.tracking import (
        SUMMARY_VIEW,
        get_or_create_experiment,
        make_client,
        runs_table_url,
        set_accuracy_view,
    )

    experiment_id = report.experiment_id or get_or_create_experiment(report.grid_name, report.tracking_uri)
    if rates is not None:
        set_accuracy_view(make_client(report.tracking_uri), experiment_id, rates)
    lines = [f"  runs table:   {runs_table_url(report.tracking_uri, experiment_id)}",
             "                (the training runs with acc_0..acc_75; Views menu: 'accuracy by run'"
             + (", 'summary: headline accuracy'" if summary else "") + ")"]
    if summary:
        lines.insert(1, f"  summary view: {runs_table_url(report.tracking_uri, experiment_id, view=SUMMARY_VIEW)}")
    return lines


def _headline_lines(grid: Any, tracking_uri: str, per_mask: Any = None) -> list[str]:
    """The accuracy table (models x augmentations x rates, markers beside) of the grid's finished runs.

    Never fails the command: a table that cannot be made is one line saying why.
    """
    from ..report.headline import format_headline

    try:
        missing = []
        if per_mask is None:
            from ..orchestration.summary import load_grid_results

            results = load_grid_results(grid, tracking_uri=tracking_uri)
            per_mask, missing = results.per_mask, results.missing
        if per_mask.empty:
            return ["", f"grid '{grid.name}': no finished run yet, so no accuracy table"]
        lines = [""] + ([f"grid '{grid.name}': {grid.description}"] if grid.description else [])
        lines.append(format_headline(per_mask, unit=grid.stats.unit))
        if missing:
            lines.append(f"({len(missing)} of {len(grid.runs)} runs have no finished result: "
                         + ", ".join(k.name for k in missing[:6]) + (", ..." if len(missing) > 6 else "") + ")")
        return lines
    except Exception as err:  # the runs ran; a table that cannot be drawn is not a failed grid
        return ["", f"(no accuracy table: {type(err).__name__}: {err})"]
