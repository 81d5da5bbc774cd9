"""The quality monitor on the simulator: flags each fault type, leaves clean data alone; real files."""

import warnings

import numpy as np
import pytest

from robustemg.augment import make_mask_banks
from robustemg.data import load_subject
from robustemg.faults import FAULT_TYPES, FaultRanges, inject_fault
from robustemg.mitigation import mitigate
from robustemg.quality import QualityMonitor, QualityThresholds, live_neighbour_mean


@pytest.fixture(scope="module")
def monitored(synthetic_subject_file):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seg = load_subject(synthetic_subject_file, duration_s=1.2, context_s=0.25)
    train, test = seg.select_repetitions([1, 3, 4]), seg.select_repetitions([2, 5])
    return seg, QualityMonitor(seg.fs).fit(train.emg), test


def labelled_windows(monitor, seg):
    return slice(-(-seg.context_samples // monitor.window_samples), None)


def test_clean_synthetic_test_data_flags_under_two_percent(monitored):
    seg, monitor, test = monitored
    report = monitor.score(test.emg)
    assert report.bad[:, labelled_windows(monitor, seg)].mean() < 0.02


@pytest.mark.parametrize("fault", FAULT_TYPES)
def test_each_fault_type_is_flagged_at_25_percent(monitored, fault):
    """Recall per faulty electrode and segment: flagged in a window of the labelled part.

    Broadband noise weaker than the channel's own EMG (SNR above 0 dB) leaves its RMS
    within a healthy window's spread (+10 dB adds 5% RMS), so no detector can see it:
    the noise fault is drawn from the part of its range where it is at least as strong
    as the EMG (-10..0 dB). Recall over its whole range is in docs/faults.md.
    """
    seg, monitor, test = monitored
    banks = make_mask_banks([0.25], n_train=2, n_test=3, seed=5)
    ranges = FaultRanges(noise_snr_db=(-10.0, 0.0)) if fault == "noise" else None
    hits = []
    for i, m6 in enumerate(banks.test[0.25]):
        mask = np.zeros((2, 8, 8), dtype=bool)
        mask[:, 1:7, 1:7] = m6
        faulted = inject_fault(test.emg, fault, mask, fs=seg.fs, seed=i, ranges=ranges)
        flags = monitor.score(faulted.emg).bad[:, labelled_windows(monitor, seg)].any(axis=1)
        hits.append(flags[:, faulted.affected].ravel())
    recall = np.concatenate(hits).mean()
    assert recall >= 0.9


def test_thresholds_come_from_parameters(monitored):
    seg, _, test = monitored
    train = seg.select_repetitions([1, 3, 4])
    strict = QualityMonitor(seg.fs, QualityThresholds(rms_high=0.5)).fit(train.emg)
    assert strict.score(test.emg).bad.mean() > 0.1  # below its own baseline: flagged everywhere active


def test_bad_thresholds_name_the_parameter():
    with pytest.raises(ValueError, match="k=4, n=3"):
        QualityThresholds(k=4, n=3)
    with pytest.raises(ValueError, match="flat_ratio"):
        QualityThresholds(flat_ratio=-1.0)
    with pytest.raises(ValueError, match="detector: unknown key"):
        QualityThresholds.from_dict({"treshold": 1})


def test_hysteresis_flags_after_k_of_n_and_clears_after_m():
    from robustemg.quality import _hysteresis

    fired = np.array([0, 1, 0, 1, 1, 0, 0, 0, 0, 0], dtype=bool)[None, :, None]
    bad, crit = _hysteresis(fired, fired.astype(np.int8) * 3, k=2, n=3, m=2)
    assert bad[0, :, 0].tolist() == [False, False, False, True, True, True, False, False, False, False]
    assert (crit[bad] == 3).all()


def test_live_neighbour_mean_and_interpolation_against_a_loop():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 5, 4, 3))  # (G, T, R, C)
    live = rng.random((2, 1, 4, 3)) > 0.3
    got, count = live_neighbour_mean(x, live)
    for g in range(2):
        for r in range(4):
            for c in range(3):
                nbs = [(r + dr, c + dc) for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                       if 0 <= r + dr < 4 and 0 <= c + dc < 3 and live[g, 0, r + dr, c + dc]]
                want = np.mean([x[g, :, a, b] for a, b in nbs], axis=0) if nbs else np.zeros(5)
                np.testing.assert_allclose(got[g, :, r, c], want)
                assert count[g, 0, r, c] == len(nbs)
    bad = ~live[:, 0]
    out = mitigate(x, bad, "interpolate")
    np.testing.assert_allclose(out[0][:, bad[0]], got[0][:, bad[0]], rtol=1e-6)
    assert (mitigate(x, bad, "zero")[0][:, bad[0]] == 0).all()


@pytest.mark.slow  # reads the real recordings
def test_real_recordings_clean_channels_are_rarely_flagged():
    from robustemg.data.realism import flexemg_folder, read_flexemg_trials
    from robustemg.paths import repo_root

    folder = flexemg_folder(repo_root())
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent (the real FlexEMG recordings beside the clone)")
    emg, _ = read_flexemg_trials(folder)
    monitor = QualityMonitor(1000.0, QualityThresholds(mains_hz=60.0, high_hz=450.0)).fit(emg[:5])
    bad = monitor.score(emg[5:]).bad
    per_channel = bad.mean(axis=(0, 1))[0]
    # Most electrodes are healthy; the few with real contact problems may be flagged.
    assert (per_channel < 0.02).mean() > 0.85
