"""papermill on its own makes first-class runs: its Python API from the repository root, its CLI from notebooks/."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from robustemg.core.paths import repo_root
from robustemg.experiment.config import config_hash, load_grid

pytestmark = pytest.mark.slow  # each test starts a kernel and trains a tiny model

NOTEBOOK = repo_root() / "notebooks" / "train_evaluate.ipynb"
KEY = {"model": "cnn3d", "augmentation": "0", "subject": 1}


def _wait_for_notebook(client, run_id: str, timeout_s: float = 180.0) -> list[str]:
    """The run's notebook/ artifacts once the watcher has attached them."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        names = sorted(a.path for a in client.list_artifacts(run_id, "notebook"))
        if len(names) == 2:
            return names
        time.sleep(1.0)
    return sorted(a.path for a in client.list_artifacts(run_id, "notebook"))


def _check_first_class(uri: str, launcher: str) -> None:
    from mlflow import MlflowClient

    from robustemg.orchestration.runs import plan_grid
    from robustemg.orchestration.summary import finished_run_ids

    grid = load_grid(repo_root() / "params" / "smoke.yaml")
    key = next(k for k in grid.runs if (k.model, k.augmentation) == ("cnn3d", "0"))
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name("smoke")
    assert experiment is not None and experiment.tags["mlflow.experimentKind"] == "custom_model_development"
    (run,) = client.search_runs([experiment.experiment_id])
    assert run.info.run_name == key.name
    tags = run.data.tags
    assert (tags["kind"], tags["run_key"], tags["launcher"]) == ("run", key.name, launcher)
    assert tags["param_hash"] == config_hash(grid.run_config(key))
    assert _wait_for_notebook(client, run.info.run_id) == ["notebook/train_evaluate.html",
                                                           "notebook/train_evaluate.ipynb"]
    assert client.get_run(run.info.run_id).info.status == "FINISHED"
    assert "acc_0" in run.data.metrics
    assert finished_run_ids(grid, uri) == [run.info.run_id]  # summary counts it
    plan = {p.key: p.action for p in plan_grid(grid, uri)}
    assert plan[key] == "skip"  # and resume skips it


def test_papermill_python_api_from_the_repository_root(tmp_path, monkeypatch, sqlite_store):
    import papermill as pm

    uri = sqlite_store(tmp_path / "mlflow.db")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("ROBUSTEMG_SYNTHETIC_CACHE", str(tmp_path / "data"))  # not the checkout's data/
    monkeypatch.chdir(repo_root())
    out = tmp_path / "out.ipynb"
    pm.execute_notebook(
        str(NOTEBOOK), str(out), kernel_name="robustemg", progress_bar=False,
        parameters={"params_file": "params/smoke.yaml", **KEY, "output_dir": str(tmp_path / "scratch"),
                    "PM_OUTPUT_PATH": str(out)},
    )
    _check_first_class(uri, "papermill")


def test_papermill_cli_from_notebooks_with_a_parameters_file(tmp_path, sqlite_store):
    uri = sqlite_store(tmp_path / "mlflow.db")
    params = tmp_path / "params.yaml"
    params.write_text(
        f"params_file: ../params/smoke.yaml\nmodel: cnn3d\naugmentation: '0'\nsubject: 1\n"
        f"output_dir: {tmp_path / 'scratch'}\n"
    )
    # Absolute, so the kernel started in notebooks/ imports these sources (a relative
    # PYTHONPATH=src would resolve against notebooks/).
    pythonpath = os.pathsep.join(str(Path(p).resolve()) for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri, "PYTHONPATH": pythonpath,
           "ROBUSTEMG_SYNTHETIC_CACHE": str(tmp_path / "data")}
    papermill = Path(sys.executable).parent / "papermill"
    done = subprocess.run(
        [str(papermill), "train_evaluate.ipynb", str(tmp_path / "out.ipynb"), "-k", "robustemg", "-f", str(params)],
        cwd=repo_root() / "notebooks", env=env, capture_output=True, text=True, timeout=900,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    _check_first_class(uri, "papermill")
