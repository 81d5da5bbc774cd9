"""Tracking: store resolution and helpers, RunLogger in both modes (temporary SQLite store)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from robustemg.core.paths import repo_root
from robustemg.experiment.tracking import (
    RunLogger,
    artifact_root,
    default_tracking_uri,
    flatten_params,
    get_or_create_experiment,
    git_tags,
    make_client,
    resolve_tracking_uri,
    search_all_runs,
    search_runs_frame,
)


@pytest.fixture(scope="module")
def store(tmp_path_factory, sqlite_store) -> str:
    """One SQLite store for the module; tests use their own experiments."""
    return sqlite_store(tmp_path_factory.mktemp("store") / "mlflow.db")


def _artifacts(client, run_id: str, path: str | None = None) -> set[str]:
    """All artifact file paths of a run, recursively."""
    out = set()
    for info in client.list_artifacts(run_id, path):
        if info.is_dir:
            out |= _artifacts(client, run_id, info.path)
        else:
            out.add(info.path)
    return out


# --------------------------------------------------------------------------- store


def test_default_uri_is_absolute_sqlite_in_repo_mlruns():
    root = repo_root()
    assert (root / "pyproject.toml").is_file()
    uri = default_tracking_uri()
    assert uri == f"sqlite:///{root}/mlruns/mlflow.db"
    assert uri.startswith("sqlite:////")  # four slashes: an absolute path
    assert artifact_root(uri) == root / "mlruns" / "artifacts"


def test_resolve_precedence(monkeypatch, tmp_path):
    grid = SimpleNamespace(tracking_uri="sqlite:////from/grid.db")
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert resolve_tracking_uri() == default_tracking_uri()
    assert resolve_tracking_uri(None, grid) == "sqlite:////from/grid.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5001")
    assert resolve_tracking_uri(None, grid) == "http://127.0.0.1:5001"
    assert resolve_tracking_uri("sqlite:////explicit.db", grid) == "sqlite:////explicit.db"
    # A relative SQLite path is pinned to the cwd: notebooks run from another folder.
    monkeypatch.chdir(tmp_path)
    assert resolve_tracking_uri("sqlite:///rel/x.db") == f"sqlite:///{tmp_path.resolve()}/rel/x.db"


def test_flatten_params_nested_lists_and_limit():
    flat = flatten_params(
        {"train": {"epochs": 2, "lr": 0.001, "device": None}, "evaluate": {"rates": [0.0, 0.5]},
         "data": {"synthetic": {}}, "model": "cnn3d"}
    )
    assert flat == {
        "train.epochs": "2", "train.lr": "0.001", "train.device": "None",
        "evaluate.rates": "[0.0, 0.5]", "data.synthetic": "{}", "model": "cnn3d",
    }
    cut = flatten_params({"long": "x" * 50}, max_length=10)
    assert cut == {"long": "xxxxxxx..."} and len(cut["long"]) == 10
    from mlflow.utils.validation import MAX_PARAM_VAL_LENGTH

    assert len(flatten_params({"v": "y" * (MAX_PARAM_VAL_LENGTH + 5)})["v"]) == MAX_PARAM_VAL_LENGTH
    with pytest.raises(ValueError, match="max_length"):
        flatten_params({"a": 1}, max_length=2)


def test_experiment_artifacts_land_next_to_the_store(store):
    first = get_or_create_experiment("t-exp artifacts", store)
    assert get_or_create_experiment("t-exp artifacts", store) == first
    client = make_client(store)
    location = client.get_experiment(first).artifact_location
    assert location == (artifact_root(store) / "t-exp_artifacts").as_uri()
    client.delete_experiment(first)
    assert get_or_create_experiment("t-exp artifacts", store) == first  # restored, not recreated
    assert client.get_experiment(first).lifecycle_stage == "active"


def test_git_tags_outside_and_inside_a_repo(tmp_path):
    assert git_tags(tmp_path) == {"git_commit": "unknown", "git_dirty": "unknown"}
    if shutil.which("git") is None:
        pytest.skip("git not installed")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    subprocess.run([*git, "init", "-q"], cwd=tmp_path, check=True)
    (tmp_path / "a.txt").write_text("1")
    subprocess.run([*git, "add", "a.txt"], cwd=tmp_path, check=True)
    subprocess.run([*git, "commit", "-qm", "x"], cwd=tmp_path, check=True)
    sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    assert git_tags(tmp_path) == {"git_commit": sha, "git_dirty": "false"}
    (tmp_path / "a.txt").write_text("2")
    assert git_tags(tmp_path) == {"git_commit": sha, "git_dirty": "true"}


# --------------------------------------------------------------------------- RunLogger


def test_interactive_logger_creates_logs_and_ends_its_run(store, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    logger = RunLogger.open(tracking_uri=store, experiment_name="t-interactive", run_name="by hand")
    assert logger.owns_run
    client = make_client(store)
    run = client.get_run(logger.run_id)
    assert run.info.status == "RUNNING" and run.data.tags["kind"] == "interactive"
    assert {"git_commit", "git_dirty"} <= set(run.data.tags)
    assert client.get_experiment(run.info.experiment_id).name == "t-interactive"

    flat = logger.log_params({"train": {"epochs": 2}, "rates": [0.0, 0.1], "note": "n" * 7000})
    logger.set_tags({"data_source": "synthetic"})
    for epoch, loss in enumerate([1.0, 0.5, 0.25]):
        logger.log_metrics({"loss": loss, "acc": np.float32(epoch / 4)}, step=epoch)
    logger.log_metric("acc_0", 0.9)
    logger.log_dict({"a": [1, 2]}, "config/resolved.json")
    logger.log_text("hello", "notes/x.txt")
    per_mask = pd.DataFrame({"rate": [0.0, 0.1], "mask": [0, 1], "accuracy": [0.9, 0.8], "n_windows": [5, 5]})
    logger.log_dataframe(per_mask, "results/per_mask.csv")
    fig, ax = plt.subplots()
    ax.plot([0, 1])
    logger.log_figure(fig, "plots/line.png")
    plt.close(fig)
    model = torch.nn.Linear(3, 2)
    logger.log_state_dict(model)
    (tmp_path / "extra.txt").write_text("x")
    logger.log_artifact(tmp_path / "extra.txt", "files")
    with pytest.raises(ValueError, match="real number"):
        logger.log_metric("bad", "abc")
    with pytest.raises(ValueError, match=".csv"):
        logger.log_dataframe(per_mask, "results/per_mask.txt")
    with pytest.raises(FileNotFoundError, match="nope"):
        logger.log_artifact(tmp_path / "nope")
    logger.close()

    run = client.get_run(logger.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["train.epochs"] == "2" and run.data.params["rates"] == "[0.0, 0.1]"
    assert run.data.params["note"] == flat["note"] and flat["note"].endswith("...")
    assert run.data.tags["data_source"] == "synthetic"
    history = client.get_metric_history(logger.run_id, "loss")
    assert [(m.step, m.value) for m in sorted(history, key=lambda m: m.step)] == [(0, 1.0), (1, 0.5), (2, 0.25)]
    assert run.data.metrics["acc"] == pytest.approx(0.5)
    assert _artifacts(client, logger.run_id) == {
        "config/resolved.json", "notes/x.txt", "results/per_mask.csv", "plots/line.png",
        "model/state_dict.pt", "files/extra.txt",
    }
    local = Path(client.download_artifacts(logger.run_id, "", dst_path=str(tmp_path / "dl")))
    pd.testing.assert_frame_equal(pd.read_csv(local / "results/per_mask.csv"), per_mask)
    assert json.loads((local / "config/resolved.json").read_text()) == {"a": [1, 2]}
    state = torch.load(local / "model/state_dict.pt", weights_only=True)
    assert set(state) == {"weight", "bias"}
    torch.testing.assert_close(state["weight"], model.weight.detach())


def test_attached_logger_never_ends_the_grid_run(store):
    client = make_client(store)
    experiment_id = get_or_create_experiment("t-attach", store)
    run_id = client.create_run(experiment_id, tags={"kind": "run"}).info.run_id
    logger = RunLogger.open(tracking_uri=store, run_id=run_id)
    assert not logger.owns_run and logger.run_id == run_id
    logger.log_metric("acc_0", 0.5, step=3)
    logger.close()
    with logger:  # the context manager does not end an attached run either
        pass
    run = client.get_run(run_id)
    assert run.info.status == "RUNNING"
    assert [(m.step, m.value) for m in client.get_metric_history(run_id, "acc_0")] == [(3, 0.5)]
    client.set_terminated(run_id, "FINISHED")
    with pytest.raises(ValueError, match="already ended"):
        RunLogger.open(tracking_uri=store, run_id=run_id)
    with pytest.raises(ValueError, match="no such run"):
        RunLogger.open(tracking_uri=store, run_id="0" * 32)


def test_context_manager_marks_owned_run_failed(store):
    with pytest.raises(RuntimeError), RunLogger.open(tracking_uri=store, experiment_name="t-ctx") as logger:
        raise RuntimeError("in the notebook")
    assert make_client(store).get_run(logger.run_id).info.status == "FAILED"
    with pytest.raises(ValueError, match="status"):
        logger.close("DONE")


def test_search_runs_frame_matches_mlflow_search_runs(store, monkeypatch):
    import mlflow

    client = make_client(store)
    experiment_id = get_or_create_experiment("t-frame", store)
    for i in range(3):
        run_id = client.create_run(experiment_id, tags={"kind": "run", "i": str(i)}).info.run_id
        client.log_param(run_id, "p", str(i))
        if i != 1:
            client.log_metric(run_id, "m", i / 2)
        client.set_terminated(run_id, "FINISHED")
    ours = search_runs_frame(search_all_runs(client, [experiment_id], "tags.kind = 'run'"))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)  # the oracle reads the global URI
    theirs = mlflow.search_runs([experiment_id], order_by=["attributes.start_time DESC"])
    # mlflow orders columns within metrics/params/tags by set iteration; ours are sorted.
    assert list(ours.columns[:6]) == list(theirs.columns[:6])
    assert set(ours.columns) == set(theirs.columns)
    pd.testing.assert_frame_equal(ours, theirs[list(ours.columns)], check_dtype=False)


@pytest.mark.parametrize("preset, expected", [(None, "true"), ("false", "false")])
def test_importing_robustemg_turns_mlflow_telemetry_off_unless_the_user_set_it(preset, expected):
    """Off by default (its thread's os.environ edits broke HTTP store requests); a user's setting stands."""
    import os
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_DISABLE_TELEMETRY"}
    if preset is not None:
        env["MLFLOW_DISABLE_TELEMETRY"] = preset
    code = ("import os, robustemg.experiment.tracking; "
            "from mlflow.environment_variables import MLFLOW_DISABLE_TELEMETRY; "
            "print(os.environ['MLFLOW_DISABLE_TELEMETRY'], MLFLOW_DISABLE_TELEMETRY.get())")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [expected, str(expected == "true")]
