"""The database loader against hand-made files (written in conftest, not by the simulator)."""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import TINY_FS, TINY_N, TINY_RUNS, tiny_value
from robustemg.data import (
    DatabaseError,
    DatabaseWarning,
    fingerprint,
    label_runs,
    load_database,
    load_subject,
)
from robustemg.data.matfile import mat_format


def expected_segment(start: int, n: int) -> np.ndarray:
    """Slow reference: grid g, sample k, row r, column c of the segment starting at ``start``."""
    out = np.empty((2, n, 8, 8), dtype=np.float32)
    for g in range(2):
        for k in range(n):
            for r in range(8):
                for c in range(8):
                    out[g, k, r, c] = tiny_value(g, start + k, r, c)
    return out


def test_v73_puts_matlab_emg_trc_at_grid_rc_extensors_first(tmp_path, tiny_recording, write_v73):
    path = write_v73(tmp_path / "s3.mat", tiny_recording)
    seg = load_subject(path, duration_s=0.2)
    assert seg.fs == TINY_FS and seg.subject == "s3" and seg.context_samples == 0
    assert seg.emg.dtype == np.float32 and seg.emg.shape == (4, 2, 20, 8, 8)
    np.testing.assert_array_equal(seg.gesture, [r[0] - 1 for r in TINY_RUNS])
    np.testing.assert_array_equal(seg.repetition, [r[1] for r in TINY_RUNS])
    for i, (_, _, start, _) in enumerate(TINY_RUNS):
        np.testing.assert_array_equal(seg.emg[i], expected_segment(start, 20))
    assert seg.skipped == ()


def test_v5_and_v73_give_identical_segments(tmp_path, tiny_recording, write_v73, write_v5):
    v73 = write_v73(tmp_path / "a.mat", tiny_recording)
    v5 = write_v5(tmp_path / "b.mat", tiny_recording)
    assert mat_format(v73) == "hdf5" and mat_format(v5) == "v5"
    for kwargs in ({"duration_s": 0.2}, {"duration_s": 0.3, "context_s": 0.1, "labels": "cue"}):
        a, b = load_subject(v73, **kwargs), load_subject(v5, **kwargs)
        np.testing.assert_array_equal(a.emg, b.emg)
        np.testing.assert_array_equal(a.gesture, b.gesture)
        np.testing.assert_array_equal(a.repetition, b.repetition)
        assert (a.fs, a.context_samples, a.skipped) == (b.fs, b.context_samples, b.skipped)


def test_format_is_read_from_content_not_extension(tmp_path, tiny_recording, write_v73, write_v5):
    v73 = write_v73(tmp_path / "x.dat", tiny_recording)
    v5 = write_v5(tmp_path / "y.mat", tiny_recording)
    disguised = tmp_path / "y.h5"
    os.rename(v5, disguised)
    np.testing.assert_array_equal(
        load_subject(v73, duration_s=0.2).emg, load_subject(disguised, duration_s=0.2).emg
    )


def test_context_is_read_from_the_file_and_cue_labels_shift_the_start(
    tmp_path, tiny_recording, write_v73
):
    path = write_v73(tmp_path / "s1.mat", tiny_recording)
    seg = load_subject(path, duration_s=0.2, context_s=0.05)
    assert seg.context_samples == 5 and seg.n_samples == 30 and seg.labelled_samples == 20
    for i, (_, _, start, _) in enumerate(TINY_RUNS):
        np.testing.assert_array_equal(seg.emg[i], expected_segment(start - 5, 30))
    cue = load_subject(path, duration_s=0.2, labels="cue")
    for i, (_, _, start, _) in enumerate(TINY_RUNS):
        np.testing.assert_array_equal(cue.emg[i], expected_segment(start - 5, 20))


def test_context_past_the_file_ends_is_reflect_padded_and_reported(
    tmp_path, tiny_recording, write_v73
):
    rec = tiny_recording
    # Move the first run to the very start and the last to the very end.
    for name in ("adjusted_class", "adjusted_repetition"):
        rec[name][:] = 0
    rec["adjusted_class"][0:30], rec["adjusted_repetition"][0:30] = 1, 1
    rec["adjusted_class"][TINY_N - 25 :], rec["adjusted_repetition"][TINY_N - 25 :] = 2, 1
    path = write_v73(tmp_path / "s1.mat", rec)
    with pytest.warns(DatabaseWarning, match="reflect-padded"):
        seg = load_subject(path, duration_s=0.2, context_s=0.1)
    ctx, n = 10, 40
    # Start: samples -10..-1 mirror samples 10..1 about sample 0 (numpy "reflect").
    whole = expected_segment(0, 30)
    np.testing.assert_array_equal(seg.emg[0, :, ctx:], whole)
    np.testing.assert_array_equal(seg.emg[0, :, :ctx], whole[:, ctx:0:-1])
    # End: the run starts at 375, the segment needs 365..405 but the file ends at 400.
    tail = expected_segment(365, 35)
    np.testing.assert_array_equal(seg.emg[1, :, :35], tail)
    np.testing.assert_array_equal(seg.emg[1, :, 35:n], tail[:, -2:-7:-1])
    assert sum("reflect-padded" in note for note in seg.skipped) == 2


def test_duplicates_keep_the_first_and_missing_pairs_are_reported(
    tmp_path, tiny_recording, write_v73
):
    rec = tiny_recording
    # Turn run 4 (class 2 rep 2) into a second class 1 rep 1: class 2 rep 2 goes missing.
    rec["adjusted_class"][300:330], rec["adjusted_repetition"][300:330] = 1, 1
    path = write_v73(tmp_path / "s1.mat", rec)
    with pytest.warns(DatabaseWarning) as record:
        seg = load_subject(path, duration_s=0.2)
    assert len(record) == 1
    np.testing.assert_array_equal(seg.gesture, [0, 0, 1])
    np.testing.assert_array_equal(seg.repetition, [1, 2, 1])
    np.testing.assert_array_equal(seg.emg[0], expected_segment(50, 20))  # the first occurrence
    assert len(seg.skipped) == 2
    assert any(
        re.search(r"class 1 repetition 1: 2 runs .*50:80, 300:330.*kept the first", n)
        for n in seg.skipped
    )
    assert any(re.search(r"class 2 repetition 2: missing", n) for n in seg.skipped)


def test_label_runs_matches_a_sample_by_sample_scan():
    rng = np.random.default_rng(3)
    cls = np.repeat(rng.integers(0, 4, 60), rng.integers(1, 6, 60))
    rep = np.where(cls > 0, np.repeat(rng.integers(1, 3, cls.size // 3 + 1), 3)[: cls.size], 0)
    runs, current = [], None
    for t, pair in enumerate(zip(cls.tolist(), rep.tolist(), strict=True)):
        if current is not None and pair != current[0]:
            runs.append((*current[0], current[1], t))
            current = None
        if current is None and pair[0] > 0:
            current = (pair, t)
    if current is not None:
        runs.append((*current[0], current[1], cls.size))
    got = label_runs(cls, rep)
    assert list(zip(got.label, got.repetition, got.start, got.stop, strict=True)) == runs


# --- bad input: every case raises DatabaseError naming the file ---------------------------------


def _bad_cases(tmp_path: Path, rec: dict, write_v73, write_v5) -> list[tuple[str, Path, dict]]:
    cases = []

    def variant(name: str, edit, writer=write_v73, **load):
        r = {k: v.copy() for k, v in rec.items()}
        edit(r)
        cases.append((name, writer(tmp_path / f"{name}.mat", r), {"duration_s": 0.2, **load}))

    variant("missing_variable", lambda r: r.pop("adjusted_repetition"))
    variant("missing_variable_v5", lambda r: r.pop("emg_flexors"), writer=write_v5)
    variant("wrong_shape", lambda r: r.update(emg_flexors=r["emg_flexors"][:, :, :7]))
    variant(
        "wrong_shape_v5",
        lambda r: r.update(emg_extensors=r["emg_extensors"][:, :7]),
        writer=write_v5,
    )
    variant("label_length", lambda r: r.update(adjusted_class=r["adjusted_class"][:-1]))
    variant("signal_lengths", lambda r: r.update(emg_flexors=r["emg_flexors"][:-1]))
    variant("class_out_of_range", lambda r: r["adjusted_class"].__setitem__(slice(50, 80), 70))
    variant(
        "repetition_out_of_range", lambda r: r["adjusted_repetition"].__setitem__(slice(50, 80), 6)
    )
    variant("fractional_label", lambda r: r["adjusted_class"].__setitem__(slice(50, 80), 1.5))
    variant("nan_in_segment", lambda r: r["emg_flexors"].__setitem__((60, 2, 3), np.nan))
    variant(
        "inf_in_segment_v5",
        lambda r: r["emg_extensors"].__setitem__((210, 0, 0), np.inf),
        writer=write_v5,
    )
    variant("short_segment", lambda r: None, duration_s=0.35)
    variant("no_movement", lambda r: r["adjusted_class"].__setitem__(slice(None), 0))
    variant("wrong_fs", lambda r: None, fs=2048.0)

    missing = tmp_path / "absent.mat"
    cases.append(("missing_file", missing, {}))
    text = tmp_path / "notes.mat"
    text.write_text("these are not the signals you are looking for\n" * 10)
    cases.append(("not_mat", text, {}))
    good = write_v73(tmp_path / "good.mat", rec)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.mat"
    truncated.write_bytes(data[: len(data) // 2])
    cases.append(("truncated_hdf5", truncated, {}))
    header_only = tmp_path / "header_only.mat"
    header_only.write_bytes(data[:600])
    cases.append(("truncated_after_header", header_only, {}))
    corrupt = tmp_path / "corrupt.mat"
    corrupt.write_bytes(data[:520] + b"\xff" * 200 + data[720:])
    cases.append(("corrupt_superblock", corrupt, {}))
    v5 = write_v5(tmp_path / "good5.mat", rec).read_bytes()
    truncated5 = tmp_path / "truncated5.mat"
    truncated5.write_bytes(v5[: len(v5) // 3])
    cases.append(("truncated_v5", truncated5, {}))
    return cases


def test_every_bad_input_raises_database_error_naming_the_file(
    tmp_path, tiny_recording, write_v73, write_v5
):
    cases = _bad_cases(tmp_path, tiny_recording, write_v73, write_v5)
    expected_words = {
        "missing_variable": "adjusted_repetition",
        "missing_variable_v5": "emg_flexors",
        "wrong_shape": "emg_flexors",
        "wrong_shape_v5": "emg_extensors",
        "label_length": "adjusted_class",
        "signal_lengths": "emg_flexors",
        "class_out_of_range": "0..65",
        "repetition_out_of_range": "0..5",
        "fractional_label": "integer",
        "nan_in_segment": "NaN or Inf",
        "inf_in_segment_v5": "NaN or Inf",
        "short_segment": "expected at least",
        "no_movement": "no labelled movement",
        "wrong_fs": "fs=2048",
        "missing_file": "not found",
        "not_mat": "not a MAT file",
        "truncated_hdf5": "HDF5",
        "truncated_after_header": "HDF5",
        "corrupt_superblock": "HDF5",
        "truncated_v5": "v5",
    }
    assert {name for name, _, _ in cases} == set(expected_words)
    for name, path, load in cases:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DatabaseWarning)
            with pytest.raises(DatabaseError) as info:
                load_subject(path, **load)
        message = str(info.value)
        assert path.name in message, (name, message)
        assert expected_words[name] in message, (name, message)


def test_bad_arguments_raise_value_error(tmp_path, tiny_recording, write_v73):
    path = write_v73(tmp_path / "s1.mat", tiny_recording)
    with pytest.raises(ValueError, match="labels='raw'"):
        load_subject(path, labels="raw")
    with pytest.raises(ValueError, match="duration_s=0"):
        load_subject(path, duration_s=0)
    with pytest.raises(ValueError, match="context_s=-1"):
        load_subject(path, context_s=-1)


def test_hdf5_reading_is_sliced_not_whole(tmp_path, tiny_recording, write_v73, monkeypatch):
    """Only segment samples are read from the signal datasets (never a full read)."""
    path = write_v73(tmp_path / "s1.mat", tiny_recording)
    reads = []
    original = h5py.Dataset.read_direct

    def spy(self, dest, source_sel=None, dest_sel=None):
        reads.append((self.name, dest.size))
        return original(self, dest, source_sel, dest_sel)

    monkeypatch.setattr(h5py.Dataset, "read_direct", spy)
    seg = load_subject(path, duration_s=0.2)
    emg_reads = [size for name, size in reads if name.startswith("/emg_")]
    assert len(emg_reads) == 2 * seg.n_segments
    assert max(emg_reads) == 20 * 64


def test_chunked_compressed_files_read_the_same(tmp_path, tiny_recording, write_v73):
    plain = write_v73(tmp_path / "plain.mat", tiny_recording)
    chunked = tmp_path / "chunked.mat"
    with h5py.File(plain, "r") as src, h5py.File(chunked, "w", userblock_size=512) as dst:
        for name, ds in src.items():
            chunks = (8, 8, 64) if ds.ndim == 3 else None
            dst.create_dataset(
                name, data=ds[()], chunks=chunks, compression="gzip" if chunks else None
            )
    chunked.write_bytes(plain.read_bytes()[:128] + chunked.read_bytes()[128:])
    np.testing.assert_array_equal(
        load_subject(plain, duration_s=0.2, context_s=0.03).emg,
        load_subject(chunked, duration_s=0.2, context_s=0.03).emg,
    )


def test_load_database_selects_excludes_and_names_missing_files(
    tmp_path, tiny_recording, write_v73
):
    for subject in (1, 2, 5):
        write_v73(tmp_path / f"s{subject}.mat", tiny_recording)
    (tmp_path / "notes.txt").write_text("ignored")
    db = load_database(tmp_path, duration_s=0.2)
    assert list(db) == [1, 2] and db[2].subject == "s2"
    assert list(load_database(tmp_path, exclude=(), duration_s=0.2)) == [1, 2, 5]
    assert list(load_database(tmp_path, subjects=[2, 5], duration_s=0.2)) == [2]
    with pytest.raises(DatabaseError, match=r"s3\.mat.*file not found.*\[3, 4\]"):
        load_database(tmp_path, subjects=[1, 3, 4])
    with pytest.raises(DatabaseError, match="database folder not found"):
        load_database(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatabaseError, match="no subject files"):
        load_database(empty)


def test_fingerprint_follows_content(tmp_path, tiny_recording, write_v73):
    a = write_v73(tmp_path / "a.mat", tiny_recording)
    b = tmp_path / "b.mat"
    b.write_bytes(a.read_bytes())
    assert fingerprint(a) == fingerprint(b)
    tiny_recording["emg_flexors"][100, 0, 0] += 1
    c = write_v73(tmp_path / "c.mat", tiny_recording)
    assert fingerprint(c) != fingerprint(a)
    big = tmp_path / "big.bin"
    big.write_bytes(bytes(5 << 20))
    first = fingerprint(big)
    assert first.startswith("quick:") and fingerprint(big) == first
    with big.open("r+b") as fh:  # change the last MiB
        fh.seek(-10, 2)
        fh.write(b"x")
    assert fingerprint(big) != first
    with pytest.raises(FileNotFoundError):
        fingerprint(tmp_path / "absent")


def test_folder_fingerprint_follows_its_files_not_where_it_lies(tmp_path):
    import hashlib

    def make(root):
        (root / "s1" / "train").mkdir(parents=True)
        (root / "s1" / "train" / "trial1.mat").write_bytes(b"one")
        (root / "s1" / "test.mat").write_bytes(b"two")
        (root / ".git").mkdir()
        (root / ".git" / "index").write_bytes(b"ignored")
        return root

    a, b = make(tmp_path / "a"), make(tmp_path / "b")
    (b / "s1" / "late.mat.part").write_bytes(b"unfinished download")  # left out
    assert fingerprint(a) == fingerprint(b) and fingerprint(a).startswith("tree:")
    # Hand-computed: relative path, NUL, the file's own fingerprint, newline, in sorted order.
    expected = hashlib.sha256(
        "".join(f"{rel}\0{fingerprint(a / rel)}\n" for rel in ("s1/test.mat", "s1/train/trial1.mat")).encode()
    ).hexdigest()[:16]
    assert fingerprint(a) == f"tree:{expected}"
    (b / "s1" / "test.mat").write_bytes(b"TWO")
    assert fingerprint(b) != fingerprint(a)
    (b / "s1" / "test.mat").rename(b / "s1" / "moved.mat")  # same bytes under another name
    (b / "s1" / "moved.mat").write_bytes(b"two")
    assert fingerprint(b) != fingerprint(a)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="holds no files"):
        fingerprint(empty)


def test_large_chunks_get_a_chunk_cache_and_read_the_same(tmp_path, write_v73):
    """Chunks over 1 MiB (HDF5's default cache) make the loader reopen with a larger cache."""
    rng = np.random.default_rng(0)
    n = 2400
    rec = {name: rng.standard_normal((n, 8, 8)) for name in ("emg_extensors", "emg_flexors")}
    cls, rep = np.zeros((n, 1)), np.zeros((n, 1))
    for k, start in enumerate(range(100, 2300, 300)):
        cls[start : start + 150], rep[start : start + 150] = 1 + k // 2, 1 + k % 2
    rec.update({"adjusted_class": cls, "adjusted_repetition": rep, "fs": np.array([[TINY_FS]])})
    plain = tmp_path / "plain.mat"
    with h5py.File(plain, "w") as f:
        for name, value in rec.items():
            f.create_dataset(name, data=value.T)  # MATLAB [N, 8, 8] -> h5py (8, 8, N)
    chunked = tmp_path / "chunked.mat"
    with h5py.File(chunked, "w") as f:
        for name, value in rec.items():
            chunks = (8, 8, 1200) if value.ndim == 3 else None  # 600 KiB per grid, 1.2 MiB in all
            f.create_dataset(
                name, data=value.T, chunks=chunks, compression="gzip" if chunks else None
            )
    a = load_subject(plain, duration_s=1.0, context_s=0.2)
    b = load_subject(chunked, duration_s=1.0, context_s=0.2)
    assert a.n_segments == 8 and a.skipped == ()
    np.testing.assert_array_equal(a.emg, b.emg)
    np.testing.assert_array_equal(a.emg[0, 1], rec["emg_flexors"][80:220].astype(np.float32))


def test_read_labels_returns_the_file_vectors_in_both_formats(tmp_path, tiny_recording, write_v73, write_v5):
    from robustemg.data.loader import read_labels

    for writer, name in ((write_v73, "a.mat"), (write_v5, "b.mat")):
        labels = read_labels(writer(tmp_path / name, tiny_recording))
        assert set(labels) == {"class", "repetition", "adjusted_class", "adjusted_repetition"}
        for key, values in labels.items():
            np.testing.assert_array_equal(values, np.asarray(tiny_recording[key]).reshape(-1))
            assert values.dtype == np.int64
    bad = dict(tiny_recording, adjusted_class=np.asarray(tiny_recording["adjusted_class"]) + 100)
    with pytest.raises(DatabaseError, match="adjusted_class"):
        read_labels(write_v73(tmp_path / "c.mat", bad), names=["adjusted_class"])


def test_open_subject_reads_any_subset_as_load_subject_does(
    tmp_path, tiny_recording, write_v73, write_v5
):
    from robustemg.data import open_subject

    for writer, name in ((write_v73, "a.mat"), (write_v5, "b.mat")):
        path = writer(tmp_path / name, tiny_recording)
        whole = load_subject(path, duration_s=0.2, context_s=0.05)
        with open_subject(path, duration_s=0.2, context_s=0.05) as reader:
            table = reader.table
            assert (table.n_segments, table.n_samples, table.context_samples) == (4, 30, 5)
            assert (table.fs, table.subject, table.skipped) == (
                whole.fs,
                whole.subject,
                whole.skipped,
            )
            np.testing.assert_array_equal(table.gesture, whole.gesture)
            np.testing.assert_array_equal(table.repetition, whole.repetition)
            np.testing.assert_array_equal(table.first, [start - 5 for _, _, start, _ in TINY_RUNS])
            assert reader.n_file_samples == TINY_N
            buffer = np.empty((2, 2, 30, 8, 8), dtype=np.float32)
            assert reader.read([3, 1], out=buffer) is buffer
            np.testing.assert_array_equal(buffer, whole.emg[[3, 1]])
            assert reader.read([]).shape == (0, 2, 30, 8, 8)
            with pytest.raises(
                ValueError, match=r"index: expected positions in 0\.\.3, got 0\.\.4"
            ):
                reader.read([0, 4])
            with pytest.raises(ValueError, match=r"out: expected float32 \(1, 2, 30, 8, 8\)"):
                reader.read([0], out=buffer)
