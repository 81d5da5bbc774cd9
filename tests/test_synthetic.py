"""The synthetic subject: file format round trip, determinism, protocol and physiology checks."""

from __future__ import annotations

import json
import os
import warnings

import h5py
import numpy as np
import pytest
import scipy.signal

from conftest import SMALL_SYNTHETIC
from robustemg.data import DatabaseWarning, load_subject, synthetic
from robustemg.data.matfile import mat_format

TINY = {"n_gestures": 2, "n_repetitions": 2, "fs": 512.0, "movement_s": 0.8, "rest_s": 0.5}
VARIABLES = (
    "emg_extensors",
    "emg_flexors",
    "class",
    "repetition",
    "adjusted_class",
    "adjusted_repetition",
    "force",
    "fs",
)


@pytest.fixture(scope="module")
def small_recording() -> dict[str, np.ndarray]:
    """The in-memory twin of the session's synthetic subject file (same seed and settings)."""
    return synthetic.simulate_recording(7, **SMALL_SYNTHETIC)


def runs_by_scan(cls: np.ndarray, rep: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Slow reference: (class, repetition, start, stop) of each labelled run."""
    runs, open_run = [], None
    for t in range(cls.size):
        pair = (int(cls[t]), int(rep[t]))
        if open_run and pair != open_run[:2]:
            runs.append((*open_run, t))
            open_run = None
        if open_run is None and pair[0] > 0:
            open_run = (*pair, t)
    if open_run:
        runs.append((*open_run, cls.size))
    return runs


def test_file_holds_the_recording_in_the_database_layout(synthetic_subject_file, small_recording):
    assert mat_format(synthetic_subject_file) == "hdf5"
    assert synthetic_subject_file.read_bytes()[:19] == b"MATLAB 7.3 MAT-file"
    n = small_recording["class"].shape[1]
    with h5py.File(synthetic_subject_file, "r") as f:
        assert set(f) == set(VARIABLES)
        assert f["emg_extensors"].shape == (8, 8, n) and f["emg_extensors"].dtype == np.float32
        assert f["adjusted_class"].shape == (1, n) and f["force"].shape == (5, n)
        assert f["adjusted_class"].dtype == np.float64 and f["force"].dtype == np.float64
        assert f["emg_flexors"].attrs["MATLAB_class"] == b"single"
        assert f["adjusted_class"].attrs["MATLAB_class"] == b"double"
        for name in VARIABLES:
            np.testing.assert_array_equal(f[name][()], small_recording[name], err_msg=name)
        meta = json.loads(f.attrs[synthetic.SETTINGS_ATTRIBUTE])
    assert meta["version"] == synthetic.SIMULATOR_VERSION and meta["settings"]["seed"] == 7
    assert meta["settings"] == synthetic.recording_settings(7, **SMALL_SYNTHETIC)


def test_file_round_trips_through_load_subject(synthetic_subject_file, small_recording):
    seg = load_subject(synthetic_subject_file, context_s=0.1)
    fs, ctx, dur = SMALL_SYNTHETIC["fs"], 102, 1229
    assert seg.fs == fs and seg.context_samples == ctx and seg.labelled_samples == dur
    runs = runs_by_scan(
        small_recording["adjusted_class"][0], small_recording["adjusted_repetition"][0]
    )
    assert len(runs) == seg.n_segments == 15
    for k, (cls, rep, start, _) in enumerate(runs):
        assert (seg.gesture[k], seg.repetition[k]) == (cls - 1, rep)
        for g, name in enumerate(("emg_extensors", "emg_flexors")):
            # h5py layout [c, r, t] -> Segments [t, r, c]
            expected = small_recording[name][:, :, start - ctx : start + dur + ctx].transpose(
                2, 1, 0
            )
            np.testing.assert_array_equal(seg.emg[k, g], expected)


def test_same_seed_same_data_other_seed_differs():
    a = synthetic.simulate_recording(3, **TINY)
    b = synthetic.simulate_recording(3, **TINY)
    c = synthetic.simulate_recording(4, **TINY)
    for name in VARIABLES:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert not np.allclose(a["emg_extensors"], c["emg_extensors"])
    assert not np.array_equal(a["adjusted_class"], c["adjusted_class"])  # reaction times differ


def test_protocol_labels(small_recording):
    fs = SMALL_SYNTHETIC["fs"]
    cue = runs_by_scan(small_recording["class"][0], small_recording["repetition"][0])
    adjusted = runs_by_scan(
        small_recording["adjusted_class"][0], small_recording["adjusted_repetition"][0]
    )
    order = [(g, r) for g in (1, 2, 3) for r in (1, 2, 3, 4, 5)]
    assert [run[:2] for run in cue] == order and [run[:2] for run in adjusted] == order
    move_n = round(SMALL_SYNTHETIC["movement_s"] * fs)
    for (_, _, c0, c1), (_, _, a0, a1) in zip(cue, adjusted, strict=True):
        assert c1 - c0 == move_n
        # The EMG (adjusted) labels lag the cue by a reaction time of 0.12-0.3 s at both ends.
        assert 0.12 * fs - 1 <= a0 - c0 <= 0.3 * fs + 1 and 0.12 * fs - 1 <= a1 - c1 <= 0.3 * fs + 1
    # A rest of rest_s leads the session; rest (label 0) separates the movements.
    assert cue[0][2] == round(SMALL_SYNTHETIC["rest_s"] * fs)
    assert all(b[2] > a[3] for a, b in zip(adjusted, adjusted[1:], strict=False))


def test_movements_rise_from_rest_with_spatial_patterns_per_gesture(small_recording):
    emg = np.concatenate(
        [small_recording["emg_extensors"], small_recording["emg_flexors"]]
    )  # (16, 8, N)
    emg = emg.reshape(128, -1)  # (2*8c, 8r, N) -> (128, N)
    runs = runs_by_scan(
        small_recording["adjusted_class"][0], small_recording["adjusted_repetition"][0]
    )
    fs = SMALL_SYNTHETIC["fs"]
    rest_rms = np.sqrt(np.mean(emg[:, : runs[0][2] - 50] ** 2))
    maps, first_rms, late_rms = [], [], []
    for _, _, start, _ in runs:
        early = emg[:, start : start + int(0.1 * fs)]
        late = emg[:, start + int(0.8 * fs) : start + int(1.2 * fs)]
        first_rms.append(np.sqrt(np.mean(early**2)))
        late_rms.append(np.sqrt(np.mean(late**2)))
        maps.append(np.sqrt(np.mean(late**2, axis=1)))
    # The onset is a transient: activity ramps up over the first 1.2 s, well above rest.
    assert np.median(late_rms) > 4 * rest_rms
    assert np.median(late_rms) > 2 * np.median(first_rms)
    # Each gesture has its own spatial pattern: repetitions of a gesture correlate
    # with each other more than with other gestures.
    corr = np.corrcoef(np.log(np.array(maps)))  # (15, 15)
    gesture = np.repeat([0, 1, 2], 5)
    same = gesture[:, None] == gesture[None, :]
    off_diagonal = ~np.eye(15, dtype=bool)
    assert corr[same & off_diagonal].mean() > corr[~same].mean() + 0.1


def test_spectrum_peaks_in_50_150_hz_with_most_power_in_20_450_hz(small_recording):
    fs = SMALL_SYNTHETIC["fs"]
    cls = small_recording["adjusted_class"][0]
    emg = small_recording["emg_extensors"].reshape(64, -1)[:, cls > 0]  # (8c, 8r, N) -> (64, N)
    freqs, psd = scipy.signal.welch(emg, fs=fs, nperseg=256, axis=-1)
    psd = psd.mean(axis=0)
    assert 50 <= freqs[np.argmax(psd)] <= 150
    band = (freqs >= 20) & (freqs <= 450)
    assert psd[band].sum() / psd.sum() > 0.8


def test_repeat_and_omit_make_duplicates_and_gaps_the_loader_reports(tmp_path):
    path = synthetic.write_subject_file(
        tmp_path / "s2.mat", 5, repeat_gesture=2, omit=[(1, 2)], **TINY
    )
    with pytest.warns(DatabaseWarning) as record:
        seg = load_subject(path, duration_s=0.5)
    notes = " ".join(str(w.message) for w in record)
    assert "class 2 repetition 1: 2 runs" in notes and "class 1 repetition 2: missing" in notes
    assert list(zip(seg.gesture.tolist(), seg.repetition.tolist(), strict=True)) == [
        (0, 1),
        (1, 1),
        (1, 2),
    ]


def test_float64_storage_doubles_the_file_and_reads_the_same(tmp_path):
    a = synthetic.write_subject_file(tmp_path / "a.mat", 2, dtype="float64", **TINY)
    b = synthetic.write_subject_file(tmp_path / "b.mat", 2, **TINY)
    with h5py.File(a, "r") as f:
        assert (
            f["emg_extensors"].dtype == np.float64
            and f["emg_extensors"].attrs["MATLAB_class"] == b"double"
        )
    assert b.stat().st_size < 0.6 * a.stat().st_size
    np.testing.assert_array_equal(
        load_subject(a, duration_s=0.5).emg, load_subject(b, duration_s=0.5).emg
    )


def test_ensure_subject_file_writes_only_when_missing_or_different(tmp_path):
    path = synthetic.ensure_subject_file(tmp_path, 4, **TINY)
    assert path == tmp_path / "s4.mat"
    with h5py.File(path, "r") as f:
        meta = json.loads(f.attrs[synthetic.SETTINGS_ATTRIBUTE])
    assert meta["settings"]["seed"] == synthetic.default_seed(4)
    stamp = path.stat().st_mtime_ns, path.stat().st_ino
    assert synthetic.ensure_subject_file(tmp_path, 4, **TINY) == path
    assert (path.stat().st_mtime_ns, path.stat().st_ino) == stamp  # not rewritten
    synthetic.ensure_subject_file(tmp_path, 4, dtype="float64", **TINY)
    assert (path.stat().st_mtime_ns, path.stat().st_ino) != stamp  # other storage: rewritten
    stamp = path.stat().st_mtime_ns, path.stat().st_ino
    synthetic.ensure_subject_file(tmp_path, 4, **{**TINY, "n_repetitions": 1})
    assert (path.stat().st_mtime_ns, path.stat().st_ino) != stamp  # other settings: rewritten
    assert load_subject(path, duration_s=0.5).n_segments == 2
    path.write_bytes(b"garbage")  # unreadable: rewritten
    synthetic.ensure_subject_file(tmp_path, 4, **TINY)
    assert load_subject(path, duration_s=0.5).n_segments == 4
    assert not list(tmp_path.glob(".*tmp"))  # no temporary files left behind
    other = synthetic.ensure_subject_file(tmp_path, 5, **TINY)
    assert not np.array_equal(
        load_subject(path, duration_s=0.5).emg[:1], load_subject(other, duration_s=0.5).emg[:1]
    )


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"n_gestures": 0}, "n_gestures"),
        ({"n_gestures": 66}, "n_gestures"),
        ({"n_repetitions": 6}, "n_repetitions"),
        ({"fs": -1.0}, "fs"),
        ({"rest_s": 0.1}, "rest_s"),
        ({"movement_s": 0.2}, "movement_s"),
        ({"repeat_gesture": 9}, "repeat_gesture"),
        ({"omit": [(9, 1)]}, "omit"),
        ({"noise_rms": -1.0}, "noise_rms"),
    ],
)
def test_bad_settings_raise_value_error_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name}="):
        synthetic.simulate_recording(1, **{**TINY, **kwargs})


def test_bad_seed_and_dtype(tmp_path):
    with pytest.raises(ValueError, match="seed=-1"):
        synthetic.simulate_recording(-1, **TINY)
    with pytest.raises(ValueError, match="dtype='int16'"):
        synthetic.write_subject_file(tmp_path / "x.mat", 1, dtype="int16", **TINY)
    with pytest.raises(TypeError):
        synthetic.simulate_recording(1, n_gestures=2, bogus=3)


def test_loading_with_default_duration_warns_nothing(synthetic_subject_file):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_subject(synthetic_subject_file)


def test_written_files_get_ordinary_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        path = synthetic.write_subject_file(tmp_path / "s1.mat", 1, **TINY)
    finally:
        os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o644  # readable by others, like any file the user writes
