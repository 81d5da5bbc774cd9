"""The sequential driver: every key of a grid, one after another, in this process's kernels.

:func:`run_grid` plans the grid against the MLflow store (a key whose latest
run with the current parameters FINISHED is skipped), creates the experiment
and a parent run, and then, per key, a RUNNING child run that
:func:`robustemg.orchestration.runs.execute_run` fills: it executes the
notebook with papermill, logs the executed notebook and ends the child
FINISHED, FAILED or KILLED. A failing run never stops the grid. The cluster
driver (:mod:`robustemg.orchestration.cluster`) runs the same keys as Dask
tasks.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..config import Grid
from ..tracking import make_client
from .failstop import DEFAULT_STOP_AFTER, FailureStreak
from .kernel import KERNEL_NAME
from .runs import (
    GridReport,
    RunOutcome,
    all_skipped,
    close_parent,
    create_child_run,
    create_parent_run,
    execute_run,
    make_run_task,
    open_grid,
    output_root_path,
    start_grid,
)

__all__ = ["run_grid"]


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
    stop_after: int = DEFAULT_STOP_AFTER,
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
        Passed to :func:`robustemg.orchestration.notebook.execute_notebook`.
    stop_after : int
        Stop when the first this many runs all fail with the same error
        (:class:`~robustemg.orchestration.failstop.FailureStreak`); 0 never stops.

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
    from tqdm.auto import tqdm

    report = open_grid(grid, tracking_uri, force=force)
    plan, uri = report.plan, report.tracking_uri
    if dry_run:
        return report

    start_grid(report, kernel_name)
    client = make_client(uri)
    n_to_run = sum(p.action == "run" for p in plan)
    if n_to_run == 0:
        return all_skipped(report)
    streak = FailureStreak(stop_after)
    report.parent_run_id = create_parent_run(client, report.experiment_id, grid, force=force, n_to_run=n_to_run)
    root = output_root_path(output_root)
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
                previous_run_id=planned.previous_run_id,
            )
            outcome = execute_run(task)
            child_id = None
            report.outcomes.append(outcome)
            if progress:
                bar.write(f"{outcome.key.name}: {outcome.status} ({outcome.minutes:.2f} min)")
            if streak.add(outcome.status, outcome.error):
                report.stopped = streak.message()
                break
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
        close_parent(client, report)
    return report
