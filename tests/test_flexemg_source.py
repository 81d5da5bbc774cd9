"""The ``flexemg`` data source: geometry, subjects and training sessions (``grid.session``), splits by session, the z-score's trials."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from flexemg_helpers import real_flexemg_folder
from robustemg.data.flexemg import read_session
from robustemg.experiment.config import (
    ConfigError,
    RunKey,
    config_hash,
    load_grid,
    load_run_config,
    run_key,
)
from robustemg.sources import get_source
from robustemg.sources.flexemg import check_run_subject

GRID = """
name: flex-test
grid: {{model: [lda], augmentation: ["0"], subject: [{subject}]{session}}}
data: {{source: flexemg, folder: {folder}, context_s: 0.25{extra}}}
preprocess: {{high_hz: 450}}
windows: {{window_s: 0.2, step_s: 0.05}}
"""


def _grid(tmp_path, folder="/nowhere", subject=1, extra="", session=", session: [1, 3]"):
    path = tmp_path / "g.yaml"
    path.write_text(GRID.format(folder=folder, subject=subject, extra=extra, session=session))
    return load_grid(path)


def test_geometry_subjects_and_sessions():
    source = get_source("flexemg")
    g = source.geometry({})
    assert (g.n_grids, g.rows, g.cols, g.fs, g.recording) == (1, 16, 4, 1000.0, "monopolar")
    assert source.subjects({}) == (1, 2, 3)
    assert source.train_sessions({}, 1) == (1, 3)
    assert check_run_subject(1, 3) == (1, 3)
    with pytest.raises(ValueError, match=r"training session 2: .*\[1, 3\] \('grid.session'\)"):
        check_run_subject(1, 2)
    with pytest.raises(ValueError, match=r"training session None"):
        check_run_subject(1, None)
    with pytest.raises(ValueError, match=r"subject 4: FlexEMG holds subjects \[1, 2, 3\]"):
        check_run_subject(4, 1)
    assert source.sessions({}, 1) == ("train1", "train3", "test1", "test2", "test3")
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


def test_the_session_axis_names_keys_runs_and_configs(tmp_path):
    grid = _grid(tmp_path)
    assert grid.runs == [RunKey("lda", "0", 1, 1), RunKey("lda", "0", 1, 3)]
    assert [k.name for k in grid.runs] == ["lda-aug0-s1-train1", "lda-aug0-s1-train3"]
    assert grid.runs[1].tags == {"model": "lda", "augmentation": "0", "subject": "1", "session": "3"}
    cfgs = [grid.run_config(k) for k in grid.runs]
    assert [c["session"] for c in cfgs] == [1, 3] and config_hash(cfgs[0]) != config_hash(cfgs[1])
    assert [run_key(c) for c in cfgs] == grid.runs
    # load_run_config: a grid with two sessions needs the run's; one session is the default.
    with pytest.raises(ConfigError, match=r"'grid.session' has \[1, 3\]: name the run's training session"):
        load_run_config(grid.path, model="lda", augmentation="0", subject=1)
    assert load_run_config(grid.path, model="lda", augmentation="0", subject=1, session=3) == cfgs[1]
    assert load_grid(grid.path, only={"session": ["3"]}).runs == [RunKey("lda", "0", 1, 3)]
    # The source declares its sessions: session 2 has no training trials, and no session is refused.
    with pytest.raises(ConfigError, match=r"'grid.session' has \[2\]: subject 1 of data source 'flexemg' "
                                          r"has training sessions \[1, 3\]"):
        _grid(tmp_path, session=", session: [2]")
    with pytest.raises(ConfigError, match=r"'flexemg' is recorded in sessions: 'grid.session' must list"):
        _grid(tmp_path, session="")


def test_a_session_axis_on_a_source_without_sessions_is_refused(tmp_path):
    path = tmp_path / "syn.yaml"
    path.write_text('grid: {model: [lda], augmentation: ["0"], subject: [1], session: [1]}\n'
                    "data: {source: synthetic}\n")
    with pytest.raises(ConfigError, match=r"'grid.session' = \[1\]: data source 'synthetic' has no sessions; "
                                          r"remove 'grid.session'"):
        load_grid(path)
    path.write_text('grid: {model: [lda], augmentation: ["0"], subject: [1]}\ndata: {source: synthetic}\n')
    grid = load_grid(path)
    key = grid.runs[0]
    assert key == RunKey("lda", "0", 1) and key.session is None and key.name == "lda-aug0-s1"
    assert key.tags == {"model": "lda", "augmentation": "0", "subject": "1"}
    assert "session" not in grid.run_config(key) and "session" not in grid.axes


@pytest.mark.slow
def test_a_run_trains_on_its_session_and_tests_on_every_session(tmp_path):
    from robustemg.experiment.run import load_run_data

    root = real_flexemg_folder()
    grid = _grid(tmp_path, folder=str(root), session=", session: [3]")
    cfg = grid.run_config(grid.runs[0])
    run = load_run_data(cfg)
    train, test = run.prepared.train, run.prepared.test
    assert train.emg.shape == (50, 1, 4000, 16, 4) and test.emg.shape == (150, 1, 4000, 16, 4)
    assert train.geometry == get_source("flexemg").geometry({}) and run.n_outputs == 5
    assert sorted(set(train.repetition.tolist())) == list(range(1, 11))
    groups = get_source("flexemg").test_groups(cfg["data"], 1, test)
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
