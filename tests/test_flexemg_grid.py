"""Smoke run of each model on FlexEMG subject 1 through the run notebook, logged to MLflow, then the summary.

Tiny settings (one epoch of two batches, two test masks, windows every 200 ms): it checks
the plumbing on the real recordings, not accuracy. Skips without ``../shared/real/flexemg``.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import yaml
from mlflow import MlflowClient

from flexemg_helpers import real_flexemg_folder
from robustemg.experiment.config import config_hash, load_grid

pytestmark = pytest.mark.slow  # three kernels train and score on the real recordings


def _grid_file(folder: Path, root: Path) -> Path:
    settings = yaml.safe_load((Path(__file__).parents[1] / "params" / "flexemg.yaml").read_text())
    settings.update(name="flexemg-smoke")
    settings["grid"] = {"model": ["cnn3d", "capsnet3d", "lda"], "augmentation": ["0"], "subject": [1],
                        "session": [1]}
    settings["data"]["folder"] = str(root)
    settings["data"]["flexemg"]["centre_trained_twin"] = ["0"]
    # 0.4 s of each 5 s span (2.3 s trimmed at both ends): the scoring of 3 sessions x 3
    # shifts costs in proportion to the segments' length (CapsNet3D's took 10 min of a loaded
    # 2-core machine with 1 s), and the plumbing is the same.
    settings["data"]["flexemg"]["trim_s"] = 2.3
    settings["windows"] = {"window_s": 0.2, "step_s": 0.2}
    settings["augment"] = {"n_train_masks": 1, "n_test_masks": 2, "mask_seed": 0}
    settings["train"] = {**settings["train"], "epochs": 1, "max_batches_per_epoch": 2}
    settings["per_model"] = {"cnn3d": {"train": {"mode": "windows", "batch_size": 32}},
                             "capsnet3d": {"train": {"mode": "span", "span_windows": 2, "batch_size": 4}}}
    settings["faults"] = {"enabled": True, "models": ["lda"], "augmentations": ["0"], "rates": [0.25],
                          "n_masks": 1, "types": ["zero", "flat", "noise"], "handlings": ["none", "detect-zero"]}
    path = folder / "flexemg-smoke.yaml"
    path.write_text(yaml.safe_dump(settings, sort_keys=False))
    return path


def test_each_model_runs_through_the_notebook_on_subject_1_and_the_summary_reads_every_session(
        tmp_path, sqlite_store):
    from robustemg.orchestration.local import run_grid
    from robustemg.orchestration.summary import load_grid_results, run_summary

    root = real_flexemg_folder()
    uri = sqlite_store(tmp_path / "mlflow.db")
    grid = load_grid(_grid_file(tmp_path, root))
    assert [k.name for k in grid.runs] == ["cnn3d-aug0-s1-train1", "capsnet3d-aug0-s1-train1", "lda-aug0-s1-train1"]
    report = run_grid(grid, tracking_uri=uri, output_root=tmp_path / "outputs", progress=False)
    assert [o.status for o in report.outcomes] == ["FINISHED"] * 3, report.outcomes

    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(grid.name)
    for key in grid.runs:
        (run,) = client.search_runs([experiment.experiment_id], f"tags.run_key = '{key.name}'")
        tags = run.data.tags
        assert (tags["subject"], tags["session"]) == ("1", "1") and run.info.run_name == key.name
        assert tags["param_hash"] == config_hash(grid.run_config(key))
        local = Path(client.download_artifacts(run.info.run_id, "results", str(tmp_path / key.name)))
        per_mask = pd.read_csv(local / "per_mask.csv")
        # Every test session, every rate, two masks each.
        assert sorted(per_mask["test_session"].unique()) == [1, 2, 3]
        assert per_mask.groupby("test_session").size().tolist() == [5 * 2] * 3
        # 50 segments of 0.4 s (5 s spans minus 2.3 s at both ends): (0.4 - 0.2) / 0.2 + 1 = 2 windows, x 3 shifts
        assert per_mask["n_windows"].eq(50 * 2 * 3).all()
        metrics = run.data.metrics
        assert metrics["acc_0"] == pytest.approx(metrics["acc_0_test1"])
        for s in (1, 2, 3):
            mean = per_mask.loc[(per_mask["test_session"] == s) & (per_mask["rate"] == 0.25), "accuracy"].mean()
            assert metrics[f"acc_25_test{s}"] == pytest.approx(mean)
        offsets = pd.read_csv(local / "per_offset.csv")
        # 3 sessions x 3 row offsets, for the run (trained with shifts) and its centre-trained twin.
        assert offsets.groupby("train_offsets").size().to_dict() == {"all": 9, "center": 9}
        assert sorted(offsets["row"].unique()) == [0, 1, 2] and offsets["col"].eq(0).all()
        assert offsets.loc[offsets["centre"], "row"].eq(1).all()
        # The protocol's clean score is the mean over the three shifts of the run's own model.
        own = offsets[offsets["train_offsets"] == "all"].groupby("test_session")["accuracy"].mean()
        clean = per_mask[per_mask["rate"] == 0.0].groupby("test_session")["accuracy"].mean()
        pd.testing.assert_series_equal(own, clean, check_names=False, atol=1e-9)

    results = load_grid_results(grid, tracking_uri=uri)
    assert results.complete and set(results.per_mask["train_session"]) == {1}
    outcome = run_summary(grid, tracking_uri=uri, output_root=tmp_path / "summary")
    assert outcome.status == "FINISHED", outcome
    local = Path(client.download_artifacts(outcome.run_id, "", str(tmp_path / "summary_dl")))
    names = {p.name for p in local.rglob("*") if p.is_file()}
    for test in (1, 2, 3):
        assert f"cnn3d_train1_test{test}_accuracy.md" in names, sorted(names)
        assert f"lda_train1_test{test}_significance.md" in names
    assert {"sessions_dropout.md", "sessions_cross.md", "lda_aug0_train1_faults.csv"} <= names
    cross = next(local.rglob("sessions_cross.md")).read_text()
    assert "train shift" in cross and "best" in cross
    faults = pd.read_csv(next(local.rglob("lda_aug0_train1_faults.csv")))
    assert {"zero", "flat", "noise"} <= set(faults.iloc[:, 0])
