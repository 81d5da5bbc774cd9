"""The sequential driver: every key of a grid, one after another, in this process's kernels.

:func:`run_grid` plans the grid against the MLflow store (a key whose latest
run with the current parameters FINISHED is skipped), creates the experiment
and a parent run, and then, per key, a RUNNING child run that
:func:`robustemg.orchestration.runs.execute_run` fills: it executes the
notebook with papermill, logs the executed notebook and ends the child
FINISHED, FAILED or KILLED. A failing run never stops the grid; a failing
store does (the report says why, and the open runs are closed as far as the
store lets). Each key is claimed (:class:`robustemg.orchestration.claims.KeyClaims`)
while it runs: a key another live driver holds is left for the end, waited
for, and reused when that driver finished it. The cluster driver
(:mod:`robustemg.orchestration.cluster`) runs the same keys as Dask tasks.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..experiment.config import Grid
from ..experiment.tracking import StoreError, make_client, mask_credentials, store_operation
from .claims import KeyClaims
from .failstop import DEFAULT_STOP_AFTER, FailureStreak
from .kernel import KERNEL_NAME
from .progress import StageWatcher
from .runs import (
    GridReport,
    PlannedRun,
    RunOutcome,
    all_skipped,
    check_store_statuses,
    close_parent,
    create_child_run,
    create_parent_run,
    execute_run,
    finished_run,
    make_run_task,
    open_grid,
    output_root_path,
    start_grid,
)
from .signals import Terminated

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
        From :func:`robustemg.experiment.config.load_grid` (``only`` filters applied there).
    tracking_uri : str, optional
        Resolved with :func:`robustemg.experiment.tracking.resolve_tracking_uri`.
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
        (:class:`~robustemg.orchestration.failstop.FailureStreak`; ``report.stopped``
        says so); 0 never stops.

    Returns
    -------
    GridReport
        Failures are in the report, never raised; after Ctrl-C (or a
        terminate signal, see :mod:`robustemg.orchestration.signals`) the
        report has ``interrupted=True``; a store that fails mid-grid stops it
        with ``store_error`` set.

    Raises
    ------
    NotebookError
        If the run notebook is missing or its parameters cell is (before
        anything is created).
    StoreError
        If the store fails before the first run (nothing is left open).
    """
    from tqdm.auto import tqdm

    report = open_grid(grid, tracking_uri, force=force, dry_run=dry_run)
    plan, uri = report.plan, report.tracking_uri
    if dry_run:
        return report

    experiment_id = start_grid(report, kernel_name)
    n_to_run = sum(p.action == "run" for p in plan)
    if n_to_run == 0:
        return all_skipped(report)
    streak = FailureStreak(stop_after)
    with store_operation(uri, "create the parent run"):
        client = make_client(uri)
        report.parent_run_id = parent_run_id = create_parent_run(
            client, experiment_id, grid, force=force, n_to_run=n_to_run
        )
    since_ms = int(time.time() * 1000)
    root = output_root_path(output_root)
    if progress:
        tqdm.write(
            f"grid '{grid.name}': {len(plan)} runs, {len(plan) - n_to_run} already finished, "
            f"{n_to_run} to run; store {mask_credentials(uri)}",
            file=sys.stderr,
        )
    outcomes: dict = {}
    running: list = []  # [planned, child id, start] of the child RUNNING now, for an interrupt
    bar = tqdm(total=len(plan), desc=grid.name, unit="run", disable=not progress, file=sys.stderr)

    def run_key(planned: PlannedRun, claims: KeyClaims) -> None:
        """Run one claimed key (or reuse the run another driver finished meanwhile)."""
        bar.set_postfix_str(planned.key.name)
        with store_operation(uri, f"create the child run of {planned.key.name}"):
            done = finished_run(client, experiment_id, planned, since_ms=since_ms if force else None)
            if done is not None:
                outcomes[planned.key] = RunOutcome(planned.key, "SKIPPED", done.info.run_id)
                tqdm.write(f"{planned.key.name}: finished meanwhile by another driver (run "
                           f"{done.info.run_id[:8]}): reused", file=sys.stderr)
                return
            running[:] = [planned, None, time.monotonic()]
            running[1] = create_child_run(
                client, experiment_id, grid, planned.key,
                parent_run_id=parent_run_id, param_hash=planned.param_hash,
            )
        task = make_run_task(
            grid, planned.key, running[1], uri, output_root=root,
            kernel_name=kernel_name, cell_timeout_s=cell_timeout_s, log_output=log_output,
            previous_run_id=planned.previous_run_id,
        )
        if progress:
            # The running run's stage and epoch beside its name on the bar (the bar itself moves per run).
            epochs = grid.run_config(planned.key)["train"].get("epochs")
            with StageWatcher(task.output_notebook, client, running[1],
                              lambda text: bar.set_postfix_str(f"{planned.key.name}: {text}"), epochs=epochs):
                outcome = execute_run(task)
        else:
            outcome = execute_run(task)
        running.clear()
        claims.release(planned.key, planned.param_hash)
        outcomes[planned.key] = outcome
        if progress:
            bar.write(f"{outcome.key.name}: {outcome.status} ({outcome.minutes:.2f} min)")
        if streak.add(outcome.status, outcome.error):
            report.stopped = streak.message()

    try:
        with KeyClaims(uri, experiment_id) as claims:
            deferred = []
            for planned in plan:
                if report.stopped:
                    break
                if planned.action == "skip":
                    outcomes[planned.key] = RunOutcome(planned.key, "SKIPPED", planned.previous_run_id)
                elif claims.claim(planned.key, planned.param_hash):
                    run_key(planned, claims)
                else:
                    deferred.append(planned)
                    tqdm.write(f"{planned.key.name}: claimed by {claims.holder(planned.key, planned.param_hash)}"
                               "; waiting for it after the other keys", file=sys.stderr)
                if planned.key in outcomes:
                    bar.update(1)
            for planned in deferred:
                if report.stopped:
                    break
                claims.claim(planned.key, planned.param_hash, wait=True)
                run_key(planned, claims)
                bar.update(1)
    except KeyboardInterrupt as interrupt:
        report.interrupted = True
        report.signal = interrupt.signum if isinstance(interrupt, Terminated) else None
        if running and running[1] is not None:
            planned, child_id, child_start = running
            # execute_run already ended it KILLED unless the interrupt came before it started.
            try:
                client.set_terminated(child_id, status="KILLED")
            except Exception:  # the store failed too: the next grid's sweep ends it
                pass
            outcomes[planned.key] = RunOutcome(
                planned.key, "KILLED", child_id, duration_s=time.monotonic() - child_start,
                error=f"interrupted ({interrupt!r})\n",
            )
    except StoreError as err:
        report.store_error = str(err)
        if running and running[1] is not None:
            try:
                client.set_terminated(running[1], status="FAILED")
            except Exception:
                pass
    finally:
        bar.close()
        report.outcomes = [outcomes[p.key] for p in plan if p.key in outcomes]
        problem = close_parent(client, report, best_effort=True)
        report.store_error = report.store_error or problem
        if report.store_error:
            check_store_statuses(report)
    return report
