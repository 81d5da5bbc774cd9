"""The cluster driver: the grid on Dask, logging through an MLflow tracking server.

Fast checks: the thread rule, the attempt rule on a SQLite store, the server
helpers and the CLI's option checks. End-to-end (``slow``): a LocalCluster of
2 single-threaded worker processes and an ``mlflow server`` on 127.0.0.1 at a
free port run the 4 runs of ``params/smoke.yaml`` with a fixture notebook (a
kernel start, a few MLflow calls: seconds per run, not a training), once
plainly, once with a run that kills its own worker, and once through the CLI
with ``--workers 2``, where the driver starts and stops the server itself.
Everything listens on loopback and is stopped even when a test fails.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from robustemg.cli import main
from robustemg.core.paths import repo_root
from robustemg.experiment.config import RunKey, load_grid
from robustemg.experiment.tracking import get_or_create_experiment, make_client, search_all_runs
from robustemg.orchestration.cluster import (
    TASK_TAG,
    DistributedTask,
    claim_attempt,
    run_grid_on_cluster,
    worker_threads,
)
from robustemg.orchestration.runs import RunTask, create_child_run, create_parent_run
from robustemg.orchestration.server import (
    ServerError,
    free_port,
    is_healthy,
    server_command,
    start_server,
    wait_until_healthy,
)

RATES = (0, 10, 25, 50, 75)

# Logs what the real notebook's checks look at (params, per-epoch metrics with
# steps, acc_<rate>, the per-mask CSV). A key listed in kill.txt kills its own
# worker process once (the kernel's parent); ipykernel then exits by itself.
RUN_BODY = '''import os
import signal
import time
from pathlib import Path

import pandas as pd

from robustemg.experiment.tracking import RunLogger

key = f"{model}-aug{augmentation}-s{subject}"
logger = RunLogger.open(tracking_uri=tracking_uri, run_id=run_id)
logger.log_params({"model": model, "augmentation": augmentation, "subject": subject, **overrides})
logger.set_tags({"omp_num_threads": os.environ.get("OMP_NUM_THREADS", "unset")})
for epoch in range(2):
    logger.log_metrics({"train_loss": 1.0 / (epoch + 1)}, step=epoch)
kill, marker = Path("kill.txt"), Path(f"killed-{key}.txt")
if kill.exists() and key in kill.read_text().split() and not marker.exists():
    marker.write_text(str(os.getppid()))
    os.kill(os.getppid(), signal.SIGKILL)
    time.sleep(60)
rates = [0.0, 0.1, 0.25, 0.5, 0.75]
logger.log_metrics({f"acc_{round(100 * r)}": 0.9 - r / 2 for r in rates})
per_mask = pd.DataFrame({"rate": rates, "mask": [0] * 5, "accuracy": [0.9 - r / 2 for r in rates],
                         "n_windows": [4] * 5})
logger.log_dataframe(per_mask, "results/per_mask.csv")
'''


@pytest.fixture
def smoke_grid(smoke_grid_file, write_stub_notebook):
    """``smoke_grid(folder, name)``: ``params/smoke.yaml`` (4 runs) renamed, on the stub notebook."""

    def make(folder: Path, name: str) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        notebook = write_stub_notebook(folder / "train_evaluate.ipynb", RUN_BODY)
        return smoke_grid_file(folder, name=name, notebook=notebook)

    return make


def children(client, experiment_id: str, parent_run_id: str) -> list:
    return search_all_runs(client, [experiment_id], f"tags.`mlflow.parentRunId` = '{parent_run_id}'")


def by_key(runs) -> dict[str, list]:
    out: dict[str, list] = {}
    for run in runs:
        out.setdefault(run.data.tags["run_key"], []).append(run)
    return out


def artifacts(client, run_id: str, path: str | None = None) -> set[str]:
    out = set()
    for info in client.list_artifacts(run_id, path):
        out |= artifacts(client, run_id, info.path) if info.is_dir else {info.path}
    return out


def assert_complete(client, run) -> None:
    """A FINISHED child with everything the fixture notebook logs."""
    assert run.info.status == "FINISHED", (run.data.tags.get("run_key"), run.data.tags.get("error"))
    metrics = run.data.metrics
    assert {f"acc_{r}" for r in RATES} <= set(metrics)
    assert metrics["acc_50"] == pytest.approx(0.65)
    history = client.get_metric_history(run.info.run_id, "train_loss")
    assert sorted(m.step for m in history) == [0, 1]
    # Threads come from the worker (1 thread each): the override and the kernel's env.
    assert run.data.params["train.num_threads"] == "1"
    assert run.data.tags["omp_num_threads"] == "1"
    assert run.data.tags["torch_threads"] == "1"
    assert artifacts(client, run.info.run_id) == {"notebook/train_evaluate.ipynb", "notebook/train_evaluate.html", "results/per_mask.csv"}


# --------------------------------------------------------------------------- fast checks


def test_worker_threads_divide_the_workers_threads_among_concurrent_runs():
    def worker(nthreads, resources=None):
        return SimpleNamespace(state=SimpleNamespace(nthreads=nthreads, total_resources=resources or {}))

    assert worker_threads(worker(1)) == 1
    assert worker_threads(worker(4)) == 1  # 4 tasks at once, one thread each
    assert worker_threads(worker(4, {"run": 1}), "run") == 4  # one run at a time gets all 4
    assert worker_threads(worker(8, {"run": 2}), "run") == 4
    assert worker_threads(worker(4, {"GPU": 1}), "run") == 1  # the resource is not declared there
    with pytest.raises(ValueError, match="nthreads = 0"):
        worker_threads(worker(0))


def test_a_runs_kernel_does_not_inherit_the_nannys_malloc_trim_threshold():
    import dask
    import distributed  # noqa: F401  (its config)

    from robustemg.orchestration.cluster import MALLOC_TRIM_VAR, drop_nanny_malloc_trim

    nanny = str(dask.config.get("distributed.nanny.pre-spawn-environ")[MALLOC_TRIM_VAR])
    env = {MALLOC_TRIM_VAR: nanny, "OMP_NUM_THREADS": "1"}
    assert drop_nanny_malloc_trim(env) and env == {"OMP_NUM_THREADS": "1"}
    assert not drop_nanny_malloc_trim(env)  # absent: nothing to do
    mine = {MALLOC_TRIM_VAR: "1048576"}  # a user's own setting is kept
    assert not drop_nanny_malloc_trim(mine) and mine == {MALLOC_TRIM_VAR: "1048576"}


def test_claim_attempt_follows_the_mlflow_state_rule(tmp_path, smoke_grid, sqlite_store):
    uri = sqlite_store(tmp_path / "mlflow.db")
    grid = load_grid(smoke_grid(tmp_path, "t-claim"))
    client = make_client(uri)
    experiment_id = get_or_create_experiment(grid.name, uri)
    parent = create_parent_run(client, experiment_id, grid)

    def scheduled(key: RunKey) -> DistributedTask:
        first = create_child_run(client, experiment_id, grid, key, parent_run_id=parent)
        client.set_tag(first, TASK_TAG, first)
        client.update_run(first, status="SCHEDULED")
        run = RunTask(key=key, params_file=str(grid.path), notebook=str(grid.notebook), run_id=first,
                      tracking_uri=uri, output_dir="")
        return DistributedTask(run=run, experiment_id=experiment_id, grid_name=grid.name,
                               output_root=None, driver_root=str(repo_root()))

    key = grid.runs[0]
    task = scheduled(key)
    # 1. the first attempt claims the SCHEDULED child itself
    first = claim_attempt(client, task, worker="tcp://a")
    assert (first.run_id, first.number, first.result, first.lost) == (task.task_id, 1, None, ())
    run = client.get_run(task.task_id)
    assert run.info.status == "RUNNING" and run.data.tags["worker"] == "tcp://a"

    # 2. a second attempt finds it RUNNING: its worker died; it is FAILED/lost, a new child runs
    second = claim_attempt(client, task, worker="tcp://b")
    assert second.number == 2 and second.result is None and second.lost == (task.task_id,)
    lost = client.get_run(task.task_id)
    assert lost.info.status == "FAILED" and lost.data.tags["lost"] == "true"
    assert "tcp://a" in lost.data.tags["error"]
    retry = client.get_run(second.run_id)
    tags = retry.data.tags
    assert retry.info.status == "RUNNING" and second.run_id != task.task_id
    assert tags["retry_of"] == task.task_id and tags["attempt"] == "2" and tags["worker"] == "tcp://b"
    assert tags[TASK_TAG] == task.task_id and tags["mlflow.parentRunId"] == parent
    for name in ("kind", "model", "augmentation", "subject", "run_key", "param_hash", "git_commit"):
        assert tags[name] == lost.data.tags[name], name
    assert "lost" not in tags and "error" not in tags
    assert retry.info.run_name == key.name

    # 3. that attempt finished but its worker died before reporting: nothing runs again
    client.set_terminated(second.run_id, status="FINISHED")
    third = claim_attempt(client, task, worker="tcp://c")
    assert (third.run_id, third.result, third.number) == (second.run_id, "FINISHED", 2)
    assert len(search_all_runs(client, [experiment_id], f"tags.{TASK_TAG} = '{task.task_id}'")) == 2

    # 4. a run that failed by itself (a cell error) is the key's result, not retried
    other = scheduled(grid.runs[1])
    claimed = claim_attempt(client, other, worker="tcp://a")
    client.set_terminated(claimed.run_id, status="FAILED")
    again = claim_attempt(client, other, worker="tcp://b")
    assert (again.run_id, again.result) == (other.task_id, "FAILED")

    # a task whose first child is missing is refused, naming it
    ghost = DistributedTask(run=RunTask(key=key, params_file="", notebook="", run_id="0" * 32,
                                        tracking_uri=uri, output_dir=""),
                            experiment_id=experiment_id, grid_name=grid.name, output_root=None,
                            driver_root=str(repo_root()))
    with pytest.raises(ValueError, match="task_id = '0000"):
        claim_attempt(client, ghost)


def test_server_helpers_check_their_inputs(tmp_path):
    port = free_port()
    assert 1 <= port <= 65535
    command = server_command(f"sqlite:///{tmp_path}/m.db", port=port)
    assert command[command.index("--port") + 1] == str(port)
    assert command[command.index("--workers") + 1] == "1"  # one writer process for SQLite
    assert command[command.index("--artifacts-destination") + 1] == str(tmp_path / "artifacts")
    assert "--serve-artifacts" in command and command[command.index("--host") + 1] == "127.0.0.1"
    assert server_command("postgresql://u@h/db", artifacts_destination="s3://b")[-1] == "4"
    with pytest.raises(ValueError, match="port = 0"):
        server_command("sqlite:///x.db", port=0)
    with pytest.raises(ValueError, match="workers = 0"):
        server_command("sqlite:///x.db", workers=0)
    with pytest.raises(ValueError, match="backend_store_uri"):
        server_command("")
    assert not is_healthy(f"http://127.0.0.1:{free_port()}", timeout_s=0.5)
    # A server process that exits stops the wait at once, not after the timeout.
    dead = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    start = time.monotonic()
    with pytest.raises(ServerError, match="exited with status 3"):
        wait_until_healthy(f"http://127.0.0.1:{free_port()}", 30.0, process=dead)
    assert time.monotonic() - start < 10


def test_cluster_stop_after_is_checked_before_anything_starts(tmp_path, smoke_grid):
    grid = load_grid(smoke_grid(tmp_path, "t-dask-stop-check"))
    with pytest.raises(ValueError, match="stop_after = -1"):
        run_grid_on_cluster(grid, workers=1, stop_after=-1, tracking_uri=f"sqlite:///{tmp_path}/m.db")
    assert not (tmp_path / "m.db").exists()


def test_cli_cluster_options_need_a_cluster(tmp_path, capsys, smoke_grid):
    grid_file = smoke_grid(tmp_path, "t-cli-cluster")
    assert main(["grid", str(grid_file), "--retries", "1"]) == 2
    assert "--retries: only with --scheduler or --workers" in capsys.readouterr().err
    assert main(["grid", str(grid_file), "--workers", "0"]) == 2
    assert "--workers 0: expected at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: the two are mutually exclusive
        main(["grid", str(grid_file), "--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"])
    with pytest.raises(ValueError, match="expected exactly one"):
        run_grid_on_cluster(load_grid(grid_file), tracking_uri=f"sqlite:///{tmp_path}/m.db")


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory, sqlite_store):
    """An ``mlflow server`` on a temporary SQLite store, 127.0.0.1, a free port."""
    folder = tmp_path_factory.mktemp("server")
    server = start_server(
        sqlite_store(folder / "mlflow.db"), artifacts_destination=folder / "artifacts",
        log_path=folder / "server.log", startup_timeout_s=180,
    )
    try:
        yield server
    finally:
        server.stop()
    assert not server.running


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 worker processes with 1 thread each, on loopback."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as local:
        yield local


def _grid_on_cluster(grid_file: Path, cluster, server, tmp_path: Path):
    return run_grid_on_cluster(
        load_grid(grid_file), scheduler=cluster.scheduler_address, tracking_uri=server.url,
        output_root=tmp_path / "outputs", progress=False, cell_timeout_s=120, timeout_s=300,
    )


@pytest.mark.slow
def test_smoke_grid_on_two_workers_then_resume(tmp_path, cluster, mlflow_server, smoke_grid):
    grid_file = smoke_grid(tmp_path, "t-dask-smoke")
    report = _grid_on_cluster(grid_file, cluster, mlflow_server, tmp_path)
    assert [o.status for o in report.outcomes] == ["FINISHED"] * 4, [o.error for o in report.outcomes]
    assert not report.interrupted and report.status == "FINISHED"

    client = make_client(mlflow_server.url)
    parent = client.get_run(report.parent_run_id)
    assert parent.info.status == "FINISHED" and parent.data.tags["executor"] == "dask"
    assert parent.data.tags["tracking_server"] == mlflow_server.url
    assert parent.data.metrics["n_finished"] == 4
    runs = children(client, report.experiment_id, report.parent_run_id)
    keys = by_key(runs)
    assert sorted(keys) == sorted(k.name for k in load_grid(grid_file).runs)
    assert all(len(v) == 1 for v in keys.values())
    for run in runs:
        assert_complete(client, run)
    # Both worker processes ran tasks.
    assert len({r.data.tags["worker"] for r in runs}) == 2

    # The resume rule holds on the cluster: everything is skipped, nothing submitted.
    again = _grid_on_cluster(grid_file, cluster, mlflow_server, tmp_path)
    assert [o.status for o in again.outcomes] == ["SKIPPED"] * 4
    assert {o.run_id for o in again.outcomes} == {r.info.run_id for r in runs}
    assert children(client, again.experiment_id, again.parent_run_id) == []
    assert "database is locked" not in mlflow_server.log_tail(10**7)


@pytest.mark.slow
def test_worker_killed_mid_run_is_retried_once_never_duplicated(tmp_path, cluster, mlflow_server, smoke_grid):
    grid_file = smoke_grid(tmp_path, "t-dask-kill")
    victim = "capsnet3d-aug0-s1"
    (tmp_path / "kill.txt").write_text(victim)
    report = _grid_on_cluster(grid_file, cluster, mlflow_server, tmp_path)
    assert (tmp_path / f"killed-{victim}.txt").exists(), "the notebook did not kill its worker"
    assert [o.status for o in report.outcomes] == ["FINISHED"] * 4, [o.error for o in report.outcomes]

    client = make_client(mlflow_server.url)
    keys = by_key(children(client, report.experiment_id, report.parent_run_id))
    assert len(keys) == 4
    for name, runs in keys.items():
        finished = [r for r in runs if r.info.status == "FINISHED"]
        assert len(finished) == 1, name
        assert_complete(client, finished[0])
        if name != victim:
            assert len(runs) == 1
    lost, retry = sorted(keys[victim], key=lambda r: int(r.data.tags["attempt"]))
    assert lost.info.status == "FAILED" and lost.data.tags["lost"] == "true"
    assert lost.data.tags["attempt"] == "1" and "died" in lost.data.tags["error"]
    assert retry.data.tags["retry_of"] == lost.info.run_id
    assert retry.data.tags[TASK_TAG] == lost.info.run_id
    outcome = next(o for o in report.outcomes if o.key.name == victim)
    assert outcome.run_id == retry.info.run_id


@pytest.mark.slow
def test_runs_failing_alike_stop_the_cluster_grid(tmp_path, cluster, mlflow_server, smoke_grid_file,
                                                  write_stub_notebook):
    notebook = write_stub_notebook(tmp_path / "fail.ipynb", 'raise FileNotFoundError(f"/data/s{subject}.mat")')
    grid = load_grid(smoke_grid_file(tmp_path, name="t-dask-stop", notebook=notebook))  # 4 keys
    report = run_grid_on_cluster(
        grid, scheduler=cluster.scheduler_address, tracking_uri=mlflow_server.url,
        output_root=tmp_path / "outputs", progress=False, cell_timeout_s=120, timeout_s=300, stop_after=2,
    )
    statuses = sorted(o.status for o in report.outcomes)
    assert statuses == ["FAILED", "FAILED", "KILLED", "KILLED"], [(o.key.name, o.status) for o in report.outcomes]
    assert report.stopped and "first 2 runs" in report.stopped and "FileNotFoundError" in report.stopped
    assert not report.interrupted and report.status == "FAILED"
    client = make_client(mlflow_server.url)
    assert client.get_run(report.parent_run_id).info.status == "FAILED"
    for outcome in report.outcomes:
        if outcome.status == "KILLED":
            assert outcome.error == report.stopped


@pytest.mark.slow
def test_cli_workers_start_and_stop_a_server_on_the_sqlite_store(tmp_path, capsys, smoke_grid, sqlite_store):
    grid_file = smoke_grid(tmp_path, "t-dask-cli")
    store = tmp_path / "store"
    uri = sqlite_store(store / "mlflow.db")
    status = main([
        "grid", str(grid_file), "--only", "model=cnn3d", "--workers", "2", "--tracking-uri", uri,
        "--output-dir", str(tmp_path / "outputs"), "--no-progress", "--cell-timeout-s", "120",
    ])
    out = capsys.readouterr().out
    assert status == 0, out
    client = make_client(uri)  # the server is gone: read the store directly
    experiment = client.get_experiment_by_name("t-dask-cli")
    assert experiment.artifact_location == (store / "artifacts" / "t-dask-cli").as_uri()
    parents = search_all_runs(client, [experiment.experiment_id], "tags.kind = 'grid'")
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    server_url = parents[0].data.tags["tracking_server"]
    assert server_url.startswith("http://127.0.0.1:")
    assert not is_healthy(server_url, timeout_s=1.0), "the driver left its server running"
    runs = children(client, experiment.experiment_id, parents[0].info.run_id)
    assert sorted(r.data.tags["run_key"] for r in runs) == ["cnn3d-aug0-s1", "cnn3d-augcombined-s1"]
    for run in runs:
        assert_complete(client, run)
    # Artifacts went through the server into the store's artifacts folder.
    assert list((store / "artifacts" / "t-dask-cli").rglob("per_mask.csv"))
    assert "cnn3d-aug0-s1" in out and "FINISHED" in out

