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

The models are a registry (:data:`FAULT_MODELS`): one function per type,
``fn(ctx: FaultContext) -> channels``, registered with
``@register_fault("name")``. Adding a fault type is one such function; it is
then valid in :func:`inject_fault`, :func:`check_fault_type` and a grid file's
``faults.types``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import Any, overload

import numpy as np
import scipy.signal

__all__ = [
    "FAULT_TYPES",
    "CONTACT_FAULTS",
    "FAULT_MODELS",
    "FaultContext",
    "FaultModel",
    "FaultRanges",
    "FaultedSignal",
    "affected_channels",
    "check_fault_type",
    "contact_faults",
    "fault_types",
    "inject_fault",
    "register_fault",
]


@dataclass(frozen=True)
class FaultModel:
    """One registered fault type.

    Attributes
    ----------
    name : str
        The fault type, as ``inject_fault(..., fault=name)`` and a grid file's
        ``faults.types`` name it.
    apply : callable
        ``apply(ctx: FaultContext) -> ndarray of float64, shape (S, T, n)``:
        the faulted channels, flat positions last. It draws its parameters
        from ``ctx.rng``, records them in ``ctx.params`` and may add contacts to
        ``ctx.faulty`` (the bridge partners).
    acts_on : {"contacts", "channels"}
        ``contacts``: the fault reaches the channels through the derivation
        (the oracle mask is :func:`affected_channels`); ``channels``: it acts
        on the masked channels themselves (``zero``, the paper's dropout).
    """

    name: str
    apply: Callable[[FaultContext], np.ndarray]
    acts_on: str = "contacts"


#: Fault type -> its model, in registration order (the built-ins: the paper's ``zero`` first).
FAULT_MODELS: dict[str, FaultModel] = {}


def register_fault(name: str, *, acts_on: str = "contacts") -> Callable[[Callable], Callable]:
    """Decorator registering ``fn(ctx: FaultContext) -> channels`` as the fault type ``name``.

    Parameters
    ----------
    name : str
        The new fault type; a ValueError if it is already registered (a
        silent replacement would change what a grid file's name means).
    acts_on : {"contacts", "channels"}
        See :class:`FaultModel`.

    Returns
    -------
    callable
        The decorator; it returns ``fn`` unchanged.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"register_fault: name={name!r}: expected a non-empty string")
    if acts_on not in ("contacts", "channels"):
        raise ValueError(f"register_fault({name!r}): acts_on={acts_on!r}: expected 'contacts' or 'channels'")

    def decorate(fn: Callable[[FaultContext], np.ndarray]) -> Callable[[FaultContext], np.ndarray]:
        if name in FAULT_MODELS:
            raise ValueError(
                f"register_fault: fault type {name!r} is already registered "
                f"(by {FAULT_MODELS[name].apply.__qualname__}); pick another name"
            )
        FAULT_MODELS[name] = FaultModel(name, fn, acts_on)
        return fn

    return decorate


def fault_types() -> tuple[str, ...]:
    """Every registered fault type (the built-ins of :data:`FAULT_TYPES`, then any registered since)."""
    return tuple(FAULT_MODELS)


def contact_faults() -> tuple[str, ...]:
    """The registered fault types that act on a contact (through the derivation where there is one)."""
    return tuple(name for name, model in FAULT_MODELS.items() if model.acts_on == "contacts")


def check_fault_type(fault: str, name: str = "fault") -> str:
    """``fault`` if it is a registered fault type, else a ValueError naming ``name``."""
    if fault not in FAULT_MODELS:
        raise ValueError(f"{name}={fault!r}: expected one of {list(FAULT_MODELS)}")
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
        # Any: the values come from a user's file; __post_init__ checks each one.
        kwargs: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items()}
        return cls(**kwargs)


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


@overload
def _check_derivation(derivation: None, n: int) -> None: ...
@overload
def _check_derivation(derivation: np.ndarray, n: int) -> np.ndarray: ...
@overload
def _check_derivation(derivation: np.ndarray | None, n: int) -> np.ndarray | None: ...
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


@dataclass
class FaultContext:
    """What a fault model sees: the recording flattened, the faulty contacts, the seeded stream.

    Attributes
    ----------
    flat : ndarray of float64, shape (S, T, n)
        The recorded channels, flat positions ``grid * R * C + r * C + c`` last.
    index : ndarray of int, shape (K,)
        Flat positions of the faulty contacts (``np.flatnonzero(mask)``), K >= 1.
    faulty : ndarray of bool, shape (n_grids, R, C)
        The faulty contacts, the mask to begin with; a model may add to it
        (``bridge``: the partners). The oracle mask is derived from it.
    derivation : ndarray of float64, shape (n, n), or None
        Contact->channel matrix; None: monopolar (channel = contact).
    contacts : ndarray, shape (S, n_grids, T, R, C), or None
        The monopolar contact signals behind ``flat``, where they exist.
    rng : numpy.random.Generator
        The fault's one stream: a model draws from it in a fixed order (the
        outputs are pinned bit for bit by ``tests/test_fault_registry.py``).
    fs : float
        Sampling rate in Hz.
    ranges : FaultRanges
        The parameter ranges.
    params : dict of str -> ndarray
        Filled by the model: its drawn per-electrode parameters, shape (K,).
    """

    flat: np.ndarray
    index: np.ndarray
    faulty: np.ndarray
    derivation: np.ndarray | None
    contacts: np.ndarray | None
    rng: np.random.Generator
    fs: float
    ranges: FaultRanges
    params: dict[str, np.ndarray] = field(default_factory=dict)

    @cached_property
    def contact_flat(self) -> np.ndarray | None:
        """The contact signals flattened like ``flat``, shape (S, T, n) float64, or None."""
        if self.contacts is None:
            return None
        n_seg, n_samples, n = self.flat.shape
        return np.moveaxis(np.asarray(self.contacts, dtype=np.float64), 2, 1).reshape(n_seg, n_samples, n)

    @cached_property
    def clean(self) -> np.ndarray | None:
        """The faulty contacts' clean signals, shape (S, T, K); None where only differential channels exist."""
        if self.derivation is None:
            return self.flat[..., self.index]
        if self.contact_flat is not None:
            return self.contact_flat[..., self.index]
        return None

    @cached_property
    def base(self) -> np.ndarray:
        """``clean``, or zeros of shape (S, T, K) where the contacts are unknown (a model adds to it)."""
        if self.clean is not None:
            return self.clean
        n_seg, n_samples, _ = self.flat.shape
        return np.zeros((n_seg, n_samples, self.index.size))

    @cached_property
    def t(self) -> np.ndarray:
        """Sample times in s, shape (T,)."""
        return np.arange(self.flat.shape[1]) / self.fs

    def derive(self, new: np.ndarray) -> np.ndarray:
        """The channels, shape (S, T, n), once the faulty contacts read ``new`` (S, T, K) instead of ``base``.

        Monopolar: the channels are the contacts. With the contact signals: the
        contacts are replaced and the channels derived again. With the channels
        only: each contact's change ``new - base`` reaches its channels with the
        derivation's signs.
        """
        delta = new - self.base  # change of each faulty contact's potential, (S, T, K)
        d = self.derivation
        if d is None:
            out = self.flat.copy()
            out[..., self.index] += delta
        elif self.contact_flat is not None:
            cnew = self.contact_flat.copy()
            cnew[..., self.index] += delta
            out = cnew @ d.T  # (S, T, n) channels derived again from the contacts
        else:
            out = self.flat + delta @ d[:, self.index].T  # each contact onto its channels with the derivation's signs
        return out


# The built-in models, in the order of FAULT_TYPES. Each draws its parameters from ctx.rng in
# the order written: a change of order changes every faulted signal (the pins would fail).


@register_fault("zero", acts_on="channels")
def _zero(ctx: FaultContext) -> np.ndarray:
    """The paper's dropout: the masked channels read 0 (no draw)."""
    out = ctx.flat.copy()
    out[..., ctx.index] = 0.0
    return out


@register_fault("flat")
def _flat(ctx: FaultContext) -> np.ndarray:
    """Contact lost, input held: a constant offset plus the amplifier's input noise."""
    k, (n_seg, n_samples, _) = ctx.index.size, ctx.flat.shape
    ctx.params["offset_mv"] = _uniform(ctx.rng, ctx.ranges.flat_offset_mv, k)
    ctx.params["noise_mv"] = _uniform(ctx.rng, ctx.ranges.flat_noise_mv, k)
    new = ctx.params["offset_mv"] + ctx.params["noise_mv"] * ctx.rng.standard_normal((n_seg, n_samples, k))
    return ctx.derive(new)


def _lifted(ctx: FaultContext) -> np.ndarray:
    """A lifted contact's potential, shape (S, T, K): attenuated EMG plus mains hum (draws its parameters)."""
    k, ranges = ctx.index.size, ctx.ranges
    ctx.params["amplitude_mv"] = _uniform(ctx.rng, ranges.powerline_mv, k)
    ctx.params["harmonic3"] = _uniform(ctx.rng, ranges.harmonic3, k)
    ctx.params["harmonic5"] = _uniform(ctx.rng, ranges.harmonic5, k)
    ctx.params["emg_gain"] = _uniform(ctx.rng, ranges.emg_gain, k)
    hum = _powerline_wave(
        ctx.rng, ctx.t, ctx.params["amplitude_mv"], ctx.params["harmonic3"], ctx.params["harmonic5"],
        ranges.mains_hz, ctx.flat.shape[0],
    )
    gain = ctx.params["emg_gain"] if ctx.clean is not None else 1.0  # the EMG's removal needs the contact
    return gain * ctx.base + hum


@register_fault("powerline")
def _powerline(ctx: FaultContext) -> np.ndarray:
    """Lifted contact: attenuated EMG and mains hum with its odd harmonics."""
    return ctx.derive(_lifted(ctx))


@register_fault("saturation")
def _saturation(ctx: FaultContext) -> np.ndarray:
    """Drift to the amplifier's range, the channels it reaches clipped at +-``range_mv``."""
    k, ranges = ctx.index.size, ctx.ranges
    ctx.params["target"] = _uniform(ctx.rng, ranges.saturation_target, k) * ranges.range_mv
    ctx.params["sign"] = ctx.rng.choice([-1.0, 1.0], size=k)
    ctx.params["tau_s"] = _uniform(ctx.rng, ranges.saturation_tau_s, k)
    ctx.params["onset_s"] = _uniform(ctx.rng, ranges.saturation_onset_s, k)
    since = np.clip(ctx.t[:, None] - ctx.params["onset_s"], 0.0, None)  # (T, K)
    drift = ctx.params["sign"] * ctx.params["target"] * (1.0 - np.exp(-since / ctx.params["tau_s"]))
    out = ctx.derive(ctx.base + drift[None])
    # The amplifier's output saturates: the recorded channels clip, after the derivation.
    hit = affected_channels(ctx.faulty, ctx.derivation).reshape(-1)
    out[..., hit] = np.clip(out[..., hit], -ranges.range_mv, ranges.range_mv)
    return out


@register_fault("motion")
def _motion(ctx: FaultContext) -> np.ndarray:
    """Bursts of 0.5-20 Hz motion artefact on top of the EMG."""
    k, ranges = ctx.index.size, ctx.ranges
    n_seg, n_samples, _ = ctx.flat.shape
    ctx.params["amplitude_mv"] = _uniform(ctx.rng, ranges.motion_mv, k)
    ctx.params["rate_hz"] = _uniform(ctx.rng, ranges.motion_rate_hz, k)
    ctx.params["duration_s"] = _uniform(ctx.rng, ranges.motion_duration_s, k)
    wave = _motion_wave(
        ctx.rng, n_seg, n_samples, k, ctx.fs, ctx.params["amplitude_mv"], ctx.params["rate_hz"],
        ctx.params["duration_s"],
    )
    return ctx.derive(ctx.base + wave)


@register_fault("noise")
def _noise(ctx: FaultContext) -> np.ndarray:
    """Broadband Gaussian contact noise at a drawn SNR against the channel's own RMS."""
    k, (n_seg, n_samples, _) = ctx.index.size, ctx.flat.shape
    ctx.params["snr_db"] = _uniform(ctx.rng, ctx.ranges.noise_snr_db, k)
    if ctx.clean is not None:
        ref = ctx.clean
    else:  # the contact's own channel (where it enters with -1) stands for its signal
        d = ctx.derivation
        assert d is not None  # clean is None only for a differential recording without contacts
        ref = ctx.flat[..., [int(np.flatnonzero(d[:, j] < 0)[0]) for j in ctx.index]]
    signal_rms = np.sqrt(np.mean((ref - ref.mean(axis=1, keepdims=True)) ** 2, axis=1, keepdims=True))
    noise_rms = signal_rms * 10.0 ** (-ctx.params["snr_db"] / 20.0)
    return ctx.derive(ctx.base + noise_rms * ctx.rng.standard_normal((n_seg, n_samples, k)))


@register_fault("intermittent")
def _intermittent(ctx: FaultContext) -> np.ndarray:
    """A contact toggling between good and lifted (the ``powerline`` model) with uniform dwell times."""
    lifted = _lifted(ctx)
    n_seg, n_samples, _ = ctx.flat.shape
    bad = _dwell_states(ctx.rng, n_seg, n_samples, ctx.index.size, ctx.fs, ctx.ranges.dwell_s)
    return ctx.derive(np.where(bad, lifted, ctx.base))


@register_fault("bridge")
def _bridge_fault(ctx: FaultContext) -> np.ndarray:
    """Contacts shorted to their partners (no draw): each shorted group reads its mean."""
    partners = _bridge_partners(ctx.index, ctx.faulty.shape, ctx.derivation)
    ctx.params["partner"] = partners
    ctx.faulty.reshape(-1)[partners] = True
    return _bridge(ctx.flat, ctx.index, partners, ctx.derivation, ctx.contact_flat)


#: The built-in fault models, the paper's ``zero`` first (:func:`fault_types` adds any registered since).
FAULT_TYPES = fault_types()
#: The built-in models that act on a contact (through the derivation where there is one).
CONTACT_FAULTS = contact_faults()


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
        A registered fault type (:data:`FAULT_TYPES`, :func:`register_fault`).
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
    if index.size == 0:  # nothing faulty: the signal as it is, nothing drawn
        return FaultedSignal(_unflatten(flat.copy(), x.shape), mask.copy(), affected_channels(mask, d), {})
    model = FAULT_MODELS[fault]
    ctx = FaultContext(flat, index, mask.copy(), d, contacts, rng, fs, ranges)
    out = model.apply(ctx)
    affected = ctx.faulty.copy() if model.acts_on == "channels" else affected_channels(ctx.faulty, d)
    return FaultedSignal(_unflatten(out, x.shape), ctx.faulty, affected, ctx.params)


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


def _bridge(flat, index, partners, d, contact_flat) -> np.ndarray:
    """Shorted groups read their mean; exact with channels only (differences along the chain).

    ``flat`` (S, T, n) channels, ``contact_flat`` (S, T, n) contacts or None; returns the channels (S, T, n).
    """
    n_seg, n_samples, n = flat.shape
    groups = _bridge_groups(index, partners)
    if d is None:
        out = flat.copy()
        for g in groups:
            out[..., g] = out[..., g].mean(axis=-1, keepdims=True)
    elif contact_flat is not None:
        c = contact_flat.copy()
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
    return out


def _unflatten(flat: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """(S, T, G*R*C) float64 -> (S, G, T, R, C) float32."""
    n_seg, n_grids, n_samples, rows, cols = shape
    out = flat.reshape(n_seg, n_samples, n_grids, rows, cols)
    return np.ascontiguousarray(np.moveaxis(out, 1, 2), dtype=np.float32)
