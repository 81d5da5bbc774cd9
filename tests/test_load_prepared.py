"""The fused, chunked load-and-prepare against the two-step path it replaces.

``load_prepared_subject(path, ...)`` must give exactly ``prepare_subject(load_subject(path,
...), ...)`` (which test_preprocess checks against a slow per-channel reference), on
files written here in the database format, v7.3 and v5, with duplicates, missing pairs
and context past both ends of the recording.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from reference import prepare_subject
from robustemg.data import DatabaseError, DatabaseWarning, SubjectReader, load_subject
from robustemg.preprocessing.prepare import PreparedSubject, bandpass, load_prepared_subject

FS = 1024.0
BAND = {"low_hz": 10.0, "high_hz": 400.0}
LOAD = {"duration_s": 0.25, "context_s": 0.05}  # 256 labelled + 2 x 51 context samples
RUN, REST = 300, 60


def recording(seed: int = 0) -> dict[str, np.ndarray]:
    """3 gestures x 5 repetitions of random 'EMG' in MATLAB layout (emg [t, r, c], labels [N, 1]).

    The first run starts 10 samples into the file and the last ends with it (their
    context is reflect-padded); class 3 repetition 4 is replaced by a second class 2
    repetition 3 (a duplicate and a missing pair).
    """
    rng = np.random.default_rng(seed)
    n = 10 + 15 * RUN + 14 * REST
    scale = rng.uniform(0.5, 3.0, (1, 8, 8))
    out = {
        name: rng.standard_normal((n, 8, 8)) * scale + rng.uniform(-1, 1, (1, 8, 8))
        for name in ("emg_extensors", "emg_flexors")
    }
    cls, rep = np.zeros((n, 1)), np.zeros((n, 1))
    for k in range(15):
        start = 10 + k * (RUN + REST)
        label, repetition = 1 + k // 5, 1 + k % 5
        if (label, repetition) == (3, 4):
            label, repetition = 2, 3
        cls[start : start + RUN], rep[start : start + RUN] = label, repetition
    out.update({"adjusted_class": cls, "adjusted_repetition": rep, "fs": np.array([[FS]])})
    # Cue labels lead the adjusted ones by 7 samples: only the first cue segment is padded.
    out.update({"class": np.roll(cls, -7, axis=0), "repetition": np.roll(rep, -7, axis=0)})
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """The recording as a v7.3 (written the way MATLAB stores it) and a v5 file."""
    from conftest import _write_v5, _write_v73

    folder = tmp_path_factory.mktemp("fused")
    rec = recording()
    return {"v73": _write_v73(folder / "s2.mat", rec), "v5": _write_v5(folder / "s3.mat", rec)}


def two_step(path: Path, **kwargs) -> tuple[PreparedSubject, list[str]]:
    """The reference: load everything, then prepare; and the DatabaseWarnings issued."""
    load = {
        k: kwargs.pop(k)
        for k in ("duration_s", "context_s", "labels", "fs", "subject")
        if k in kwargs
    }
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        prepared = prepare_subject(load_subject(path, **load), **kwargs)
    return prepared, [str(w.message) for w in caught if w.category is DatabaseWarning]


def fused(path: Path, **kwargs) -> tuple[PreparedSubject, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        prepared = load_prepared_subject(path, **kwargs)
    return prepared, [str(w.message) for w in caught if w.category is DatabaseWarning]


def assert_identical(got: PreparedSubject, expected: PreparedSubject) -> None:
    """Every array bit for bit, every scalar and note equal."""
    for name in ("train", "test"):
        a, b = getattr(got, name), getattr(expected, name)
        assert a.emg.dtype == np.float32 and a.emg.flags.c_contiguous
        np.testing.assert_array_equal(a.emg, b.emg, err_msg=name)
        np.testing.assert_array_equal(a.gesture, b.gesture, err_msg=name)
        np.testing.assert_array_equal(a.repetition, b.repetition, err_msg=name)
        assert a.gesture.dtype == b.gesture.dtype and a.repetition.dtype == b.repetition.dtype
        assert (a.fs, a.subject, a.context_samples, a.skipped) == (
            b.fs,
            b.subject,
            b.context_samples,
            b.skipped,
        )
    np.testing.assert_array_equal(got.mean, expected.mean)
    np.testing.assert_array_equal(got.std, expected.std)
    assert got.mean.dtype == expected.mean.dtype == np.float32
    assert (got.low_hz, got.high_hz, got.order) == (
        expected.low_hz,
        expected.high_hz,
        expected.order,
    )


@pytest.mark.parametrize("fmt", ["v73", "v5"])
@pytest.mark.parametrize(
    "settings",
    [
        {"chunk_segments": 4},
        {"chunk_segments": 1, "labels": "cue", "subject": "named"},
        {"chunk_segments": 100, "train_repetitions": (1, 2), "test_repetitions": (4,)},
        {"chunk_segments": 3, "test_repetitions": (), "order": 2, "context_s": 0.0},
    ],
    ids=["default-split", "cue-one-per-chunk", "reps-3-5-unused", "no-test-no-context"],
)
def test_fused_path_equals_load_then_prepare(files, fmt, settings):
    kwargs = {**LOAD, **BAND, **settings}
    chunk = kwargs.pop("chunk_segments")
    expected, expected_warnings = two_step(files[fmt], **kwargs)
    got, got_warnings = fused(files[fmt], chunk_segments=chunk, **kwargs)
    assert_identical(got, expected)
    assert got_warnings == expected_warnings and len(got_warnings) == 1
    # The notes the file calls for: the duplicate, the missing pair, context past both ends.
    notes = got.train.skipped
    assert any("class 2 repetition 3: 2 runs" in n for n in notes)
    assert any("class 3 repetition 4: missing" in n for n in notes)
    padded = sum("reflect-padded" in n for n in notes)
    assert padded == (0 if kwargs["context_s"] == 0 else 2 if kwargs.get("labels") != "cue" else 1)


def test_v5_and_v73_give_the_same_prepared_subject(files):
    assert_identical(
        fused(files["v5"], **LOAD, **BAND, subject="x")[0],
        fused(files["v73"], **LOAD, **BAND, subject="x")[0],
    )


def test_reads_each_wanted_segment_once_in_file_order_a_chunk_at_a_time(files, monkeypatch):
    """Only the two splits' segments are read, in file order, at most chunk_segments per read."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatabaseWarning)
        repetition = load_subject(files["v73"], **LOAD).repetition
    calls = []
    original = SubjectReader.read

    def spy(self, index, *, out=None):
        calls.append(np.asarray(index).copy())
        return original(self, index, out=out)

    monkeypatch.setattr(SubjectReader, "read", spy)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatabaseWarning)
        load_prepared_subject(
            files["v73"],
            **LOAD,
            **BAND,
            chunk_segments=4,
            train_repetitions=(1, 3),
            test_repetitions=(5,),
        )
    read = np.concatenate(calls)
    np.testing.assert_array_equal(read, np.flatnonzero(np.isin(repetition, (1, 3, 5))))
    assert max(len(c) for c in calls) == 4


def test_bad_arguments_are_refused_before_reading_and_file_errors_match_load_subject(
    tmp_path, files, monkeypatch
):
    absent = tmp_path / "absent.mat"
    with pytest.raises(ValueError, match="expected disjoint"):
        load_prepared_subject(absent, train_repetitions=(1, 2), test_repetitions=(2,))
    with pytest.raises(ValueError, match="chunk_segments=0"):
        load_prepared_subject(absent, chunk_segments=0)
    with pytest.raises(DatabaseError, match="absent.mat: file not found"):
        load_prepared_subject(absent)

    def refuse(self, index, *, out=None):
        raise AssertionError("signal read before the arguments were checked")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatabaseWarning)
        with monkeypatch.context() as m:
            m.setattr(SubjectReader, "read", refuse)
            with pytest.raises(ValueError, match="Nyquist frequency fs/2 = 512 Hz"):
                load_prepared_subject(files["v73"], **LOAD, high_hz=600.0)
            with pytest.raises(
                ValueError, match=r"train_repetitions=\(7,\).*present: \[1, 2, 3, 4, 5\]"
            ):
                load_prepared_subject(files["v73"], **LOAD, **BAND, train_repetitions=(7,))
        with pytest.raises(ValueError, match="fs=2048"):
            load_prepared_subject(files["v73"], **LOAD, **BAND, fs=2048.0)

    from conftest import _write_v73

    rec = recording()
    rec["emg_flexors"][10 + 2 * (RUN + REST) + 5, 1, 1] = np.nan  # class 1 repetition 3
    bad = _write_v73(tmp_path / "s9.mat", rec)
    message = "s9.mat: variable 'emg_flexors': NaN or Inf .*class 1 repetition 3"
    for call in (
        lambda: load_subject(bad, **LOAD),
        lambda: load_prepared_subject(bad, **LOAD, **BAND),
    ):
        with warnings.catch_warnings():
            warnings.simplefilter("error", DatabaseWarning)  # a failed load warns about nothing
            with pytest.raises(DatabaseError, match=message):
                call()


def test_bandpass_writes_into_out_and_checks_it():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((3, 2, 200, 8, 8)).astype(np.float32)
    expected = bandpass(x, FS, crop_samples=20, **BAND)
    rows = np.full((5, 2, 160, 8, 8), np.nan, dtype=np.float32)
    got = bandpass(x, FS, crop_samples=20, out=rows[1:4], **BAND)
    assert got is not None and np.shares_memory(got, rows)
    np.testing.assert_array_equal(rows[1:4], expected)
    assert np.isnan(rows[0]).all() and np.isnan(rows[4]).all()
    with pytest.raises(
        ValueError, match=r"out: expected a C-contiguous float32 array of shape \(3, 2, 160, 8, 8\)"
    ):
        bandpass(x, FS, crop_samples=20, out=rows[:3, :, :150], **BAND)
    with pytest.raises(ValueError, match="not C-contiguous"):
        bandpass(x, FS, crop_samples=20, out=rows[::2][:3].copy()[:, :, ::-1], **BAND)
    with pytest.raises(ValueError, match="float64"):
        bandpass(x, FS, crop_samples=20, out=np.empty((3, 2, 160, 8, 8)), **BAND)
