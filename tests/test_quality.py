"""The quality monitor on the simulator: flags each fault type, leaves clean data alone; real files."""

import warnings

import numpy as np
import pytest
import scipy.signal

from robustemg.augmentation.masks import make_mask_banks
from robustemg.data import load_subject
from robustemg.faults.injection import FAULT_TYPES, FaultRanges, inject_fault
from robustemg.faults.mitigation import mitigate
from robustemg.faults.quality import QualityMonitor, QualityThresholds, live_neighbour_mean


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
    from robustemg.faults.quality import _hysteresis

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
    from robustemg.core.paths import repo_root
    from robustemg.simulation.realism import flexemg_folder, read_flexemg_trials

    folder = flexemg_folder(repo_root())
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent (the real FlexEMG recordings beside the clone)")
    emg, _ = read_flexemg_trials(folder)
    monitor = QualityMonitor(1000.0, QualityThresholds(mains_hz=60.0, high_hz=450.0)).fit(emg[:5])
    bad = monitor.score(emg[5:]).bad
    per_channel = bad.mean(axis=(0, 1))[0]
    # Most electrodes are healthy; the few with real contact problems may be flagged.
    assert (per_channel < 0.02).mean() > 0.85


def _array_with_bad_contacts(n_seg=6, fs=1000.0, seconds=3.0, seed=0):
    """A 1 x 8 x 8 array of correlated band-limited 'EMG' (neighbours share a common source),
    with contact (2, 3) drifting (a 0.3-2 Hz wander 30x the EMG), (5, 5) flat (amplifier
    noise only) and (6, 1) humming (60 Hz 20x the EMG), in every segment."""
    rng = np.random.default_rng(seed)
    t = int(seconds * fs)
    sos = scipy.signal.butter(4, [30, 300], btype="band", fs=fs, output="sos")
    common = scipy.signal.sosfilt(sos, rng.standard_normal((n_seg, t, 1, 1)), axis=1)
    own = scipy.signal.sosfilt(sos, rng.standard_normal((n_seg, t, 8, 8)), axis=1)
    x = 0.05 * (common + 0.4 * own)  # (S, T, 8, 8) mV
    low = scipy.signal.butter(2, [0.3, 2.0], btype="band", fs=fs, output="sos")
    wander = scipy.signal.sosfilt(low, rng.standard_normal((n_seg, t + 2000)), axis=1)[:, 2000:]
    wander *= 30 * x.std() / wander.std()
    x[:, :, 2, 3] += wander
    x[:, :, 5, 5] = 0.001 * rng.standard_normal((n_seg, t))
    x[:, :, 6, 1] += 20 * x.std() * np.sqrt(2) * np.sin(2 * np.pi * 60 * np.arange(t) / fs)
    return np.moveaxis(x, 1, 2)[:, None].transpose(0, 1, 3, 2, 4)  # (S, 1, T, 8, 8)


@pytest.fixture(scope="module")
def bad_contact_monitor():
    x = _array_with_bad_contacts()
    return QualityMonitor(1000.0).fit(x[:3]), x[3:]


def test_contacts_bad_from_the_start_are_found_at_fit_with_their_criterion(bad_contact_monitor):
    monitor, _ = bad_contact_monitor
    found = {(b["row"], b["col"]): b for b in monitor.bad_at_fit_}
    assert set(found) == {(2, 3), (5, 5), (6, 1)}
    assert found[(2, 3)]["criterion"] == "drift" and found[(2, 3)]["raw_rms"] >= 10
    assert found[(2, 3)]["low_share"] >= 0.9 and found[(2, 3)]["masked"] == "by window"
    assert found[(5, 5)]["criterion"] == "flat" and found[(5, 5)]["raw_rms"] <= 0.3
    assert found[(6, 1)]["criterion"] == "powerline" and found[(6, 1)]["mains"] >= 4
    assert all(b["segments"] == 3 and "training segments" in b["evidence"] for b in found.values())
    assert monitor.mains_hz_ == 60.0  # found from the data: the humming contact


def test_contacts_bad_from_the_start_are_flagged_in_every_window(bad_contact_monitor):
    from robustemg.faults.quality import CRITERIA

    monitor, test = bad_contact_monitor
    rep = monitor.score(test)
    for (r, c), name in (((2, 3), "drift"), ((5, 5), "flat"), ((6, 1), "powerline")):
        assert rep.flagged[:, :, 0, r, c].all(), name
        assert (np.asarray(CRITERIA)[rep.criterion[:, :, 0, r, c] - 1] == name).mean() > 0.9
    # Flat and humming contacts are masked for decoding from the first window on.
    assert rep.bad[:, :, 0, 5, 5].all() and rep.bad[:, :, 0, 6, 1].all()
    # The healthy contacts are left alone.
    healthy = np.ones((8, 8), dtype=bool)
    healthy[[2, 5, 6], [3, 5, 1]] = False
    assert rep.flagged[:, :, 0][:, :, healthy].mean() < 0.01


def test_contacts_bad_from_the_start_are_out_of_their_neighbours_interpolation(bad_contact_monitor):
    monitor, test = bad_contact_monitor
    f = monitor.features(test)
    band = f["_band"]
    live = np.ones(f["raw_std"].shape, dtype=bool)
    live[..., 2, 3] = live[..., 5, 5] = live[..., 6, 1] = False
    with_bad = monitor._neighbour_scores(band, np.ones_like(live), closest=False)[0]
    without = monitor._neighbour_scores(band, live, closest=False)[0]
    # What the monitor sees at the drifting contact's neighbour (1, 3): only without the drift.
    assert np.median(with_bad[..., 0, 1, 3]) > 1.2 * np.median(without[..., 0, 1, 3])
    rep = monitor.score(test)
    for r, c in ((1, 3), (3, 3), (2, 2), (2, 4), (4, 5), (5, 4), (6, 5), (5, 1), (6, 2), (7, 1)):
        assert rep.flagged[:, :, 0, r, c].mean() < 0.02, (r, c)


def test_a_drifting_contact_is_masked_where_its_band_passed_signal_is_bad():
    """The rule: drifting (flagged) always; masked where the band-passed RMS (from 20 Hz,
    order 4) over the running span is >= drift_band x the grid median."""
    x = _array_with_bad_contacts(seed=1)
    clean = x.copy()
    clean[:, :, :, 5, 5] = x[:, :, :, 4, 4]
    clean[:, :, :, 6, 1] = x[:, :, :, 7, 1]
    monitor = QualityMonitor(1000.0).fit(clean[:3])
    rep = monitor.score(clean[3:])
    assert rep.flagged[:, :, 0, 2, 3].all() and not rep.bad[:, 20:, 0, 2, 3].any()  # its EMG is fine
    loud = clean[3:].copy()
    loud[:, :, :, 2, 3] *= 4  # now its band-passed signal too is 4x the grid's
    rep = monitor.score(loud)
    assert rep.flagged[:, :, 0, 2, 3].all() and rep.bad[:, 20:, 0, 2, 3].mean() > 0.9


def test_mains_is_found_or_set():
    from robustemg.faults.quality import find_mains

    rng = np.random.default_rng(0)
    t = np.arange(2000) / 1000.0
    x = rng.standard_normal((2, 1, 2000, 4, 4)) * 0.01
    assert find_mains(x, 1000.0) == 50.0  # nothing hums: the default
    x[:, :, :, 1, 1] += 0.2 * np.sin(2 * np.pi * 60 * t)
    assert find_mains(x, 1000.0) == 60.0
    assert QualityMonitor(1000.0, QualityThresholds(mains_hz=50.0)).fit(x).mains_hz_ == 50.0
    assert QualityMonitor(1000.0).fit(x).mains_hz_ == 60.0


@pytest.mark.slow  # reads the real recordings
def test_real_session_2_channels_16_and_56_drift_from_the_start():
    from robustemg.core.paths import repo_root
    from robustemg.simulation.realism import flexemg_folder, read_flexemg

    folder = flexemg_folder(repo_root())
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent (the real FlexEMG recordings beside the clone)")
    real = read_flexemg(folder, "001-Session2Test")
    emg = real.raw[..., real.arraymap][:, None]  # (10, 1, T, 16, 4)
    where = {int(real.arraymap[r, c]) + 1: (r, c) for r in range(16) for c in range(4)}
    for trials in (slice(0, 5), slice(5, 10)):
        monitor = QualityMonitor(1000.0, QualityThresholds(high_hz=450.0)).fit(emg[trials])
        found = {(b["row"], b["col"]): b for b in monitor.bad_at_fit_}
        for ch in (16, 56):
            b = found[where[ch]]
            assert b["criterion"] == "drift" and b["segments"] == 5  # in every trial
            assert b["raw_rms"] >= 10 and b["low_share"] >= 0.95, b["evidence"]
    # The masking rule on these two: masked where the running band-passed RMS is
    # >= drift_band x the grid's; channel 16's band-passed signal reaches it more often
    # (3.5x the median in trials 1, 6, 9) than 56's (at most 2.6x).
    monitor = QualityMonitor(1000.0, QualityThresholds(high_hz=450.0)).fit(emg[:5])
    rep = monitor.score(emg[5:])
    for ch in (16, 56):
        assert rep.flagged[:, :, 0][(slice(None), slice(None), *where[ch])].mean() > 0.5
    masked = {ch: rep.bad[:, :, 0][(slice(None), slice(None), *where[ch])].mean() for ch in (16, 56)}
    assert masked[16] > masked[56]


def _motion_bursts(n_seg, t, fs, starts_s, duration_s, amp_mv, seed):
    """0.5-20 Hz noise under Hann envelopes starting at ``starts_s``, ``amp_mv`` RMS within a burst,
    shape (n_seg, t)."""
    rng = np.random.default_rng(seed)
    sos = scipy.signal.butter(2, [0.5, 20.0], btype="band", fs=fs, output="sos")
    base = scipy.signal.sosfilt(sos, rng.standard_normal((n_seg, t + 1000)), axis=1)[:, 1000:]
    base /= base.std(axis=1, keepdims=True)
    env = np.zeros(t)
    n = int(duration_s * fs)
    for s in starts_s:
        a = int(s * fs)
        env[a : a + n] = np.hanning(n)[: t - a]
    return amp_mv * base * env


@pytest.fixture(scope="module")
def motion_case():
    """A clean array (the bad contacts replaced by healthy ones' copies), contact (4, 4) with a
    motion burst every 0.8 s from 0.5 s on (0.2 s each, 2 mV) in the scored segments."""
    x = _array_with_bad_contacts(n_seg=6, seed=2)
    x[:, :, :, 2, 3] = x[:, :, :, 1, 3]
    x[:, :, :, 5, 5] = x[:, :, :, 4, 5]
    x[:, :, :, 6, 1] = x[:, :, :, 7, 1]
    x[:, :, :, 2, 3] += 0.2 * x.std() * np.random.default_rng(9).standard_normal(x.shape[2])  # not bridged
    x[:, :, :, 5, 5] += 0.2 * x.std() * np.random.default_rng(10).standard_normal(x.shape[2])
    x[:, :, :, 6, 1] += 0.2 * x.std() * np.random.default_rng(11).standard_normal(x.shape[2])
    starts = np.arange(0.5, 2.6, 0.8)
    moved = x[3:].copy()
    moved[:, 0, :, 4, 4] += _motion_bursts(3, x.shape[2], 1000.0, starts, 0.2, 2.0, seed=3)
    return x, moved, starts


def test_a_moving_contact_is_flagged_by_motion_and_held_between_bursts(motion_case):
    from robustemg.faults.quality import CRITERIA

    x, moved, starts = motion_case
    monitor = QualityMonitor(1000.0).fit(x[:3])
    assert not monitor.bad_at_fit_
    rep = monitor.score(moved)
    w = monitor.window_samples / 1000.0
    span = slice(int((starts[0] + 0.2) / w), int((starts[-1] + 0.2) / w))  # first burst's end to the last's
    assert rep.bad[:, span, 0, 4, 4].mean() > 0.95
    assert (rep.criterion[:, :, 0, 4, 4] == CRITERIA.index("motion") + 1).any()
    healthy = np.ones((8, 8), dtype=bool)
    healthy[4, 4] = False
    assert rep.bad[:, :, 0][:, :, healthy].mean() < 0.01
    # Without the criterion the gaps between bursts (0.6 s) are not held: the others clear after m.
    off = QualityMonitor(1000.0, QualityThresholds(motion_jump=1e9)).fit(x[:3]).score(moved)
    assert off.bad[:, span, 0, 4, 4].mean() < rep.bad[:, span, 0, 4, 4].mean() - 0.2
    assert not (off.criterion == CRITERIA.index("motion") + 1).any()


def test_motion_of_the_whole_array_is_not_one_contact_moving(motion_case):
    """The jump is against the grid's median jump in the same window: a movement that shifts every
    contact alike (the arm, the cable) moves the median too."""
    x, moved, starts = motion_case
    monitor = QualityMonitor(1000.0).fit(x[:3])
    one = monitor.features(moved)["jump"][:, :, 0]
    common = x[3:].copy()
    common += _motion_bursts(3, x.shape[2], 1000.0, starts, 0.2, 2.0, seed=3)[:, None, :, None, None]
    every = monitor.features(common)["jump"][:, :, 0]
    th = monitor.thresholds
    assert one[..., 4, 4].max() > 10 * th.motion_jump
    assert every.max() < th.motion_jump


def test_hysteresis_holds_as_long_as_the_longest_criterion_that_fired():
    from robustemg.faults.quality import _hysteresis

    fired = np.zeros(12, dtype=bool)
    fired[[1, 2]] = True
    fired = fired[None, :, None]
    first = fired.astype(np.int8) * 4  # named rms_high ...
    short, _ = _hysteresis(fired, first, k=2, n=3, m=2)
    need = np.where(fired, 6, 2)  # ... but a criterion with a 6-window hold fired too
    long, crit = _hysteresis(fired, first, k=2, n=3, m=2, need=need)
    assert short[0, :, 0].tolist() == [False, False, True, True, False] + [False] * 7
    assert long[0, :, 0].tolist() == [False, False] + [True] * 6 + [False] * 4  # 6 clean windows to clear
    assert (crit[long] == 4).all()


def test_neighbour_criterion_is_judged_against_the_array_too(motion_case):
    """Every contact noisier than in training (another wearing) is not a fault of each; one contact
    far noisier than its grid is."""
    from robustemg.faults.quality import CRITERIA

    x, _, _ = motion_case
    rng = np.random.default_rng(4)
    worn_again = x[3:] + 0.8 * x.std() * rng.standard_normal(x[3:].shape)
    one_bad = worn_again.copy()
    one_bad[:, 0, :, 3, 5] += 4 * x.std() * rng.standard_normal(one_bad.shape[2])
    nb = CRITERIA.index("neighbour") + 1
    default = QualityMonitor(1000.0).fit(x[:3])
    per_channel = QualityMonitor(1000.0, QualityThresholds(neighbour_array=1e-6)).fit(x[:3])
    share = lambda rep: (rep.criterion[:, 2:, 0] == nb).mean()  # noqa: E731
    assert share(per_channel.score(worn_again)) > 0.2  # the training references alone: flagged widely
    assert share(default.score(worn_again)) < 0.02
    rep = default.score(one_bad)
    assert rep.bad[:, 2:, 0, 3, 5].mean() > 0.95
    others = np.ones((8, 8), dtype=bool)
    others[3, 5] = False
    assert rep.bad[:, 2:, 0][:, :, others].mean() < 0.05
