"""Preprocessing against scipy (filter gains) and slow per-channel references (no leakage)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from reference import prepare_subject
from robustemg.data import Segments
from robustemg.preprocessing import prepare as preprocess
from robustemg.preprocessing.prepare import (
    apply_zscore,
    bandpass,
    bandpass_sos,
    fit_zscore,
    rectify,
)

FS = 2048.0


def random_segments(seed: int = 0, *, context: int = 40, n_labelled: int = 300) -> Segments:
    """2 gestures x 5 repetitions of random 'EMG' with per-channel offsets and scales."""
    rng = np.random.default_rng(seed)
    n = n_labelled + 2 * context
    scale = rng.uniform(0.5, 3.0, (1, 2, 1, 8, 8))
    offset = rng.uniform(-1.0, 1.0, (1, 2, 1, 8, 8))
    emg = (rng.standard_normal((10, 2, n, 8, 8)) * scale + offset).astype(np.float32)
    return Segments(
        emg=emg,
        gesture=np.repeat([0, 1], 5),
        repetition=np.tile([1, 2, 3, 4, 5], 2),
        fs=FS,
        subject="random",
        context_samples=context,
    )


def reference_prepare(seg: Segments, train_reps=(1, 3, 4), test_reps=(2, 5)):
    """Slow reference: every channel of every segment filtered on its own, statistics by loops."""
    sos = scipy.signal.butter(4, [10.0, 500.0], btype="band", fs=seg.fs, output="sos")
    c = seg.context_samples
    filtered = np.empty((seg.n_segments, seg.n_grids, seg.labelled_samples, 8, 8))
    for i in range(seg.n_segments):
        for g in range(seg.n_grids):
            for r in range(8):
                for col in range(8):
                    y = scipy.signal.sosfiltfilt(sos, seg.emg[i, g, :, r, col].astype(np.float64))
                    filtered[i, g, :, r, col] = y[c : seg.n_samples - c]
    train = np.isin(seg.repetition, train_reps)
    test = np.isin(seg.repetition, test_reps)
    mean, std = np.empty((seg.n_grids, 8, 8)), np.empty((seg.n_grids, 8, 8))
    for g in range(seg.n_grids):
        for r in range(8):
            for col in range(8):
                values = filtered[train, g, :, r, col].ravel()
                mean[g, r, col], std[g, r, col] = values.mean(), values.std()
    z = np.abs((filtered - mean[None, :, None]) / std[None, :, None])
    return z[train], z[test], mean, std


@pytest.mark.parametrize("freq_hz", [5.0, 100.0, 700.0])
def test_filter_gain_matches_sosfreqz_squared_and_phase_is_zero(freq_hz):
    """sosfiltfilt applies the filter twice, forward and backward: gain |H(f)|^2, no phase shift."""
    n, crop = 4 * int(FS), int(FS // 2)
    t = np.arange(n) / FS
    phases = np.linspace(0, np.pi, 64).reshape(8, 8)
    x = np.sin(2 * np.pi * freq_hz * t[:, None, None] + phases)[None]  # (1, n, 8, 8)
    y = bandpass(x, FS, crop_samples=crop)  # the 0.5 s at each end hold the edge transients
    tc = t[crop : n - crop]
    design = np.stack([np.sin(2 * np.pi * freq_hz * tc), np.cos(2 * np.pi * freq_hz * tc)], axis=1)
    coef, *_ = np.linalg.lstsq(design, y[0].reshape(tc.size, 64).astype(np.float64), rcond=None)
    gain = np.hypot(coef[0], coef[1])
    phase = np.arctan2(coef[1], coef[0])
    _, h = scipy.signal.sosfreqz(
        scipy.signal.butter(4, [10, 500], btype="band", fs=FS, output="sos"), worN=[freq_hz], fs=FS
    )
    expected = np.abs(h[0]) ** 2
    np.testing.assert_allclose(gain, expected, rtol=1e-3, atol=1e-6)
    if expected > 1e-3:
        np.testing.assert_allclose(np.angle(np.exp(1j * (phase - phases.ravel()))), 0.0, atol=2e-3)
    assert (gain[0] > 0.99) == (freq_hz == 100.0)


def test_bandpass_equals_a_per_channel_loop_for_any_layout_and_block_size(monkeypatch):
    seg = random_segments(1)
    sos = bandpass_sos(FS)
    expected = np.empty_like(seg.emg[:, :, 40:-40], dtype=np.float64)
    for i in range(seg.n_segments):
        for g in range(2):
            for r in range(8):
                for c in range(8):
                    expected[i, g, :, r, c] = scipy.signal.sosfiltfilt(
                        sos, seg.emg[i, g, :, r, c].astype(np.float64)
                    )[40:-40]
    monkeypatch.setattr(preprocess, "_BLOCK_VALUES", 3 * seg.n_samples * 64)  # several blocks
    got = bandpass(seg.emg, FS, crop_samples=40)
    assert got.dtype == np.float32 and got.flags.c_contiguous and got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    chunk = bandpass(seg.emg[3], FS, crop_samples=40)  # a streaming chunk (n_grids, n_times, 8, 8)
    np.testing.assert_allclose(chunk, expected[3], rtol=1e-5, atol=1e-5)


def test_prepare_subject_matches_the_slow_reference():
    seg = random_segments(2)
    prepared = prepare_subject(seg)
    train, test, mean, std = reference_prepare(seg)
    np.testing.assert_allclose(prepared.mean, mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(prepared.std, std, rtol=1e-5)
    np.testing.assert_allclose(prepared.train.emg, train, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(prepared.test.emg, test, rtol=1e-4, atol=1e-4)
    for part, reps in ((prepared.train, {1, 3, 4}), (prepared.test, {2, 5})):
        assert part.emg.dtype == np.float32 and part.emg.flags.c_contiguous
        assert part.context_samples == 0 and part.n_samples == seg.labelled_samples
        assert set(part.repetition.tolist()) == reps and (part.emg >= 0).all()
    assert prepared.mean.dtype == prepared.std.dtype == np.float32
    assert prepared.mean.shape == prepared.std.shape == (2, 8, 8)


def test_zscore_statistics_ignore_the_test_repetitions():
    seg = random_segments(3)
    base = prepare_subject(seg)
    emg = seg.emg.copy()
    test = np.isin(seg.repetition, (2, 5))
    emg[test] = emg[test] * 100.0 + 7.0  # wildly different test data
    changed = prepare_subject(seg.with_emg(emg))
    np.testing.assert_array_equal(changed.mean, base.mean)
    np.testing.assert_array_equal(changed.std, base.std)
    np.testing.assert_array_equal(changed.train.emg, base.train.emg)
    assert not np.allclose(changed.test.emg, base.test.emg)
    # ...and they follow the training repetitions.
    other = prepare_subject(seg, train_repetitions=(1, 2), test_repetitions=(3,))
    assert not np.allclose(other.std, base.std)


def test_band_above_nyquist_and_bad_splits_raise():
    seg = random_segments(4)
    low_rate = Segments(
        seg.emg, seg.gesture, seg.repetition, fs=1000.0, subject="x", context_samples=40
    )
    with pytest.raises(ValueError, match=r"10-500 Hz at fs=1000 Hz"):
        prepare_subject(low_rate)
    assert prepare_subject(low_rate, high_hz=450.0).train.n_segments == 6
    with pytest.raises(ValueError, match="disjoint"):
        prepare_subject(seg, train_repetitions=(1, 2), test_repetitions=(2, 5))
    with pytest.raises(ValueError, match=r"train_repetitions=\(7,\)"):
        prepare_subject(seg, train_repetitions=(7,))
    with pytest.raises(ValueError, match="low_hz"):
        bandpass_sos(FS, low_hz=0.0)


def test_empty_test_split_is_allowed():
    prepared = prepare_subject(random_segments(5), test_repetitions=())
    assert prepared.test.n_segments == 0 and prepared.test.emg.shape[1:] == (2, 300, 8, 8)


def test_flat_channel_warns_and_stays_zero():
    seg = random_segments(6, context=0)
    emg = seg.emg.copy()
    emg[:, 1, :, 2, 5] = 0.0
    with pytest.warns(RuntimeWarning, match=r"flat channel.*\(1, 2, 5\)"):
        prepared = prepare_subject(seg.with_emg(emg))
    assert prepared.std[1, 2, 5] == 1.0
    assert np.isfinite(prepared.train.emg).all() and not prepared.test.emg[:, 1, :, 2, 5].any()


def test_pieces_work_on_streaming_chunks():
    rng = np.random.default_rng(7)
    chunk = rng.standard_normal((2, 20, 8, 8)).astype(np.float32)  # (n_grids, step, 8, 8)
    mean = rng.standard_normal((2, 8, 8)).astype(np.float32)
    std = rng.uniform(0.5, 2, (2, 8, 8)).astype(np.float32)
    z = apply_zscore(chunk, mean, std)
    for g in range(2):
        np.testing.assert_allclose(z[g], (chunk[g] - mean[g]) / std[g], rtol=1e-6)
    np.testing.assert_array_equal(rectify(z), np.abs(z))
    m, s = fit_zscore(chunk)
    np.testing.assert_allclose(m, chunk.mean(axis=1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s, chunk.std(axis=1), rtol=1e-5)
    with pytest.raises(ValueError, match=r"mean \(3, 8, 8\)"):
        apply_zscore(chunk, np.zeros((3, 8, 8)), np.ones((3, 8, 8)))


# ----------------------------------------------------------------------------- mains notch


def test_notch_sections_sit_on_every_harmonic_below_nyquist():
    sos = preprocess.notch_sos(1000.0, 60.0, q=30.0)
    assert sos.shape == (8, 6)  # 60, 120, ..., 480 Hz
    freqs = [60.0 * k for k in range(1, 9)]
    _, h = scipy.signal.sosfreqz(sos, worN=freqs + [90.0, 330.0], fs=1000.0)
    assert np.abs(h[:8]).max() < 1e-6  # a zero on each harmonic
    assert np.abs(h[8:]).min() > 0.95  # between harmonics the gain stays near 1
    # Each section is scipy's iirnotch at its harmonic with the same Q.
    b, a = scipy.signal.iirnotch(180.0, 30.0, fs=1000.0)
    np.testing.assert_allclose(sos[2], np.concatenate([b, a]))
    assert preprocess.notch_sos(1000.0, 50.0).shape == (9, 6)  # 50..450
    with pytest.raises(ValueError, match="Nyquist"):
        preprocess.notch_sos(1000.0, 600.0)


def test_bandpass_with_notch_removes_mains_keeps_the_rest_and_stays_zero_phase():
    fs, n, crop = 1000.0, 4000, 1000
    t = np.arange(n) / fs
    phases = np.linspace(0, np.pi, 64).reshape(16, 4)
    signal = np.sin(2 * np.pi * 100.0 * t[:, None, None] + phases)
    mains = 2.0 * np.sin(2 * np.pi * 60.0 * t)[:, None, None] + np.sin(2 * np.pi * 180.0 * t)[:, None, None]
    x = (signal + mains)[None]  # (1, n, 16, 4): any electrode array
    got = bandpass(x, fs, high_hz=450.0, notch_hz=60.0, crop_samples=crop)
    plain = bandpass(signal[None], fs, high_hz=450.0, crop_samples=crop)
    tc = t[crop : n - crop]
    for f in (60.0, 180.0):
        design = np.stack([np.sin(2 * np.pi * f * tc), np.cos(2 * np.pi * f * tc)], axis=1)
        coef, *_ = np.linalg.lstsq(design, got[0].reshape(tc.size, 64), rcond=None)
        assert np.hypot(*coef).max() < 1e-3, f"{f} Hz left in the signal"
    # The 100 Hz component: what the band-pass alone gives, times the notches' |H|^2 (zero phase).
    _, h = scipy.signal.sosfreqz(preprocess.notch_sos(fs, 60.0), worN=[100.0], fs=fs)
    np.testing.assert_allclose(got[0], plain[0] * np.abs(h[0]) ** 2, atol=2e-3)
    # notch_hz None is the band-pass alone, to the bit.
    np.testing.assert_array_equal(bandpass(x, fs, high_hz=450.0, crop_samples=crop),
                                  bandpass(x, fs, high_hz=450.0, notch_hz=None, crop_samples=crop))


def test_prepare_subject_with_notch_matches_a_cascade_reference():
    seg = random_segments(3)
    prepared = prepare_subject(seg, notch_hz=50.0, notch_q=20.0)
    assert prepared.notch_hz == 50.0 and prepared.filter_kwargs["notch_q"] == 20.0
    sos = np.concatenate([scipy.signal.butter(4, [10, 500], btype="band", fs=FS, output="sos")]
                         + [np.concatenate(scipy.signal.iirnotch(50.0 * k, 20.0, fs=FS))[None]
                            for k in range(1, 21)])
    y = scipy.signal.sosfiltfilt(sos, seg.emg[0, 1, :, 2, 5].astype(np.float64))[40:-40]
    train_0 = np.abs((y - prepared.mean[1, 2, 5]) / prepared.std[1, 2, 5])
    np.testing.assert_allclose(prepared.train.emg[0, 1, :, 2, 5], train_0, rtol=1e-4, atol=1e-4)
    assert not np.allclose(prepared.train.emg, prepare_subject(seg).train.emg)
