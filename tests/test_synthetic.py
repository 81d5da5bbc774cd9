"""The synthetic subject: file format round trip, determinism, protocol and physiology checks."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.signal

from conftest import SMALL_SYNTHETIC
from robustemg.data import DatabaseWarning, load_subject, open_subject
from robustemg.data.derivation import differentiate
from robustemg.data.matfile import mat_format
from robustemg.simulation import synthetic
from robustemg.simulation.realism import (
    contact_problems,
    flexemg_folder,
    neighbour_correlations,
    read_flexemg,
)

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


# --- the differential recording and the contacts behind it -------------------------------


def test_differential_file_reads_back_exactly_the_derived_contacts(tmp_path):
    mono_path = synthetic.write_subject_file(tmp_path / "m.mat", 3, recording="monopolar", **TINY)
    diff_path = synthetic.write_subject_file(tmp_path / "d.mat", 3, **TINY)  # the default
    mono = load_subject(mono_path, duration_s=0.5, context_s=0.1)
    diff = load_subject(diff_path, duration_s=0.5, context_s=0.1)
    np.testing.assert_array_equal(diff.emg, differentiate(mono.emg))
    assert not np.array_equal(diff.emg, mono.emg)
    with h5py.File(diff_path, "r") as f:
        meta = json.loads(f.attrs[synthetic.SETTINGS_ATTRIBUTE])
    assert meta["settings"]["recording"] == "differential"
    assert meta["version"] == synthetic.SIMULATOR_VERSION


def test_monopolar_contacts_are_the_monopolar_recording_anywhere(tmp_path):
    whole = synthetic.simulate_recording(3, recording="monopolar", **TINY)
    grids = np.stack([whole["emg_extensors"], whole["emg_flexors"]])  # (g, 8c, 8r, N)
    n = whole["class"].shape[1]
    for start, stop in ((0, n), (10, 700), (600, 601), (n - 300, n)):  # across block edges
        part = synthetic.monopolar_contacts(3, start, stop, **TINY)
        assert part.shape == (2, stop - start, 8, 8) and part.dtype == np.float32
        np.testing.assert_array_equal(part, grids[..., start:stop].transpose(0, 3, 2, 1))
    with pytest.raises(ValueError, match="start=0, stop=0"):
        synthetic.monopolar_contacts(3, 0, 0, **TINY)


def test_monopolar_segments_differentiate_to_the_loaders_segments(tmp_path):
    path = synthetic.write_subject_file(tmp_path / "d.mat", 4, **TINY)
    # Context past the recording's ends: the loader reflects there, so must the contacts.
    with open_subject(path, duration_s=0.5, context_s=0.7) as reader:
        table = reader.table
        loaded = reader.read(np.arange(table.n_segments))
        n_file = reader.n_file_samples
    assert table.first.min() < 0 and table.first.max() + table.n_samples > n_file
    contacts = synthetic.monopolar_segments(4, table.first, table.n_samples, **TINY)
    np.testing.assert_array_equal(differentiate(contacts), loaded)


def test_recording_settings_are_validated():
    with pytest.raises(ValueError, match="^recording='bipolar'"):
        synthetic.simulate_recording(1, recording="bipolar", **TINY)
    with pytest.raises(ValueError, match="^channel_order='snake'"):
        synthetic.simulate_recording(1, channel_order="snake", **TINY)
    with pytest.raises(ValueError, match="^volume_conductor='x'"):
        synthetic.simulate_recording(1, volume_conductor="x", **TINY)


def _database_like_file(path):
    """A subject file in the database's layout that the simulator did not write."""
    with h5py.File(path, "w") as f:
        f.create_dataset("emg_extensors", data=np.ones((8, 8, 10)))


@pytest.mark.parametrize("content", ["database", "garbage", "foreign-generator"])
def test_a_file_the_simulator_did_not_write_is_never_overwritten(tmp_path, content):
    path = tmp_path / "s1.mat"
    if content == "database":
        _database_like_file(path)
    elif content == "garbage":
        path.write_bytes(b"garbage")
    else:
        _database_like_file(path)
        with h5py.File(path, "r+") as f:
            f.attrs[synthetic.SETTINGS_ATTRIBUTE] = json.dumps({"generator": "someone.else"})
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match=r"s1\.mat: exists and was not written by the simulator"):
        synthetic.ensure_subject_file(tmp_path, 1, **TINY)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s1.mat"]  # no temporary left


def test_older_simulator_version_is_rewritten(tmp_path):
    path = synthetic.ensure_subject_file(tmp_path, 1, **TINY)
    with h5py.File(path, "r+") as f:
        meta = json.loads(f.attrs[synthetic.SETTINGS_ATTRIBUTE])
        meta["version"] = synthetic.SIMULATOR_VERSION - 1
        f.attrs[synthetic.SETTINGS_ATTRIBUTE] = json.dumps(meta, sort_keys=True)
    mtime = os.stat(path).st_mtime_ns
    synthetic.ensure_subject_file(tmp_path, 1, **TINY)
    assert os.stat(path).st_mtime_ns != mtime
    with h5py.File(path, "r") as f:
        assert (
            json.loads(f.attrs[synthetic.SETTINGS_ATTRIBUTE])["version"]
            == synthetic.SIMULATOR_VERSION
        )


def test_differential_channels_decorrelate_along_the_channel_index():
    """The check a user can run on real files: the derivation's direction shows in the correlations."""
    rec = synthetic.simulate_recording(
        2, n_gestures=3, n_repetitions=2, fs=1024.0, movement_s=1.5, rest_s=0.5
    )
    cls = rec["adjusted_class"][0]
    moving = np.flatnonzero(cls > 0)
    emg = rec["emg_extensors"][..., moving].transpose(2, 1, 0)[None]  # (1, t, 8r, 8c)
    corr = neighbour_correlations(emg, 1024.0, offsets=((1, 0), (0, 1)))
    # Column-major: [r, c] and [r + 1, c] share a contact with opposite signs.
    assert corr[(1, 0)] < corr[(0, 1)] - 0.1


# --- the spatial statistic and the real array -------------------------------------------


def test_neighbour_correlation_of_a_field_with_known_correlation():
    # A Gauss-Markov field down the rows: corr(r, r + d) = rho**d; columns independent.
    rng = np.random.default_rng(0)
    rho, n = 0.8, 40_000
    x = np.empty((2, n, 8, 8))
    x[:, :, 0] = rng.standard_normal((2, n, 8))
    for r in range(1, 8):
        x[:, :, r] = rho * x[:, :, r - 1] + np.sqrt(1 - rho**2) * rng.standard_normal((2, n, 8))
    corr = neighbour_correlations(x, 1000.0)  # band-passed: the same filter on every channel
    assert corr[(1, 0)] == pytest.approx(rho, abs=0.01)
    assert corr[(2, 0)] == pytest.approx(rho**2, abs=0.01)
    assert abs(corr[(0, 1)]) < 0.01 and abs(corr[(0, 2)]) < 0.01
    # Electrodes left out drop their pairs: one valid column has no (0, 1) neighbour.
    valid = np.zeros((8, 8), dtype=bool)
    valid[:, 3] = True
    sub = neighbour_correlations(x, 1000.0, valid=valid, band=None)
    assert np.isnan(sub[(0, 1)]) and sub[(1, 0)] == pytest.approx(rho, abs=0.015)


REAL = flexemg_folder(Path(__file__).resolve().parents[1])
needs_real = pytest.mark.skipif(
    not REAL.is_dir(), reason=f"real recordings not found at {REAL} (<repo>/../shared/real/flexemg)"
)


@pytest.fixture(scope="module")
def real_array():
    return read_flexemg(REAL)


@pytest.mark.slow  # reads the real recordings
@needs_real
def test_real_contact_problems_are_found(real_array):
    bad = contact_problems(real_array.raw, 1000.0)
    # Channels 23 and 24 (1-based) drift in almost every trial.
    assert {22, 23} <= set(bad) and len(bad) <= 6


@pytest.mark.slow  # reads the real recordings
@needs_real
def test_calibrated_contacts_match_the_real_arrays_neighbour_correlations(real_array):
    bad = contact_problems(real_array.raw, 1000.0)
    move, _ = real_array.gesture_periods()
    valid = ~np.isin(real_array.arraymap, list(bad))
    # The real array's 4-electrode axis against the simulator's rows (along the fibres).
    real = neighbour_correlations(move.transpose(0, 1, 3, 2), 1000.0, valid=valid.T)
    rec = synthetic.simulate_recording(
        0, n_gestures=8, n_repetitions=2, recording="monopolar", fs=2048.0
    )
    moving = np.flatnonzero(rec["adjusted_class"][0] > 0)
    grids = [rec[name][..., moving].transpose(2, 1, 0) for name in ("emg_extensors", "emg_flexors")]
    sim = neighbour_correlations(np.stack(grids), 2048.0)  # (2, t, 8r, 8c)
    for offset in ((1, 0), (2, 0), (0, 1), (0, 2)):
        assert sim[offset] == pytest.approx(real[offset], abs=0.05), offset
