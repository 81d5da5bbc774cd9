"""The ``flexemg`` data source: geometry, run subjects, splits by session, the z-score's trials."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from flexemg_helpers import real_flexemg_folder
from robustemg.config import ConfigError, load_grid
from robustemg.data.flexemg import read_session
from robustemg.sources import get_source
from robustemg.sources.flexemg import decode_run_subject

GRID = """
name: flex-test
grid: {{model: [lda], augmentation: ["0"], subject: [{subject}]}}
data: {{source: flexemg, folder: {folder}, context_s: 0.25{extra}}}
preprocess: {{high_hz: 450}}
windows: {{window_s: 0.2, step_s: 0.05}}
"""


def _grid(tmp_path, folder="/nowhere", subject=11, extra=""):
    path = tmp_path / "g.yaml"
    path.write_text(GRID.format(folder=folder, subject=subject, extra=extra))
    return load_grid(path)


def test_geometry_subjects_and_sessions():
    source = get_source("flexemg")
    g = source.geometry({})
    assert (g.n_grids, g.rows, g.cols, g.fs, g.recording) == (1, 16, 4, 1000.0, "monopolar")
    assert source.subjects({}) == (11, 13, 21, 23, 31, 33)
    assert decode_run_subject(13) == (1, 3) and decode_run_subject(31) == (3, 1)
    with pytest.raises(ValueError, match=r"subject 12: .*10 \* subject \+ training session"):
        decode_run_subject(12)
    assert source.sessions({}, 13) == ("train3", "test1", "test2", "test3")
    assert source.n_classes({}, np.array([0])) == 5
    assert source.n_classes({"flexemg": {"include_rest": False}}, np.array([0])) == 4


def test_grid_file_checks_the_source_settings(tmp_path):
    cfg = _grid(tmp_path).run_config(_grid(tmp_path).runs[0])
    assert cfg["data"]["flexemg"] == {}
    with pytest.raises(ConfigError, match=r"'data.flexemg'.*keys from"):
        _grid(tmp_path, extra=", flexemg: {trim: 1}")
    with pytest.raises(ConfigError, match=r"test_sessions"):
        _grid(tmp_path, extra=", flexemg: {test_sessions: [4]}")
    with pytest.raises(ConfigError, match=r"'data.context_s' = 0.25 is longer than 'data.flexemg.trim_s' = 0.1"):
        _grid(tmp_path, extra=", flexemg: {trim_s: 0.1}")


@pytest.mark.slow
def test_a_run_trains_on_its_session_and_tests_on_every_session(tmp_path):
    from robustemg.experiment import load_run_data

    root = real_flexemg_folder()
    grid = _grid(tmp_path, folder=str(root), subject=13)
    cfg = grid.run_config(grid.runs[0])
    run = load_run_data(cfg)
    train, test = run.prepared.train, run.prepared.test
    assert train.emg.shape == (50, 1, 4000, 16, 4) and test.emg.shape == (150, 1, 4000, 16, 4)
    assert train.geometry == get_source("flexemg").geometry({}) and run.n_outputs == 5
    assert sorted(set(train.repetition.tolist())) == list(range(1, 11))
    groups = get_source("flexemg").test_groups(cfg["data"], 13, test)
    assert {k: v.size for k, v in groups.items()} == {1: 50, 2: 50, 3: 50}
    # Session 3's test trials in file order, labels from their own files.
    s3 = read_session(root, 1, 3, "test")
    np.testing.assert_array_equal(test.gesture[groups[3]], s3.gesture)
    # The z-score comes from session 3's training trials alone: recompute it here
    # (band-pass 10-450 Hz, zero phase, the 0.25 s context cropped).
    raw = read_session(root, 1, 3, "train")
    sos = scipy.signal.butter(4, [10, 450], btype="band", fs=1000.0, output="sos")
    filtered = scipy.signal.sosfiltfilt(sos, raw.emg.astype(np.float64), axis=1)[:, 250:-250]
    np.testing.assert_allclose(run.prepared.mean[0], filtered.mean(axis=(0, 1)), atol=1e-4)
    np.testing.assert_allclose(run.prepared.std[0], filtered.std(axis=(0, 1)), rtol=1e-4)
    # lda keeps the signed signal: training data is z-scored exactly, test data is not.
    np.testing.assert_allclose(train.emg.mean(axis=(0, 2)), 0.0, atol=1e-3)
    assert not np.allclose(test.emg[groups[1]].std(axis=(0, 2)), 1.0, atol=0.05)
