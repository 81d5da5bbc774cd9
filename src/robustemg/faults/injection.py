"""Contact faults of surface EMG electrodes, injected into raw signals in mV.

The paper's dropout is an idealisation: a dropped channel is exactly zero
after preprocessing. An electrode that really loses skin contact reads
something else. Each model below replaces what one *contact* (one electrode
of the grid) measures, from seeded per-electrode parameters drawn uniformly
from the documented ranges (:class:`FaultRanges`):

``zero``
    The paper's dropout, the reference row: the channel is zero after
    preprocessing (:func:`robustemg.faults.protocol.evaluate_faults` zeroes
    the prepared channel; here the raw channel reads 0 so that a detector
    sees a dead line). It acts on channels, never through the derivation.
``flat``
    Contact lost with the input held (a dried gel or lifted electrode on a
    DC-coupled front end): a constant offset, ``flat_offset_mv`` (-2..2 mV:
    electrode offset potentials of Ag/AgCl on skin are tens of mV before the
    input's high-pass; what survives an AC-coupled input stage is of the
    order of mV), plus the amplifier's own input noise, ``flat_noise_mv``
    (0.5-2 uV RMS, the input-referred noise of HD-sEMG amplifiers such as
    the Quattrocento or TMSi Refa, against EMG of tens to hundreds of uV).
``powerline``
    Lifted contact: the electrode-skin impedance rises by orders of
    magnitude, the EMG reaching the input is attenuated (``emg_gain`` 0-0.5)
    and the mains field couples capacitively into the floating input,
    unbalanced by the impedance mismatch (Huhta & Webster 1973; Winter
    1983): 50 Hz (``mains_hz``) of ``powerline_mv`` amplitude (0.1-5 mV;
    millivolts of hum on a disconnected input are common, Chimeno &
    Pallas-Areny 2000), with the odd harmonics a rectifying front end or
    saturating magnetics add, 150 Hz at ``harmonic3`` (0.1-0.5) and 250 Hz
    at ``harmonic5`` (0.05-0.3) of the fundamental; random phases.
``saturation``
    Drift to the amplifier's range, then clipping: a polarisation drift of
    ``saturation_target`` (1.2-2) times the input range ``range_mv`` (5 mV
    by default: a parameter, set it to your amplifier's linear input
    range), reached exponentially with time constant ``saturation_tau_s``
    (0.05-0.5 s, the charge time of the electrode-skin capacitance), starting
    ``saturation_onset_s`` (0-0.2 s) into the signal. The recorded channel
    is clipped at +-``range_mv``, the amplifier's output, after the
    derivation.
``motion``
    Motion artefact: cable and skin-stretch potentials are band-limited to
    0.5-20 Hz (De Luca et al. 2010 put their energy below 20 Hz) and come in
    bursts of several mV: bursts at ``motion_rate_hz`` (1-4 per second,
    Poisson), each ``motion_duration_s`` (0.1-0.5 s) long under a Hann
    envelope, of ``motion_mv`` (1-10 mV, the amplitude of a sinusoid of the
    same RMS) on top of the EMG.
``noise``
    A poor contact's broadband (white, Gaussian) noise at a signal-to-noise
    ratio ``noise_snr_db`` (-10..+10 dB) against the channel's own signal RMS
    in the segment (Sinderby et al. 1995 see contact noise of the order of
    the EMG itself).
``intermittent``
    A contact toggling between good and lifted: a two-state process with
    uniform dwell times ``dwell_s`` (50-500 ms, the make-and-break of a
    loose electrode under movement) whose bad state is the ``powerline``
    model with this electrode's parameters.
``bridge``
    Two adjacent contacts shorted by a gel or sweat bridge: both read their
    mean, so the differential between them is zero (a chain of bridges
    shorts the whole chain: all its contacts read their mean). The partner of a contact
    is the next contact along the channel index where a derivation is given
    (the pair whose shared differential vanishes), else the grid neighbour
    below (above on the last row).

Where the signal is differential (the database, the simulator's default), a
contact fault reaches both channels that share the contact, with the
derivation's signs (``derivation`` is the contact->channel matrix of
:func:`robustemg.data.derivation.derivation_matrix`). Where the monopolar
contact signals exist (``contacts``), the fault replaces the contact signal
and the channels are differentiated again; with the channels only, the
change ``f(c) - c`` of a contact is applied through the derivation with the
contact's own potential ``c`` unknown: additive parts (hum, drift, bursts,
noise, offsets) are exact, the removal of the contact's EMG by ``flat`` and
the attenuation of ``powerline`` are not modelled (so a ``flat`` contact in
a differential-only recording only shifts the DC, which the band-pass
removes), and ``bridge`` is exact (its change is half the pair's shared
channel). Clipping acts on the recorded channels, as the amplifier's output
saturates.

Everything is drawn from ``numpy.random.default_rng(seed)``: the same seed,
mask and signal give the same faulted signal.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np
import scipy.signal

__all__ = [
    "FAULT_TYPES",
    "CONTACT_FAULTS",
    "FaultRanges",
    "FaultedSignal",
    "affected_channels",
    "check_fault_type",
    "inject_fault",
]

#: Fault models, the paper's ``zero`` first.
FAULT_TYPES = ("zero", "flat", "powerline", "saturation", "motion", "noise", "intermittent", "bridge")
#: The models that act on a contact (through the derivation where there is one).
CONTACT_FAULTS = FAULT_TYPES[1:]


def check_fault_type(fault: str, name: str = "fault") -> str:
    """``fault`` if it is one of :data:`FAULT_TYPES`, else a ValueError naming ``name``."""
    if fault not in FAULT_TYPES:
        raise ValueError(f"{name}={fault!r}: expected one of {list(FAULT_TYPES)}")
    return fault


def _range(default: tuple[float, float]) -> tuple[float, float]:
    return field(default=default)


@dataclass(frozen=True)
class FaultRanges:
    """Ranges (low, high) the per-electrode fault parameters are drawn from, uniformly.

    See the module docstring for the physics and literature behind each
    default. Every range must have ``low <= high`` (a ValueError names the
    parameter otherwise); ``range_mv``, ``mains_hz`` are single values.
    """

    flat_offset_mv: tuple[float, float] = _range((-2.0, 2.0))
    flat_noise_mv: tuple[float, float] = _range((0.0005, 0.002))
    powerline_mv: tuple[float, float] = _range((0.1, 5.0))
    harmonic3: tuple[float, float] = _range((0.1, 0.5))
    harmonic5: tuple[float, float] = _range((0.05, 0.3))
    emg_gain: tuple[float, float] = _range((0.0, 0.5))
    saturation_target: tuple[float, float] = _range((1.2, 2.0))
    saturation_tau_s: tuple[float, float] = _range((0.05, 0.5))
    saturation_onset_s: tuple[float, float] = _range((0.0, 0.2))
    motion_mv: tuple[float, float] = _range((1.0, 10.0))
    motion_rate_hz: tuple[float, float] = _range((1.0, 4.0))
    motion_duration_s: tuple[float, float] = _range((0.1, 0.5))
    noise_snr_db: tuple[float, float] = _range((-10.0, 10.0))
    dwell_s: tuple[float, float] = _range((0.05, 0.5))
    range_mv: float = 5.0
    mains_hz: float = 50.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("range_mv", "mains_hz"):
                if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
                    raise ValueError(f"{f.name}={value!r}: expected a positive number")
                continue
            try:
                low, high = (float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"{f.name}={value!r}: expected a (low, high) pair of numbers") from None
            if not low <= high:
                raise ValueError(f"{f.name}=({low:g}, {high:g}): expected low <= high (the range is upside down)")
            object.__setattr__(self, f.name, (low, high))
        positive = ("flat_noise_mv", "powerline_mv", "saturation_tau_s", "motion_mv", "motion_rate_hz",
                    "motion_duration_s", "dwell_s", "saturation_target")
        for name in positive:
            if getattr(self, name)[0] <= 0:
                raise ValueError(f"{name}={getattr(self, name)}: expected positive values")
        for name in ("emg_gain", "saturation_onset_s", "harmonic3", "harmonic5"):
            if getattr(self, name)[0] < 0:
                raise ValueError(f"{name}={getattr(self, name)}: expected values >= 0")

    @classmethod
    def from_dict(cls, values: dict | None, *, name: str = "ranges") -> FaultRanges:
        """Ranges from a mapping (a grid file's ``faults.ranges``); unknown keys are an error."""
        values = dict(values or {})
        valid = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - valid)
        if unknown:
            raise ValueError(f"{name}: unknown key(s) {unknown}; valid keys: {', '.join(sorted(valid))}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items()})


@dataclass
class FaultedSignal:
    """A faulted recording and what the fault touched.

    Attributes
    ----------
    emg : ndarray of float32, shape (n_segments, n_grids, n_samples, R, C)
        The recorded channels with the fault, mV.
    contacts : ndarray of bool, shape (n_grids, R, C)
        The faulty contacts (the mask, plus bridge partners).
    affected : ndarray of bool, shape (n_grids, R, C)
        The channels the fault reaches: the oracle mask.
    params : dict of str -> ndarray
        The drawn per-electrode parameters, each of shape (n_faulty,), in
        the order of ``np.flatnonzero(contacts)`` (before partners).
    """

    emg: np.ndarray
    contacts: np.ndarray
    affected: np.ndarray
    params: dict[str, np.ndarray]


def _check_mask(mask: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.shape != shape or mask.dtype != bool:
        raise ValueError(
            f"mask: expected a boolean array of shape {shape} (n_grids, rows, cols), "
            f"got {mask.dtype} {mask.shape}"
        )
    return mask


def _check_derivation(derivation: np.ndarray | None, n: int) -> np.ndarray | None:
    if derivation is None:
        return None
    d = np.asarray(derivation, dtype=np.float64)
    if d.shape != (n, n):
        raise ValueError(f"derivation: expected a ({n}, {n}) contact->channel matrix, got {d.shape}")
    return d


def affected_channels(contacts: np.ndarray, derivation: np.ndarray | None = None) -> np.ndarray:
    """The channels that involve any of ``contacts``.

    Parameters
    ----------
    contacts : ndarray of bool, shape (n_grids, R, C)
    derivation : ndarray, shape (n, n), optional
        Contact->channel matrix over flat positions ``grid * R * C + r * C + c``;
        None: monopolar (channel = contact).

    Returns
    -------
    ndarray of bool, shape (n_grids, R, C)
    """
    contacts = np.asarray(contacts, dtype=bool)
    if derivation is None:
        return contacts.copy()
    d = _check_derivation(derivation, contacts.size)
    hit = np.abs(d[:, contacts.reshape(-1)]).sum(axis=1) > 0
    return hit.reshape(contacts.shape)


def _uniform(rng: np.random.Generator, bounds: tuple[float, float], n: int) -> np.ndarray:
    return rng.uniform(bounds[0], bounds[1], size=n)


def _powerline_wave(rng, t, amp, h3, h5, mains_hz, n_seg) -> np.ndarray:
    """Hum of shape (n_seg, T, K): fundamental of amplitude ``amp`` plus 3rd and 5th harmonics."""
    k = amp.size
    phase = rng.uniform(0, 2 * np.pi, size=(3, n_seg, 1, k))
    w = 2 * np.pi * mains_hz * t[None, :, None]
    return amp * (
        np.sin(w + phase[0]) + h3 * np.sin(3 * w + phase[1]) + h5 * np.sin(5 * w + phase[2])
    )


def _dwell_states(rng, n_seg, n_samples, k, fs, dwell_s) -> np.ndarray:
    """Two-state renewal process: True where the contact is lifted, shape (n_seg, T, K)."""
    bad = np.zeros((n_seg, n_samples, k), dtype=bool)
    for s in range(n_seg):
        for j in range(k):
            state = bool(rng.integers(2))
            t0 = 0
            while t0 < n_samples:
                n = max(1, int(round(rng.uniform(*dwell_s) * fs)))
                bad[s, t0 : t0 + n, j] = state
                state = not state
                t0 += n
    return bad


def _motion_wave(rng, n_seg, n_samples, k, fs, amp, rate, duration) -> np.ndarray:
    """Bursts of 0.5-20 Hz noise under Hann envelopes, shape (n_seg, T, K)."""
    high = min(20.0, 0.45 * fs)
    sos = scipy.signal.butter(2, [0.5, high], btype="band", fs=fs, output="sos")
    pad = int(fs)  # a second of run-in so the filter's start transient falls outside
    white = rng.standard_normal((n_seg, k, n_samples + pad))
    base = scipy.signal.sosfilt(sos, white, axis=-1)[..., pad:]
    base /= np.sqrt(np.mean(base**2, axis=-1, keepdims=True)) + 1e-12
    env = np.zeros((n_seg, k, n_samples))
    total_s = n_samples / fs
    for s in range(n_seg):
        for j in range(k):
            n_bursts = rng.poisson(rate[j] * total_s) + 1  # at least one burst per segment
            for start_s in rng.uniform(-duration[j] / 2, total_s, size=n_bursts):
                n = max(2, int(round(duration[j] * fs)))
                a = int(round(start_s * fs))
                lo, hi = max(a, 0), min(a + n, n_samples)
                if hi > lo:
                    env[s, j, lo:hi] = np.maximum(env[s, j, lo:hi], np.hanning(n)[lo - a : hi - a])
    # amp is the amplitude of a sinusoid of the same RMS: unit-RMS noise times amp / sqrt(2).
    return np.moveaxis(base * env * (amp[None, :, None] / np.sqrt(2)), 1, 2)


def _bridge_partners(index: np.ndarray, shape: tuple[int, int, int], d: np.ndarray | None) -> np.ndarray:
    """Flat position of the contact each faulty contact is shorted to."""
    g_n, rows, cols = shape
    out = np.empty_like(index)
    for i, k in enumerate(index):
        if d is not None:
            own_channel = np.flatnonzero(d[:, k] < 0)[0]  # the row where k enters with -1
            out[i] = np.flatnonzero(d[own_channel] > 0)[0]
        else:
            g, rem = divmod(int(k), rows * cols)
            r, c = divmod(rem, cols)
            r2 = r + 1 if r + 1 < rows else r - 1
            out[i] = g * rows * cols + r2 * cols + c
    return out


def inject_fault(
    emg: np.ndarray,
    fault: str,
    mask: np.ndarray,
    *,
    fs: float,
    seed: int,
    ranges: FaultRanges | None = None,
    derivation: np.ndarray | None = None,
    contacts: np.ndarray | None = None,
) -> FaultedSignal:
    """Apply one fault model to the contacts ``mask`` selects.

    Parameters
    ----------
    emg : ndarray, shape (n_segments, n_grids, n_samples, R, C)
        Raw recorded channels in mV (e.g. loaded segments with their context).
    fault : str
        One of :data:`FAULT_TYPES`.
    mask : ndarray of bool, shape (n_grids, R, C)
        The faulty electrodes (contacts); for ``zero`` the dropped channels.
    fs : float
        Sampling rate in Hz.
    seed : int
        Seed of the per-electrode parameters and of the fault's waveforms.
    ranges : FaultRanges, optional
        Parameter ranges (the documented defaults if None).
    derivation : ndarray, shape (n, n), optional
        Contact->channel matrix over flat positions ``grid * R * C + r * C + c``
        (:func:`robustemg.data.derivation.derivation_matrix`); None: the
        channels are the contacts (monopolar).
    contacts : ndarray, shape of ``emg``, optional
        The monopolar contact signals behind ``emg`` (``emg == derivation @
        contacts``), when they exist (the simulator): the fault replaces the
        contact signal and the channels are derived again.

    Returns
    -------
    FaultedSignal

    Raises
    ------
    ValueError
        Naming ``fault``, ``mask``, ``emg``, ``contacts``, ``derivation`` or
        ``fs`` for bad input.
    """
    check_fault_type(fault)
    x = np.asarray(emg)
    if x.ndim != 5:
        raise ValueError(f"emg: expected shape (n_segments, n_grids, n_samples, R, C), got {x.shape}")
    if not fs > 0:
        raise ValueError(f"fs={fs}: expected a positive sampling rate in Hz")
    n_seg, n_grids, n_samples, rows, cols = x.shape
    mask = _check_mask(mask, (n_grids, rows, cols))
    ranges = ranges or FaultRanges()
    n = n_grids * rows * cols
    d = _check_derivation(derivation, n)
    if contacts is not None:
        if d is None:
            raise ValueError("contacts: given without a derivation (monopolar channels are the contacts)")
        if np.shape(contacts) != x.shape:
            raise ValueError(f"contacts: expected the shape of emg {x.shape}, got {np.shape(contacts)}")
    rng = np.random.default_rng(seed)
    # (S, G, T, R, C) -> (S, T, G*R*C): flat positions last.
    flat = np.ascontiguousarray(np.moveaxis(x, 2, 1), dtype=np.float64).reshape(n_seg, n_samples, n)
    index = np.flatnonzero(mask)
    k = index.size
    faulty = mask.copy()
    params: dict[str, np.ndarray] = {}

    if fault == "zero" or k == 0:
        out = flat.copy()
        if fault == "zero":
            out[..., index] = 0.0
        affected = mask.copy() if fault == "zero" else affected_channels(mask, d)
        return FaultedSignal(_unflatten(out, x.shape), faulty, affected, params)

    # The contacts' clean signals (None where only differential channels exist).
    if d is None:
        clean = flat[..., index]
    elif contacts is not None:
        cflat = np.moveaxis(np.asarray(contacts, dtype=np.float64), 2, 1).reshape(n_seg, n_samples, n)
        clean = cflat[..., index]
    else:
        clean = None
    base = clean if clean is not None else np.zeros((n_seg, n_samples, k))
    t = np.arange(n_samples) / fs

    if fault == "flat":
        params["offset_mv"] = _uniform(rng, ranges.flat_offset_mv, k)
        params["noise_mv"] = _uniform(rng, ranges.flat_noise_mv, k)
        new = params["offset_mv"] + params["noise_mv"] * rng.standard_normal((n_seg, n_samples, k))
    elif fault in ("powerline", "intermittent"):
        params["amplitude_mv"] = _uniform(rng, ranges.powerline_mv, k)
        params["harmonic3"] = _uniform(rng, ranges.harmonic3, k)
        params["harmonic5"] = _uniform(rng, ranges.harmonic5, k)
        params["emg_gain"] = _uniform(rng, ranges.emg_gain, k)
        hum = _powerline_wave(
            rng, t, params["amplitude_mv"], params["harmonic3"], params["harmonic5"], ranges.mains_hz, n_seg
        )
        gain = params["emg_gain"] if clean is not None else 1.0  # the EMG's removal needs the contact
        lifted = gain * base + hum
        if fault == "powerline":
            new = lifted
        else:
            bad = _dwell_states(rng, n_seg, n_samples, k, fs, ranges.dwell_s)
            new = np.where(bad, lifted, base)
    elif fault == "saturation":
        params["target"] = _uniform(rng, ranges.saturation_target, k) * ranges.range_mv
        params["sign"] = rng.choice([-1.0, 1.0], size=k)
        params["tau_s"] = _uniform(rng, ranges.saturation_tau_s, k)
        params["onset_s"] = _uniform(rng, ranges.saturation_onset_s, k)
        since = np.clip(t[:, None] - params["onset_s"], 0.0, None)  # (T, K)
        drift = params["sign"] * params["target"] * (1.0 - np.exp(-since / params["tau_s"]))
        new = base + drift[None]
    elif fault == "motion":
        params["amplitude_mv"] = _uniform(rng, ranges.motion_mv, k)
        params["rate_hz"] = _uniform(rng, ranges.motion_rate_hz, k)
        params["duration_s"] = _uniform(rng, ranges.motion_duration_s, k)
        new = base + _motion_wave(
            rng, n_seg, n_samples, k, fs, params["amplitude_mv"], params["rate_hz"], params["duration_s"]
        )
    elif fault == "noise":
        params["snr_db"] = _uniform(rng, ranges.noise_snr_db, k)
        if clean is not None:
            ref = clean
        else:  # the contact's own channel (where it enters with -1) stands for its signal
            ref = flat[..., [int(np.flatnonzero(d[:, j] < 0)[0]) for j in index]]
        signal_rms = np.sqrt(np.mean((ref - ref.mean(axis=1, keepdims=True)) ** 2, axis=1, keepdims=True))
        noise_rms = signal_rms * 10.0 ** (-params["snr_db"] / 20.0)
        new = base + noise_rms * rng.standard_normal((n_seg, n_samples, k))
    else:  # bridge
        partners = _bridge_partners(index, mask.shape, d)
        params["partner"] = partners
        faulty.reshape(-1)[partners] = True
        return _bridge(flat, index, partners, d, contacts, x.shape, faulty, params)

    delta = new - base  # change of each faulty contact's potential, (S, T, K)
    if d is None:
        out = flat.copy()
        out[..., index] += delta
    elif contacts is not None:
        cnew = cflat.copy()
        cnew[..., index] += delta
        out = cnew @ d.T  # (S, T, n) channels derived again from the contacts
    else:
        out = flat + delta @ d[:, index].T  # each contact onto its channels with the derivation's signs
    affected = affected_channels(faulty, d)
    if fault == "saturation":
        hit = affected.reshape(-1)
        out[..., hit] = np.clip(out[..., hit], -ranges.range_mv, ranges.range_mv)
    return FaultedSignal(_unflatten(out, x.shape), faulty, affected, params)


def _bridge_groups(index: np.ndarray, partners: np.ndarray) -> list[list[int]]:
    """Shorted groups: a contact, its partner, and chains of them, each read at their mean."""
    parent: dict[int, int] = {}

    def root(a: int) -> int:
        while parent.setdefault(a, a) != a:
            a = parent[a]
        return a

    for a, b in zip(index.tolist(), partners.tolist(), strict=True):
        parent[root(a)] = root(b)
    groups: dict[int, list[int]] = {}
    for a in parent:
        groups.setdefault(root(a), []).append(a)
    return [sorted(g) for g in groups.values()]


def _bridge(flat, index, partners, d, contacts, shape, faulty, params) -> FaultedSignal:
    """Shorted groups read their mean; exact with channels only (differences along the chain)."""
    n_seg, n_samples, n = flat.shape
    groups = _bridge_groups(index, partners)
    if d is None:
        out = flat.copy()
        for g in groups:
            out[..., g] = out[..., g].mean(axis=-1, keepdims=True)
    elif contacts is not None:
        c = np.moveaxis(np.asarray(contacts, dtype=np.float64), 2, 1).reshape(n_seg, n_samples, n).copy()
        for g in groups:
            c[..., g] = c[..., g].mean(axis=-1, keepdims=True)
        out = c @ d.T
    else:
        # Contacts relative to the group's first one from the channels that chain them
        # (a partner is the next contact along the index, so c_next - c = that channel).
        delta = np.zeros((n_seg, n_samples, n))
        nxt = {int(k): int(np.flatnonzero(d[int(np.flatnonzero(d[:, k] < 0)[0])] > 0)[0]) for k in range(n)}
        own = {int(k): int(np.flatnonzero(d[:, k] < 0)[0]) for k in range(n)}
        for g in groups:
            members = set(g)
            start = next(k for k in g if not any(nxt[j] == k for j in members if j != k)) if len(g) > 1 else g[0]
            rel = {start: np.zeros((n_seg, n_samples))}
            k = start
            while nxt[k] in members and nxt[k] not in rel:
                rel[nxt[k]] = rel[k] + flat[..., own[k]]
                k = nxt[k]
            mean = sum(rel.values()) / len(rel)
            for k, v in rel.items():
                delta[..., k] = mean - v
        out = flat + delta @ d.T
    return FaultedSignal(_unflatten(out, shape), faulty, affected_channels(faulty, d), params)


def _unflatten(flat: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """(S, T, G*R*C) float64 -> (S, G, T, R, C) float32."""
    n_seg, n_grids, n_samples, rows, cols = shape
    out = flat.reshape(n_seg, n_samples, n_grids, rows, cols)
    return np.ascontiguousarray(np.moveaxis(out, 1, 2), dtype=np.float32)
