"""The sequential grid driver and the CLI on stub notebooks in a temporary SQLite store.

Each papermill execution starts a kernel (2-4 s here), so the notebook
executions are counted: 10 in this module (4 + 1 + 2 + 1 for the grid
scenario, 1 timeout, 1 summary). Kernel-start retries and Ctrl-C are tested
with a fake papermill.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import nbformat
import pandas as pd
import pytest

from robustemg.cli import main, parse_assignments, parse_only
from robustemg.experiment.config import RunKey, load_grid
from robustemg.experiment.tracking import get_or_create_experiment, make_client, search_all_runs
from robustemg.orchestration import kernel as kernel_mod
from robustemg.orchestration import notebook as notebook_mod
from robustemg.orchestration import runs as runs_mod
from robustemg.orchestration.kernel import ensure_kernel
from robustemg.orchestration.local import run_grid
from robustemg.orchestration.notebook import NotebookError, check_notebook, execute_notebook
from robustemg.orchestration.runs import (
    RunTask,
    create_child_run,
    create_parent_run,
    execute_run,
    plan_grid,
)
from robustemg.orchestration.summary import load_grid_results, run_summary

RUN_BODY = '''from pathlib import Path

import pandas as pd

from robustemg.experiment.tracking import RunLogger

key = f"{model}-aug{augmentation}-s{subject}"
fail = Path("fail.txt")
if fail.exists() and key in fail.read_text().split():
    raise RuntimeError(f"boom: {key} fails on purpose")
logger = RunLogger.open(tracking_uri=tracking_uri, run_id=run_id)
logger.log_params({"model": model, "augmentation": augmentation, "subject": subject})
accuracy = 0.5 + 0.1 * subject
logger.log_metric("acc_0", accuracy)
per_mask = pd.DataFrame(
    {"rate": [0.0, 0.5], "mask": [0, 0], "accuracy": [accuracy, accuracy / 2], "n_windows": [4, 4]}
)
logger.log_dataframe(per_mask, "results/per_mask.csv")
Path(output_dir, "done.txt").write_text(key)
logger.close()
'''

SUMMARY_PARAMS = '''params_file = ""
tracking_uri = None
output_dir = "."
run_id = None
'''

SUMMARY_BODY = '''from pathlib import Path

from robustemg.experiment.config import load_grid
from robustemg.orchestration.summary import load_grid_results
from robustemg.experiment.tracking import RunLogger

results = load_grid_results(load_grid(params_file), tracking_uri=tracking_uri)
table = results.per_mask.groupby(["model", "rate"])["accuracy"].mean().reset_index()
Path(output_dir, "tables").mkdir()
table.to_csv(Path(output_dir, "tables", "accuracy.csv"), index=False)
RunLogger.open(tracking_uri=tracking_uri, run_id=run_id).set_tags({"n_missing": len(results.missing)})
'''


def write_grid(folder: Path, name: str, notebook: Path, *, epochs: int = 2, summary: Path | None = None) -> Path:
    """A 4-run grid file: 2 models x augmentation 0 x subjects 1, 2."""
    text = (
        f"name: {name}\nnotebook: {notebook}\n"
        + (f"summary_notebook: {summary}\n" if summary else "")
        + "grid: {model: [cnn3d, capsnet3d], augmentation: ['0'], subject: [1, 2]}\n"
        + f"train: {{epochs: {epochs}}}\n"
    )
    path = folder / f"{name}.yaml"
    path.write_text(text)
    return path


def children(client, experiment_id: str, parent_run_id: str) -> dict[str, object]:
    """Child runs of one grid invocation by run key."""
    runs = search_all_runs(client, [experiment_id], f"tags.`mlflow.parentRunId` = '{parent_run_id}'")
    return {r.data.tags["run_key"]: r for r in runs}


def artifacts(client, run_id: str, path: str | None = None) -> set[str]:
    out = set()
    for info in client.list_artifacts(run_id, path):
        out |= artifacts(client, run_id, info.path) if info.is_dir else {info.path}
    return out


def parent_runs(client, experiment_id: str) -> list:
    """Grid parent runs, newest first."""
    return search_all_runs(client, [experiment_id], "tags.kind = 'grid'")


# --------------------------------------------------------------------------- fast checks


def test_parse_cli_values():
    assert parse_only(["subject=1,2", "model=cnn3d", "subject=3"]) == {"subject": ["1", "2", "3"], "model": ["cnn3d"]}
    assert parse_only(None) is None
    assert parse_assignments(["train.epochs=2", "data.source = synthetic"], option="--set") == {
        "train.epochs": "2", "data.source": "synthetic",
    }
    with pytest.raises(ValueError, match="--only 'subject'"):
        parse_only(["subject"])
    with pytest.raises(ValueError, match="--set '=2'"):
        parse_assignments(["=2"], option="--set")


def test_check_notebook_names_what_is_missing(tmp_path, write_stub_notebook):
    with pytest.raises(NotebookError, match="no such file"):
        check_notebook(tmp_path / "absent.ipynb")
    untagged = write_stub_notebook(tmp_path / "untagged.ipynb", "x = 1", params=None)
    with pytest.raises(NotebookError, match="tagged 'parameters'"):
        check_notebook(untagged)
    partial = write_stub_notebook(tmp_path / "partial.ipynb", "pass", params="model = 'cnn3d'\nsubject: int = 1\n")
    assert check_notebook(partial, ["model", "subject"]) == ["model", "subject"]
    with pytest.raises(NotebookError, match=r"\['run_id'\]"):
        check_notebook(partial, ["model", "run_id"])


def test_cli_reports_bad_input_clearly(tmp_path, capsys, write_stub_notebook):
    store = f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}"
    assert main(["grid", str(tmp_path / "missing.yaml"), "--tracking-uri", store]) == 2
    assert "parameter file not found" in capsys.readouterr().err
    notebook = write_stub_notebook(tmp_path / "nb.ipynb", RUN_BODY)
    grid_file = write_grid(tmp_path, "t-cli-errors", notebook)
    assert main(["grid", str(grid_file), "--only", "colour=red", "--tracking-uri", store]) == 2
    err = capsys.readouterr().err
    assert "colour" in err and "valid axes: model, augmentation, subject" in err
    write_stub_notebook(notebook, RUN_BODY, params=None)  # the parameters tag is gone
    assert main(["grid", str(grid_file), "--tracking-uri", store]) == 2
    assert "tagged 'parameters'" in capsys.readouterr().err
    assert not (tmp_path / "store").exists()  # nothing was created


def test_dry_run_plans_without_creating_anything(tmp_path, capsys, write_stub_notebook):
    store = f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}"
    notebook = write_stub_notebook(tmp_path / "nb.ipynb", RUN_BODY)
    grid_file = write_grid(tmp_path, "t-dry", notebook)
    assert main(["grid", str(grid_file), "--dry-run", "--only", "subject=2", "--tracking-uri", store]) == 0
    out = capsys.readouterr().out
    assert "2 runs, 2 to run" in out and "cnn3d-aug0-s2" in out and "capsnet3d-aug0-s2" in out
    assert "cnn3d-aug0-s1" not in out
    assert not (tmp_path / "store").exists()


def test_run_task_is_picklable_for_dask(tmp_path):
    task = RunTask(
        key=RunKey("cnn3d", "0.5", 3), params_file="/g.yaml", notebook="/nb/train_evaluate.ipynb",
        run_id="abc", tracking_uri="sqlite:////x.db", output_dir=str(tmp_path), overrides={"train.epochs": 1},
    )
    again = pickle.loads(pickle.dumps(task))
    assert again == task
    assert again.parameters() == {
        "params_file": "/g.yaml", "model": "cnn3d", "augmentation": "0.5", "subject": 3,
        "overrides": {"train.epochs": 1}, "tracking_uri": "sqlite:////x.db", "run_id": "abc",
        "output_dir": str(tmp_path),
    }
    assert again.output_notebook == tmp_path / "train_evaluate.ipynb"


def test_kernel_start_failures_are_retried_cell_errors_are_not(tmp_path, monkeypatch):
    import papermill as pm
    from nbclient.exceptions import DeadKernelError

    output = tmp_path / "out.ipynb"
    calls = []

    def flaky(*args, **kwargs):
        calls.append(kwargs["kernel_name"])
        if len(calls) == 1:
            raise RuntimeError("Kernel didn't respond in 60 seconds")
        if len(calls) == 2:
            import zmq

            raise zmq.ZMQError(98, "Address already in use")
        Path(args[1]).write_text("{}")

    monkeypatch.setattr(pm, "execute_notebook", flaky)
    monkeypatch.setattr(notebook_mod.time, "sleep", lambda s: None)
    assert execute_notebook("in.ipynb", output, {}, cwd=tmp_path, kernel_name="k") == 3
    assert calls == ["k", "k", "k"]

    def never_starts(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("Kernel didn't respond in 60 seconds")

    calls.clear()
    monkeypatch.setattr(pm, "execute_notebook", never_starts)
    with pytest.raises(RuntimeError, match="respond"):  # gives up after max_tries
        execute_notebook("in.ipynb", output, {}, cwd=tmp_path, max_tries=2)
    assert len(calls) == 2

    def cell_error(*args, **kwargs):
        calls.append(1)
        raise pm.PapermillExecutionError(0, 1, "x", "ValueError", "bad", [])

    calls.clear()
    monkeypatch.setattr(pm, "execute_notebook", cell_error)
    with pytest.raises(pm.PapermillExecutionError):
        execute_notebook("in.ipynb", output, {}, cwd=tmp_path)
    assert len(calls) == 1

    def died_in_a_cell(*args, **kwargs):
        calls.append(1)
        nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("x")])
        nb.cells[0].metadata["papermill"] = {"start_time": "2026-01-01T00:00:00"}
        nbformat.write(nb, args[1])
        raise DeadKernelError("Kernel died")

    calls.clear()
    monkeypatch.setattr(pm, "execute_notebook", died_in_a_cell)
    with pytest.raises(DeadKernelError):  # a cell had started: not a start failure
        execute_notebook("in.ipynb", output, {}, cwd=tmp_path)
    assert len(calls) == 1


def test_ctrl_c_marks_running_child_and_parent_killed(tmp_path, monkeypatch, write_stub_notebook, sqlite_store):
    store = sqlite_store(tmp_path / "store" / "mlflow.db")
    notebook = write_stub_notebook(tmp_path / "nb.ipynb", RUN_BODY)
    grid = load_grid(write_grid(tmp_path, "t-ctrl-c", notebook))

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runs_mod, "execute_notebook", interrupted)
    report = run_grid(grid, tracking_uri=store, output_root=tmp_path / "out", progress=False)
    assert report.interrupted and report.status == "KILLED"
    assert [(o.key.name, o.status) for o in report.outcomes] == [("cnn3d-aug0-s1", "KILLED")]
    client = make_client(store)
    assert client.get_run(report.parent_run_id).info.status == "KILLED"
    kids = children(client, report.experiment_id, report.parent_run_id)
    assert {k: r.info.status for k, r in kids.items()} == {"cnn3d-aug0-s1": "KILLED"}
    # A resume reruns the killed key.
    assert plan_grid(grid, store)[0].action == "run"


# --------------------------------------------------------------------------- notebooks


@pytest.mark.slow
def test_grid_failure_resume_force_and_param_change(tmp_path, capsys, write_stub_notebook, sqlite_store):
    store = sqlite_store(tmp_path / "store" / "mlflow.db")
    out = tmp_path / "out"
    notebook = write_stub_notebook(tmp_path / "train_evaluate.ipynb", RUN_BODY)
    (tmp_path / "fail.txt").write_text("capsnet3d-aug0-s2\n")
    grid_file = write_grid(tmp_path, "t-grid", notebook)
    cli = ["grid", str(grid_file), "--tracking-uri", store, "--output-dir", str(out), "--no-progress"]

    # 1. Four runs, one fails: the grid goes on, exit status 1, the failure listed.
    assert main(cli) == 1
    printed = capsys.readouterr()
    assert "capsnet3d-aug0-s2" in printed.err and "boom" in printed.err
    for key in ("cnn3d-aug0-s1", "cnn3d-aug0-s2", "capsnet3d-aug0-s1", "capsnet3d-aug0-s2"):
        assert key in printed.out
    assert "FAILED" in printed.out and store in printed.out
    client = make_client(store)
    experiment_id = get_or_create_experiment("t-grid", store)
    (parent,) = parent_runs(client, experiment_id)
    assert parent.info.status == "FAILED" and parent.data.tags["grid"] == "t-grid"
    assert parent.data.metrics["n_finished"] == 3 and parent.data.metrics["n_failed"] == 1
    assert {"grid/t-grid.yaml", "outcomes.csv"} <= artifacts(client, parent.info.run_id)
    kids = children(client, experiment_id, parent.info.run_id)
    assert {k: r.info.status for k, r in kids.items()} == {
        "cnn3d-aug0-s1": "FINISHED", "cnn3d-aug0-s2": "FINISHED",
        "capsnet3d-aug0-s1": "FINISHED", "capsnet3d-aug0-s2": "FAILED",
    }
    ok = kids["cnn3d-aug0-s2"]
    assert ok.data.tags["model"] == "cnn3d" and ok.data.tags["subject"] == "2"
    assert ok.data.tags["kind"] == "run" and {"git_commit", "git_dirty", "param_hash"} <= set(ok.data.tags)
    assert ok.data.params["subject"] == "2" and ok.data.metrics["acc_0"] == pytest.approx(0.7)
    assert artifacts(client, ok.info.run_id) == {"notebook/train_evaluate.ipynb", "notebook/train_evaluate.html", "results/per_mask.csv"}
    failed = kids["capsnet3d-aug0-s2"]
    assert artifacts(client, failed.info.run_id) == {"notebook/train_evaluate.ipynb", "notebook/train_evaluate.html", "error.txt"}
    assert "boom" in failed.data.tags["error"]
    local = client.download_artifacts(failed.info.run_id, "notebook/train_evaluate.ipynb", str(tmp_path / "dl"))
    first_cell = nbformat.read(local, as_version=4).cells[0]
    assert first_cell.cell_type == "markdown" and "An Exception was encountered" in first_cell.source
    results = load_grid_results(load_grid(grid_file), tracking_uri=store)
    assert [k.name for k in results.missing] == ["capsnet3d-aug0-s2"] and len(results.per_mask) == 6

    # 2. Rerun: the 3 finished are skipped, the failed one is retried (and now passes).
    (tmp_path / "fail.txt").unlink()
    report = run_grid(load_grid(grid_file), tracking_uri=store, output_root=out, progress=False)
    assert [(o.key.name, o.status) for o in report.outcomes] == [
        ("cnn3d-aug0-s1", "SKIPPED"), ("cnn3d-aug0-s2", "SKIPPED"),
        ("capsnet3d-aug0-s1", "SKIPPED"), ("capsnet3d-aug0-s2", "FINISHED"),
    ]
    assert report.outcomes[0].run_id == kids["cnn3d-aug0-s1"].info.run_id
    assert client.get_run(report.parent_run_id).info.status == "FINISHED"
    assert load_grid_results(load_grid(grid_file), tracking_uri=store).complete

    # 3. --force reruns finished keys (restricted to cnn3d to keep the test short).
    assert main([*cli, "--force", "--only", "model=cnn3d"]) == 0
    newest = parent_runs(client, experiment_id)[0]
    forced = children(client, experiment_id, newest.info.run_id)
    assert sorted(forced) == ["cnn3d-aug0-s1", "cnn3d-aug0-s2"]
    assert {r.info.status for r in forced.values()} == {"FINISHED"}
    results = load_grid_results(load_grid(grid_file), tracking_uri=store)
    by_key = dict(zip(results.runs["run_key"], results.runs["run_id"], strict=True))
    assert by_key["cnn3d-aug0-s1"] == forced["cnn3d-aug0-s1"].info.run_id  # the latest wins

    # 4. A changed parameter (another hash) reruns; the old runs no longer count.
    write_grid(tmp_path, "t-grid", notebook, epochs=3)
    plan = plan_grid(load_grid(grid_file), store)
    assert [p.action for p in plan] == ["run"] * 4
    assert {p.reason for p in plan} == {"parameters changed since the last run"}
    changed = load_grid(grid_file, only={"subject": ["1"], "model": ["cnn3d"]})
    report = run_grid(changed, tracking_uri=store, output_root=out, progress=False)
    assert [(o.key.name, o.status) for o in report.outcomes] == [("cnn3d-aug0-s1", "FINISHED")]
    assert [p.action for p in plan_grid(load_grid(grid_file), store)] == ["skip", "run", "run", "run"]
    assert len(load_grid_results(load_grid(grid_file), tracking_uri=store).missing) == 3


@pytest.mark.slow
def test_cell_timeout_fails_the_run_with_an_error_cell(tmp_path, write_stub_notebook, sqlite_store):
    store = sqlite_store(tmp_path / "store" / "mlflow.db")
    notebook = write_stub_notebook(tmp_path / "slow.ipynb", "import time\ntime.sleep(60)")
    grid = load_grid(write_grid(tmp_path, "t-timeout", notebook))
    client = make_client(store)
    experiment_id = get_or_create_experiment(grid.name, store)
    parent = create_parent_run(client, experiment_id, grid)
    key = grid.runs[0]
    run_id = create_child_run(client, experiment_id, grid, key, parent_run_id=parent)
    task = RunTask(
        key=key, params_file=str(grid.path), notebook=str(notebook), run_id=run_id,
        tracking_uri=store, output_dir=str(tmp_path / "out"), cell_timeout_s=2,
    )
    outcome = execute_run(task)
    assert outcome.status == "FAILED" and "Timeout" in outcome.error
    assert 2 <= outcome.duration_s < 40
    assert client.get_run(run_id).info.status == "FAILED"
    assert artifacts(client, run_id) == {"notebook/slow.ipynb", "notebook/slow.html", "error.txt"}
    first_cell = nbformat.read(outcome.notebook_path, as_version=4).cells[0]
    assert first_cell.cell_type == "markdown" and "Execution failed" in first_cell.source


@pytest.mark.slow
def test_summary_runs_into_its_own_run_and_logs_outputs(tmp_path, capsys, write_stub_notebook, sqlite_store):
    store = sqlite_store(tmp_path / "store" / "mlflow.db")
    notebook = write_stub_notebook(tmp_path / "nb.ipynb", RUN_BODY)
    summary = write_stub_notebook(tmp_path / "summary.ipynb", SUMMARY_BODY, params=SUMMARY_PARAMS)
    grid = load_grid(write_grid(tmp_path, "t-summary", notebook, summary=summary))
    # Two finished runs logged by hand (no kernel needed), as the run notebook would.
    client = make_client(store)
    experiment_id = get_or_create_experiment(grid.name, store)
    parent = create_parent_run(client, experiment_id, grid)
    expected = []
    for key, accuracy in zip(grid.runs[:2], (0.8, 0.6), strict=True):
        run_id = create_child_run(client, experiment_id, grid, key, parent_run_id=parent)
        frame = pd.DataFrame({"rate": [0.0], "mask": [0], "accuracy": [accuracy], "n_windows": [3]})
        client.log_text(run_id, frame.to_csv(index=False), "results/per_mask.csv")
        client.set_terminated(run_id, "FINISHED")
        expected.append(accuracy)
    outcome = run_summary(grid, tracking_uri=store, output_root=tmp_path / "out")
    assert outcome.status == "FINISHED", outcome.error
    run = client.get_run(outcome.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["kind"] == "summary"
    assert run.data.tags["n_missing"] == "2" and "mlflow.parentRunId" not in run.data.tags
    assert artifacts(client, outcome.run_id) == {"notebook/summary.ipynb", "notebook/summary.html", "tables/accuracy.csv"}
    table = pd.read_csv(Path(outcome.output_dir) / "tables" / "accuracy.csv")
    assert table["accuracy"].tolist() == [pytest.approx(sum(expected) / 2)]


def test_run_command_builds_the_config_and_prints_accuracy(tmp_path, monkeypatch, capsys, write_stub_notebook):
    import robustemg.experiment.run as experiment

    seen = {}

    def fake_run_experiment(cfg, *, logger=None, progress=True):
        seen.update(cfg=cfg, logger=logger, progress=progress)
        return type("R", (), {"accuracy_by_rate": {0.0: 0.875, 0.5: 0.5}})()

    monkeypatch.setattr(experiment, "run_experiment", fake_run_experiment)
    notebook = write_stub_notebook(tmp_path / "nb.ipynb", RUN_BODY)
    grid_file = write_grid(tmp_path, "t-run", notebook)
    argv = ["run", "--model", "capsnet3d", "--augmentation", "0.5", "--subject", "3", "--params", str(grid_file),
            "--data", str(tmp_path / "db"), "--set", "train.epochs=5", "--set", "train.lr=0.01"]
    assert main(argv) == 0
    cfg = seen["cfg"]
    assert (cfg["model"], cfg["augmentation"], cfg["subject"]) == ("capsnet3d", "0.5", 3)
    assert cfg["data"]["source"] == "database" and cfg["data"]["folder"] == str((tmp_path / "db").resolve())
    assert cfg["train"]["epochs"] == 5 and cfg["train"]["lr"] == 0.01
    assert seen["logger"] is None and seen["progress"] is True
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-2].split() == ["model", "augmentation", "subject", "0%", "50%"]
    assert lines[-1].split() == ["capsnet3d", "0.5", "3", "87.5", "50.0"]

    assert main(["run", "--model", "cnn3d", "--augmentation", "0", "--subject", "1", "--params", str(grid_file),
                 "--set", "train.nope=1"]) == 2
    assert "train.nope" in capsys.readouterr().err


def test_ensure_kernel_registers_this_interpreter_when_missing(monkeypatch):
    import subprocess
    import sys

    from jupyter_client import kernelspec

    commands = []
    registered = {"yes": False}
    real_get = kernelspec.KernelSpecManager.get_kernel_spec

    def get_spec(self, name):
        if name == "t-absent" and not registered["yes"]:
            raise kernelspec.NoSuchKernel(name)
        return real_get(self, "python3")

    def fake_run(command, **kwargs):
        commands.append(command)
        registered["yes"] = True
        return subprocess.CompletedProcess(command, 0, "", "")

    monkeypatch.setattr(kernelspec.KernelSpecManager, "get_kernel_spec", get_spec)
    monkeypatch.setattr(kernel_mod.subprocess, "run", fake_run)
    ensure_kernel("t-absent")
    assert commands == [[sys.executable, "-m", "ipykernel", "install", "--sys-prefix", "--name", "t-absent",
                         "--display-name", "t-absent"]]
    ensure_kernel("t-absent")  # known now: nothing installed again
    assert len(commands) == 1


def test_planner_tells_a_missing_result_from_a_store_that_cannot_say(tmp_path, sqlite_store, smoke_grid_file,
                                                                      monkeypatch):
    """A finished run without its result is run again; one whose artifacts cannot be read is not."""
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException
    from mlflow.protos.databricks_pb2 import RESOURCE_DOES_NOT_EXIST

    from robustemg.experiment.config import config_hash
    from robustemg.orchestration.runs import result_status

    grid = load_grid(smoke_grid_file(tmp_path))
    store = sqlite_store(tmp_path / "mlflow.db")
    client = MlflowClient(tracking_uri=store)
    key = grid.runs[0]
    tags = {"kind": "run", "model": key.model, "augmentation": key.augmentation, "subject": str(key.subject),
            "param_hash": config_hash(grid.run_config(key))}
    run_id = client.create_run(client.create_experiment(grid.name), tags=tags).info.run_id
    client.set_terminated(run_id, "FINISHED")

    assert result_status(client, run_id) == (False, "")
    first = plan_grid(grid, store)[0]
    assert (first.action, first.previous_run_id) == ("run", run_id) and "has no" in first.reason

    def outage(self, run_id, path=None):
        raise OSError("artifact store unreachable")

    monkeypatch.setattr(MlflowClient, "list_artifacts", outage)
    assert result_status(client, run_id) == (None, "OSError: artifact store unreachable")
    first = plan_grid(grid, store)[0]
    assert first.action == "skip" and "cannot be told (OSError: artifact store unreachable): not rerun" in first.reason

    def gone(self, run_id, path=None):
        raise MlflowException("no such folder", error_code=RESOURCE_DOES_NOT_EXIST)

    monkeypatch.setattr(MlflowClient, "list_artifacts", gone)
    assert result_status(client, run_id) == (False, "")
