"""``experiment.load_run_data``: prepared arrays from the file; the raw segments only on request."""

from __future__ import annotations

import numpy as np

from reference import prepare_subject
from robustemg.core.paths import repo_root
from robustemg.experiment import run as experiment
from robustemg.experiment.config import load_run_config


def test_load_run_data_keeps_only_the_prepared_arrays_unless_asked(tmp_path):
    cfg = load_run_config(
        repo_root() / "params" / "smoke.yaml",
        model="cnn3d",
        augmentation="0",
        subject=1,
        overrides={"data.folder": str(tmp_path)},  # keep the generated subject out of data/
    )
    lean = experiment.load_run_data(cfg)
    full = experiment.load_run_data(cfg, keep_segments=True)
    assert lean.segments is None and set(lean.seconds) == {"load_prepare"}
    assert full.segments is not None and set(full.seconds) == {"load_prepare", "load"}
    assert full.segments.context_samples == round(cfg["data"]["context_s"] * full.fs)
    pre = cfg["preprocess"]
    # The kept raw segments are those the prepared arrays came from.
    reference = prepare_subject(
        full.segments,
        train_repetitions=pre["train_repetitions"],
        test_repetitions=pre["test_repetitions"],
        low_hz=pre["low_hz"],
        high_hz=pre["high_hz"],
        order=pre["order"],
    )
    for run in (lean, full):
        for name in ("train", "test"):
            a, b = getattr(run.prepared, name), getattr(reference, name)
            np.testing.assert_array_equal(a.emg, b.emg)
            np.testing.assert_array_equal(a.gesture, b.gesture)
            np.testing.assert_array_equal(a.repetition, b.repetition)
        np.testing.assert_array_equal(run.prepared.mean, reference.mean)
        np.testing.assert_array_equal(run.prepared.std, reference.std)
    for run in (lean, full):
        assert (run.fs, run.n_grids, run.skipped) == (full.segments.fs, 2, full.segments.skipped)
        assert run.n_outputs == int(full.segments.gesture.max()) + 1 == 4
        assert (run.window_samples, run.step_samples) == (full.window_samples, full.step_samples)
    model = experiment.make_model(cfg, lean)  # sized from the prepared arrays alone
    assert (model.n_grids, model.n_times, model.n_outputs) == (2, lean.window_samples, 4)
    assert type(model).__name__ == "CNN3D"
    assert experiment.run_tags(cfg, lean)["fs"] == f"{full.fs:g}"


def test_synthetic_cache_folder_from_the_environment_keeps_the_settings_hash(tmp_path, monkeypatch):
    from robustemg.experiment.config import config_hash

    def config():
        return load_run_config(repo_root() / "params" / "smoke.yaml", model="cnn3d", augmentation="0", subject=2)

    without = config_hash(config())
    monkeypatch.setenv("ROBUSTEMG_SYNTHETIC_CACHE", str(tmp_path / "cache"))
    cfg = config()
    assert experiment.subject_path(cfg) == tmp_path / "cache" / "s2.mat"
    assert (tmp_path / "cache" / "s2.mat").is_file()
    assert config_hash(cfg) == without  # moving the cache does not make finished runs stale
    cfg["data"]["folder"] = str(tmp_path / "explicit")  # the grid file's folder wins
    assert experiment.subject_path(cfg) == tmp_path / "explicit" / "s2.mat"
