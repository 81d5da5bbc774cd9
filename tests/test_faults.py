"""Fault models: each one's defining property, the contact rule through the derivation, bad input."""

import numpy as np
import pytest

from robustemg.data.derivation import channels_of_contact, derivation_matrix, differentiate
from robustemg.faults.injection import FAULT_TYPES, FaultRanges, inject_fault

FS = 1000.0


def synthetic(n_seg=2, n_samples=2000, seed=0, rms=0.05):
    rng = np.random.default_rng(seed)
    return (rms * rng.standard_normal((n_seg, 2, n_samples, 8, 8))).astype(np.float32)


def one_mask(g=0, r=3, c=4):
    m = np.zeros((2, 8, 8), dtype=bool)
    m[g, r, c] = True
    return m


def amplitude_at(x, hz):
    """Amplitude of the sinusoid at ``hz`` (exact bin: 2000 samples at 1 kHz = 0.5 Hz bins)."""
    spec = np.fft.rfft(x) / len(x) * 2
    return np.abs(spec[int(round(hz * len(x) / FS))])


def test_powerline_adds_the_drawn_amplitudes_at_50_150_250_hz():
    x = synthetic()
    out = inject_fault(x, "powerline", one_mask(), fs=FS, seed=1)
    amp = out.params["amplitude_mv"][0]
    assert 0.1 <= amp <= 5.0
    y = out.emg[0, 0, :, 3, 4].astype(np.float64)
    assert amplitude_at(y, 50) == pytest.approx(amp, rel=0.02)
    assert amplitude_at(y, 150) == pytest.approx(amp * out.params["harmonic3"][0], rel=0.05)
    assert amplitude_at(y, 250) == pytest.approx(amp * out.params["harmonic5"][0], rel=0.1)
    others = np.delete(out.emg[0, 0].reshape(2000, 64), 3 * 8 + 4, axis=1)
    np.testing.assert_array_equal(others, np.delete(x[0, 0].reshape(2000, 64), 28, axis=1))


def test_saturation_never_exceeds_the_range_and_reaches_it():
    x = synthetic()
    ranges = FaultRanges(range_mv=2.0)
    out = inject_fault(x, "saturation", one_mask(), fs=FS, seed=2, ranges=ranges)
    y = out.emg[:, 0, :, 3, 4]
    assert np.abs(y).max() <= 2.0 + 1e-6
    assert np.isclose(np.abs(y[:, -100:]), 2.0).all()  # clipped at the rail by the end


def test_flat_has_the_drawn_offset_and_amplifier_noise():
    out = inject_fault(synthetic(), "flat", one_mask(), fs=FS, seed=3)
    y = out.emg[:, 0, :, 3, 4].astype(np.float64)
    assert y.mean() == pytest.approx(out.params["offset_mv"][0], abs=1e-4)
    assert y.std() == pytest.approx(out.params["noise_mv"][0], rel=0.1)


def test_motion_adds_low_frequency_bursts_of_millivolts():
    x = synthetic()
    out = inject_fault(x, "motion", one_mask(), fs=FS, seed=4)
    d = (out.emg - x)[:, 0, :, 3, 4].astype(np.float64)
    spec = np.abs(np.fft.rfft(d, axis=-1)) ** 2
    f = np.fft.rfftfreq(d.shape[-1], 1 / FS)
    assert spec[:, f <= 30].sum() / spec.sum() > 0.85  # a 2nd-order band edge and burst envelopes leak a little
    assert np.abs(d).max() > 0.5  # millivolts, against 0.05 mV of EMG


def test_noise_has_the_drawn_snr():
    x = synthetic(n_samples=20000)
    out = inject_fault(x, "noise", one_mask(), fs=FS, seed=5)
    d = (out.emg - x)[:, 0, :, 3, 4]
    snr = 20 * np.log10(x[:, 0, :, 3, 4].std() / d.std())
    assert snr == pytest.approx(out.params["snr_db"][0], abs=0.3)


def test_intermittent_toggles_between_clean_and_powerline():
    x = synthetic(n_samples=5000)
    out = inject_fault(x, "intermittent", one_mask(), fs=FS, seed=6)
    same = np.isclose(out.emg[:, 0, :, 3, 4], x[:, 0, :, 3, 4], atol=1e-7)
    assert 0.1 < same.mean() < 0.9  # both states occur
    runs = np.diff(np.flatnonzero(np.diff(same[0].astype(int)) != 0))
    assert runs.min() >= 0.05 * FS - 1 and runs.max() <= 0.5 * FS + 1


def test_bridge_makes_the_shared_differential_near_zero():
    rng = np.random.default_rng(7)
    contacts = rng.standard_normal((1, 2, 500, 8, 8))
    d = derivation_matrix(2)
    channels = differentiate(contacts)
    m = one_mask(0, 3, 4)
    own = channels_of_contact(0, 3, 4)[0]  # (grid, r, c, -1): contact (0, 3, 4)'s own channel
    for kwargs in ({"contacts": contacts}, {}):  # contact-level and channels-only agree
        out = inject_fault(channels, "bridge", m, fs=FS, seed=0, derivation=d, **kwargs)
        assert np.abs(out.emg[0, own[0], :, own[1], own[2]]).max() < 1e-5
    a = inject_fault(channels, "bridge", m, fs=FS, seed=0, derivation=d, contacts=contacts).emg
    b = inject_fault(channels, "bridge", m, fs=FS, seed=0, derivation=d).emg
    np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("fault", [f for f in FAULT_TYPES if f not in ("zero", "bridge")])
def test_a_contact_fault_reaches_exactly_the_two_channels_that_share_it_with_opposite_signs(fault):
    rng = np.random.default_rng(8)
    contacts = rng.standard_normal((1, 2, 1000, 8, 8)) * 0.05
    channels = differentiate(contacts)
    d = derivation_matrix(2)
    out = inject_fault(channels, fault, one_mask(1, 2, 5), fs=FS, seed=9, derivation=d, contacts=contacts,
                       ranges=FaultRanges(saturation_target=(0.5, 0.9)))  # drift below the rail: linear
    change = (out.emg.astype(np.float64) - channels)[0]
    hit = np.abs(change).max(axis=1) > 1e-6  # (G, 8, 8)
    expected = channels_of_contact(1, 2, 5)
    assert sorted(zip(*np.nonzero(hit), strict=True)) == sorted((g, r, c) for g, r, c, _ in expected)
    (g1, r1, c1, s1), (g2, r2, c2, s2) = expected
    assert s1 == -s2
    np.testing.assert_allclose(change[g1, :, r1, c1], -change[g2, :, r2, c2], atol=1e-5)
    np.testing.assert_array_equal(out.affected, hit)


def test_the_extensor_grids_last_channel_involves_the_flexor_grids_first_contact():
    d = derivation_matrix(2)
    channels = np.zeros((1, 2, 100, 8, 8))
    out = inject_fault(channels, "powerline", one_mask(1, 0, 0), fs=FS, seed=0, derivation=d)
    # Column-major: the extensor grid's last channel (index 63) sits at row 7, column 7.
    assert out.affected[0, 7, 7] and out.affected[1, 0, 0] and out.affected.sum() == 2
    np.testing.assert_allclose(out.emg[0, 0, :, 7, 7], -out.emg[0, 1, :, 0, 0], atol=1e-6)


def test_same_seed_same_fault_and_zero_zeroes():
    x = synthetic()
    a = inject_fault(x, "motion", one_mask(), fs=FS, seed=11).emg
    np.testing.assert_array_equal(a, inject_fault(x, "motion", one_mask(), fs=FS, seed=11).emg)
    z = inject_fault(x, "zero", one_mask(), fs=FS, seed=0)
    assert (z.emg[:, 0, :, 3, 4] == 0).all() and z.affected.sum() == 1


def test_bad_input_names_the_parameter():
    x = synthetic()
    with pytest.raises(ValueError, match="fault='hum'"):
        inject_fault(x, "hum", one_mask(), fs=FS, seed=0)
    with pytest.raises(ValueError, match="powerline_mv=.*upside down"):
        FaultRanges(powerline_mv=(5.0, 0.1))
    with pytest.raises(ValueError, match="mask: expected a boolean array of shape \\(2, 8, 8\\)"):
        inject_fault(x, "flat", np.zeros((6, 6), dtype=bool), fs=FS, seed=0)
    with pytest.raises(ValueError, match="ranges: unknown key"):
        FaultRanges.from_dict({"hum_mv": [1, 2]})
