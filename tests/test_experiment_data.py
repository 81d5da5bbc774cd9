"""``experiment.load_run_data``: the fused load-and-prepare by default, identical to keeping the segments."""

from __future__ import annotations

import numpy as np

from robustemg import experiment
from robustemg.config import load_run_config
from robustemg.paths import repo_root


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
    assert full.segments is not None and set(full.seconds) == {"load", "prepare"}
    assert full.segments.context_samples == round(cfg["data"]["context_s"] * full.fs)
    for name in ("train", "test"):
        a, b = getattr(lean.prepared, name), getattr(full.prepared, name)
        np.testing.assert_array_equal(a.emg, b.emg)
        np.testing.assert_array_equal(a.gesture, b.gesture)
        np.testing.assert_array_equal(a.repetition, b.repetition)
    np.testing.assert_array_equal(lean.prepared.mean, full.prepared.mean)
    np.testing.assert_array_equal(lean.prepared.std, full.prepared.std)
    for run in (lean, full):
        assert (run.fs, run.n_grids, run.skipped) == (full.segments.fs, 2, full.segments.skipped)
        assert run.n_outputs == int(full.segments.gesture.max()) + 1 == 4
        assert (run.window_samples, run.step_samples) == (full.window_samples, full.step_samples)
    model = experiment.build_model(cfg, lean)  # sized from the prepared arrays alone
    assert model is not None
    assert experiment.run_tags(cfg, lean)["fs"] == f"{full.fs:g}"
