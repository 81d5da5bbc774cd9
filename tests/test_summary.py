"""Loading a grid's results: the latest finished run per key with its current parameters."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from robustemg.experiment.config import config_hash, load_grid
from robustemg.experiment.tracking import get_or_create_experiment, make_client
from robustemg.orchestration.summary import load_grid_results
from robustemg.report.tables import PER_MASK_COLUMNS


@pytest.fixture(scope="module")
def store(tmp_path_factory, sqlite_store) -> str:
    """One SQLite store for the module; tests use their own experiments."""
    return sqlite_store(tmp_path_factory.mktemp("store") / "mlflow.db")


# --------------------------------------------------------------------------- results


def _write_grid(tmp_path: Path, name: str, epochs: int = 2) -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(
        f"name: {name}\n"
        "grid: {model: [cnn3d], augmentation: ['0', '0.5'], subject: [1, 2]}\n"
        f"train: {{epochs: {epochs}}}\n"
    )
    return path


def _fake_run(client, experiment_id, key, param_hash, status, accuracy):
    run_id = client.create_run(
        experiment_id,
        tags={"kind": "run", "model": key.model, "augmentation": key.augmentation,
              "subject": str(key.subject), "param_hash": param_hash},
    ).info.run_id
    frame = pd.DataFrame(
        {"rate": [0.0, 0.5, 0.5], "mask": [0, 0, 1], "accuracy": [accuracy, accuracy / 2, accuracy / 3],
         "n_windows": [7, 7, 7]}
    )
    client.log_text(run_id, frame.to_csv(index=False), "results/per_mask.csv")
    client.set_terminated(run_id, status)
    return run_id, frame


def test_load_grid_results_picks_latest_finished_matching_run(store, tmp_path):
    grid = load_grid(_write_grid(tmp_path, "t-results"))
    client = make_client(store)
    experiment_id = get_or_create_experiment(grid.name, store)
    k_a, k_b, k_c, k_d = grid.runs
    h = {k: config_hash(grid.run_config(k)) for k in grid.runs}
    # k_a: an old finished run, the newer finished one (chosen), then a FAILED one.
    _fake_run(client, experiment_id, k_a, h[k_a], "FINISHED", 0.1)
    chosen_a, frame_a = _fake_run(client, experiment_id, k_a, h[k_a], "FINISHED", 0.6)
    _fake_run(client, experiment_id, k_a, h[k_a], "FAILED", 0.2)
    # k_b: the newest finished run has other parameters: the older matching one counts.
    chosen_b, frame_b = _fake_run(client, experiment_id, k_b, h[k_b], "FINISHED", 0.9)
    _fake_run(client, experiment_id, k_b, "0" * 16, "FINISHED", 0.3)
    # k_c: only another hash; k_d: nothing.
    _fake_run(client, experiment_id, k_c, "f" * 16, "FINISHED", 0.4)

    results = load_grid_results(grid, tracking_uri=store)
    assert results.missing == [k_c, k_d] and not results.complete
    assert list(results.runs["run_id"]) == [chosen_a, chosen_b]
    assert list(results.runs["run_key"]) == [k_a.name, k_b.name]
    assert list(results.runs["subject"]) == [k_a.subject, k_b.subject]
    assert set(results.runs["status"]) == {"FINISHED"}
    expected = pd.concat(
        [f.assign(model=k.model, augmentation=k.augmentation, subject=k.subject)
         for k, f in ((k_a, frame_a), (k_b, frame_b))],
        ignore_index=True,
    )[list(PER_MASK_COLUMNS)]
    pd.testing.assert_frame_equal(results.per_mask, expected)


def test_load_grid_results_without_runs_or_store(tmp_path):
    grid = load_grid(_write_grid(tmp_path, "t-empty"))
    uri = f"sqlite:///{tmp_path / 'never' / 'mlflow.db'}"
    results = load_grid_results(grid, tracking_uri=uri)
    assert results.missing == grid.runs and results.runs.empty
    assert list(results.per_mask.columns) == list(PER_MASK_COLUMNS) and results.per_mask.empty
    assert not (tmp_path / "never").exists()  # reading never creates a store


def test_finished_run_without_per_mask_is_an_error(store, tmp_path):
    grid = load_grid(_write_grid(tmp_path, "t-no-csv"))
    client = make_client(store)
    experiment_id = get_or_create_experiment(grid.name, store)
    key = grid.runs[0]
    run_id = client.create_run(
        experiment_id,
        tags={"kind": "run", "model": key.model, "augmentation": key.augmentation,
              "subject": str(key.subject), "param_hash": config_hash(grid.run_config(key))},
    ).info.run_id
    client.set_terminated(run_id, "FINISHED")
    with pytest.raises(ValueError, match="per_mask.csv"):
        load_grid_results(grid, tracking_uri=store)
