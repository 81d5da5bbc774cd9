"""A seeded HD-sEMG simulator that writes subjects in the database's own file format.

The signal is built from physiology rather than labelled noise:

* **Anatomy.** Each grid (8 x 8 electrodes, 10 mm apart; rows run along the
  muscle fibres) lies over ``n_compartments`` muscle compartments spread across
  the forearm at random depths under a subject-specific fat layer. Each
  compartment holds ``motor_units`` motor units (MUs) scattered around its
  centre.
* **Action potentials.** A MU's action potential is a Hermite-Gauss
  (triphasic) waveform whose width grows with depth (the volume conductor
  low-passes deep sources, which places the spectrum's peak at 80-100 Hz),
  plus a biphasic component whose sign flips along the fibre direction (the
  shape change of a propagating potential). Its amplitude decays with
  distance to each electrode, ``(h_ref / h) * (1 + rho**2 / h**2) ** -0.75``
  with ``h`` the depth and ``rho`` the anisotropic surface distance (potentials
  spread 1.8 times as far along the fibres as across). Fat (1-4 mm) and
  compartment depths (0.5-5 mm below it) are calibrated so that the
  monopolar contacts' band-passed neighbour correlations match a real
  monopolar HD-sEMG array (``bench/synthetic_realism.py``): about 0.92 / 0.80
  one / two electrodes apart along the fibres and 0.88 / 0.71 across them.
* **Firing.** Gestures are combinations of a few muscle synergies: each
  gesture activates the compartments of both grids to its own levels, with
  realistic overlap between gestures. A compartment's drive recruits its MUs
  in order of size (low threshold = small MU first, Henneman); a recruited
  MU fires at 8 Hz rising with drive to 25-35 Hz, with gamma-distributed
  inter-spike intervals (CV 0.15).
* **Dynamics and variability.** Each movement starts after a reaction time
  (the cue labels ``class``/``repetition`` start at the cue, the
  ``adjusted_*`` labels at the EMG onset, which the activity leads by up to
  0.1 s as onset detectors lag), the compartments ramp up over 0.3-0.8 s with
  gesture-specific delays, so the first 1.2 s is a transient, and ramp down
  at the end. Each repetition varies in effort, per-compartment gain (by a
  subject-specific amount), timing and a 1 mm grid shift; subjects also
  differ in fat thickness (1-4 mm), anatomy and gesture patterns, so
  decoding accuracy differs between seeds.
* **Recording.** Additive electrode noise (per-channel level) and a weak 50 Hz
  interference at each contact, rest (label 0) between movements, and a
  force signal (5 channels) following the drive. The file holds what the
  database holds, single differences of neighbouring contacts along the
  channel index (``recording="differential"``, see
  :mod:`robustemg.data.derivation`), or the contacts themselves
  (``recording="monopolar"``); :func:`monopolar_contacts` and
  :func:`monopolar_segments` give the contacts of any stretch of a
  subject, for faults injected before the derivation (:func:`file_contacts`
  from the settings a subject file stores).

Everything is drawn from ``numpy.random.default_rng`` streams derived from the
seed, one for the subject's anatomy and one per block of the recording, so a
recording can be generated block by block (:func:`write_subject_file` streams
it to disk) and is identical however it is produced. Signals are in mV.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import os
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..data.derivation import CHANNEL_ORDERS, differentiate
from ..data.geometry import DATABASE_GRID_NAMES, ArrayGeometry
from ..data.loader import N_REPETITIONS, emg_variables
from ..data.matfile import USERBLOCK_BYTES, write_mat73_header
from ..data.segments import N_GESTURES
from ..data.windows import seconds_to_samples

__all__ = [
    "SIMULATOR_VERSION",
    "SETTINGS_ATTRIBUTE",
    "default_seed",
    "RECORDINGS",
    "VOLUME_CONDUCTORS",
    "ensure_subject_file",
    "written_by_simulator",
    "file_contacts",
    "monopolar_contacts",
    "monopolar_segments",
    "recording_settings",
    "settings_geometry",
    "simulate_recording",
    "write_subject_file",
]

#: Bump whenever the generated signal changes, so cached files are rewritten.
SIMULATOR_VERSION = 3
#: What a subject file holds: the database's single-differential channels or the contacts.
RECORDINGS = ("differential", "monopolar")
#: HDF5 root attribute holding the JSON settings a synthetic file was written with.
SETTINGS_ATTRIBUTE = "robustemg_synthetic"

IED_MM = 10.0  # inter-electrode distance of the grids (the database's 8 x 8)
N_FORCE = 5  # force channels
#: The database's array, the simulator's default: settings at these values are
#: not stored (files written before the array was a setting stay valid).
_DEFAULT_GRIDS, _DEFAULT_GRID = 2, (8, 8)
_H_REF_MM = 5.0  # depth at which a MU's amplitude factor is 1
_DECAY_POWER = 1.5  # amplitude ~ (1 + rho^2/h^2)^(-p/2)
_BIPHASIC = 0.5  # peak share of the biphasic (propagation) component


@dataclass(frozen=True)
class _Conductor:
    """Volume-conductor geometry: how far a motor unit's potential spreads over the skin."""

    fat_mm: tuple[float, float]  # range of the subject's fat layer
    depth_mm: tuple[float, float]  # range of the compartments' depth below the fat
    anisotropy: float  # potentials spread this much further along the fibres (rows)


#: ``volume_conductor`` presets. "calibrated" matches the neighbour correlations
#: of a real monopolar array (bench/synthetic_realism.py); "smooth" is the
#: earlier, deeper and more diffuse field (simulator version 2, which used
#: noise_rms=0.004), kept for the dropout-sensitivity ablation.
VOLUME_CONDUCTORS = {
    "calibrated": _Conductor(fat_mm=(1.0, 4.0), depth_mm=(0.5, 5.0), anisotropy=1.8),
    "smooth": _Conductor(fat_mm=(2.0, 7.0), depth_mm=(1.0, 10.0), anisotropy=2.0),
}
_RATE_MIN_HZ = 8.0
_ISI_CV = 0.15
_REACTION_S = (0.12, 0.3)
_RAMP_DOWN_S = 0.25
_LEAD_S = 0.1  # activity starts this long before the adjusted label (onset detectors lag)
_COARSE_S = 0.005  # time step of the (slow) drive and firing-rate trajectories


def _one_blas_thread() -> contextlib.AbstractContextManager:
    """Run the mixing matmuls on one BLAS thread.

    They are small (64 x ~200 x a few thousand): a multi-threaded BLAS gains
    nothing there and, on a machine whose cores are busy, is much slower than
    one thread. threadpoolctl ships with scikit-learn; without it the BLAS
    default stays.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def default_seed(subject: int) -> int:
    """Seed of synthetic subject ``subject`` when none is given: the subject number."""
    return int(subject)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True)
class _Settings:
    seed: int
    n_gestures: int
    n_repetitions: int
    fs: float
    movement_s: float
    rest_s: float
    n_compartments: int
    motor_units: int
    noise_rms: float
    powerline_rms: float
    powerline_hz: float
    variability: float
    repeat_gesture: int | None
    omit: tuple[tuple[int, int], ...]
    recording: str
    channel_order: str
    volume_conductor: str
    n_grids: int = _DEFAULT_GRIDS
    grid: tuple[int, int] = _DEFAULT_GRID

    @property
    def rows(self) -> int:
        return self.grid[0]

    @property
    def cols(self) -> int:
        return self.grid[1]

    @property
    def n_electrodes(self) -> int:
        """Electrodes per grid."""
        return self.grid[0] * self.grid[1]

    def __post_init__(self) -> None:
        def fail(name: str, expected: str) -> None:
            raise ValueError(f"{name}={getattr(self, name)!r}: expected {expected}")

        if (
            isinstance(self.seed, bool)
            or not isinstance(self.seed, int | np.integer)
            or self.seed < 0
        ):
            fail("seed", "a non-negative integer")
        if not 1 <= self.n_gestures <= N_GESTURES:
            fail("n_gestures", f"an integer in 1..{N_GESTURES} (the database's class labels)")
        if not 1 <= self.n_repetitions <= N_REPETITIONS:
            fail("n_repetitions", f"an integer in 1..{N_REPETITIONS}")
        if not self.fs > 0:
            fail("fs", "a positive sampling rate in Hz")
        if not self.movement_s >= 0.5:
            fail("movement_s", "at least 0.5 s")
        if not self.rest_s >= 0.5:
            fail("rest_s", "at least 0.5 s (the release lags the cue by up to 0.3 s)")
        if self.n_compartments < 1:
            fail("n_compartments", "at least 1 compartment per grid")
        if self.motor_units < 1:
            fail("motor_units", "at least 1 motor unit per compartment")
        for name in ("noise_rms", "powerline_rms", "powerline_hz", "variability"):
            if not getattr(self, name) >= 0:
                fail(name, "a non-negative number")
        if self.recording not in RECORDINGS:
            fail("recording", f"one of {RECORDINGS}")
        if self.volume_conductor not in VOLUME_CONDUCTORS:
            fail("volume_conductor", f"one of {tuple(VOLUME_CONDUCTORS)}")
        if self.channel_order not in CHANNEL_ORDERS:
            fail("channel_order", f"one of {CHANNEL_ORDERS}")
        if isinstance(self.n_grids, bool) or not isinstance(self.n_grids, int | np.integer) or self.n_grids < 1:
            fail("n_grids", "a positive integer (grids of the array)")
        if len(self.grid) != 2 or not all(n >= 1 for n in self.grid):
            fail("grid", "[rows, cols]: two positive integers (electrodes per grid)")
        if self.repeat_gesture is not None and not 1 <= self.repeat_gesture <= self.n_gestures:
            fail("repeat_gesture", f"None or a class label in 1..{self.n_gestures}")
        for pair in self.omit:
            if not (1 <= pair[0] <= self.n_gestures and 1 <= pair[1] <= self.n_repetitions):
                fail(
                    "omit",
                    f"(class, repetition) pairs within 1..{self.n_gestures} x 1..{self.n_repetitions}",
                )

    @property
    def movement_samples(self) -> int:
        return seconds_to_samples(self.movement_s, self.fs)

    @property
    def rest_samples(self) -> int:
        return seconds_to_samples(self.rest_s, self.fs)

    def schedule(self) -> list[tuple[int, int]]:
        """(class, repetition) of each movement in recording order.

        The database's protocol: each gesture's repetitions in a row, gesture
        after gesture; ``repeat_gesture`` appends that gesture's repetitions
        once more (the database's repeated movement), ``omit`` drops pairs.
        """
        order = [
            (g, r) for g in range(1, self.n_gestures + 1) for r in range(1, self.n_repetitions + 1)
        ]
        if self.repeat_gesture is not None:
            order += [(self.repeat_gesture, r) for r in range(1, self.n_repetitions + 1)]
        omitted = set(self.omit)
        return [pair for pair in order if pair not in omitted]


def _make_settings(seed: int, kwargs: dict) -> _Settings:
    bound = inspect.signature(simulate_recording).bind(seed, **kwargs)
    bound.apply_defaults()
    values = dict(bound.arguments)
    values["seed"] = (
        int(values["seed"]) if isinstance(values["seed"], np.integer) else values["seed"]
    )
    values["fs"] = float(values["fs"])
    values["omit"] = tuple((int(c), int(r)) for c, r in values["omit"])
    try:
        grid = tuple(int(n) for n in values["grid"])
    except (TypeError, ValueError):
        raise ValueError(f"grid={values['grid']!r}: expected [rows, cols]: two positive integers") from None
    if any(g != float(n) for g, n in zip(grid, values["grid"], strict=False)):
        raise ValueError(f"grid={values['grid']!r}: expected [rows, cols]: two positive integers")
    values["grid"] = grid
    return _Settings(**values)


def recording_settings(seed: int, **kwargs: object) -> dict:
    """The fully resolved simulator settings as a JSON-able dict (defaults filled in).

    This is what :func:`write_subject_file` stores in the file and what
    :func:`ensure_subject_file` compares against.
    """
    settings = _make_settings(seed, kwargs)
    values = {f: getattr(settings, f) for f in settings.__dataclass_fields__}
    values["omit"] = [list(pair) for pair in settings.omit]
    values["grid"] = list(settings.grid)
    # The database's array is the default and is not stored, so the settings of
    # a two 8x8 grid file are what they were before the array was a setting.
    if settings.n_grids == _DEFAULT_GRIDS:
        del values["n_grids"]
    if settings.grid == _DEFAULT_GRID:
        del values["grid"]
    return values


def settings_geometry(seed: int = 0, **kwargs: object) -> ArrayGeometry:
    """The array a subject file written with these settings holds.

    Two grids are named like the database's (extensors, flexors: variables
    ``emg_extensors``, ``emg_flexors``), any other number ``grid1``, ``grid2``,
    ... (``emg_grid1``, ...); a monopolar recording has no channel order.
    """
    s = _make_settings(seed, kwargs)
    names = DATABASE_GRID_NAMES if s.n_grids == 2 else tuple(f"grid{g + 1}" for g in range(s.n_grids))
    order = s.channel_order if s.recording == "differential" else None
    return ArrayGeometry(s.n_grids, s.rows, s.cols, s.fs, s.recording, names, order)


@dataclass(frozen=True)
class _Anatomy:
    """Subject-level draws shared by every block of a recording."""

    mu_grid: np.ndarray  # (n_mu,) grid of each MU
    mu_comp: np.ndarray  # (n_mu,) compartment (0..n_grids*n_compartments-1)
    mu_xy: np.ndarray  # (n_mu, 2) position under the grid, mm (x across, y along fibres)
    mu_depth: np.ndarray  # (n_mu,) depth below the skin, mm
    mu_threshold: np.ndarray  # (n_mu,) recruitment threshold (drive units)
    mu_amp: np.ndarray  # (n_mu,) amplitude scale, mV
    mu_sigma_s: np.ndarray  # (n_mu,) waveform width, s
    mu_rate_max: np.ndarray  # (n_mu,) peak firing rate, Hz
    activation: np.ndarray  # (n_gestures, n_comp) gesture drive of each compartment
    delay_s: np.ndarray  # (n_gestures, n_comp) onset delay of each compartment
    force_map: np.ndarray  # (n_comp, N_FORCE)
    noise_rms: np.ndarray  # (n_grids*rows*cols,) per-channel noise level, mV
    line_amp: np.ndarray  # (n_grids*rows*cols,) 50 Hz amplitude, mV
    line_phase: np.ndarray  # (n_grids*rows*cols,) rad
    comp_sigma: float  # per-repetition log-gain spread of each compartment
    volume_conductor: str  # key of VOLUME_CONDUCTORS


def _draw_anatomy(s: _Settings) -> _Anatomy:
    rng = np.random.default_rng(np.random.SeedSequence(s.seed, spawn_key=(0,)))
    n_comp = s.n_grids * s.n_compartments
    conductor = VOLUME_CONDUCTORS[s.volume_conductor]
    fat_mm = rng.uniform(*conductor.fat_mm)
    # Compartments side by side across the forearm (x, the grid's width),
    # anywhere in the middle of its length (y, along the fibres: 15..55 mm of
    # the 70 mm of an 8-row grid, the same share of a longer one; the scale is
    # exactly 1 there, so the database's draws are unchanged).
    along = (s.rows - 1) / 7
    across = np.tile(np.linspace(0.0, (s.cols - 1) * IED_MM, s.n_compartments), s.n_grids)
    comp_x = across + rng.normal(0.0, 4.0, n_comp)
    comp_y = rng.uniform(1.5 * IED_MM * along, 5.5 * IED_MM * along, n_comp)
    comp_depth = rng.uniform(*conductor.depth_mm, n_comp)

    mu_comp = np.repeat(np.arange(n_comp), s.motor_units)
    n_mu = mu_comp.size
    mu_xy = np.stack([comp_x[mu_comp], comp_y[mu_comp]], axis=1) + rng.normal(
        0.0, [3.0, 6.0], (n_mu, 2)
    )
    mu_depth = fat_mm + np.clip(comp_depth[mu_comp] + rng.normal(0.0, 1.5, n_mu), 0.5, None)
    size = rng.uniform(0.0, 1.0, n_mu)  # 0 = smallest MU of the pool
    mu_threshold = 0.6 * size**2  # most MUs are small and recruited early
    mu_amp = 0.08 * np.exp(1.2 * size) * rng.lognormal(0.0, 0.25, n_mu)
    mu_sigma_s = (1.2 + 0.1 * mu_depth) * 1e-3 * rng.lognormal(0.0, 0.1, n_mu)
    mu_rate_max = rng.uniform(25.0, 35.0, n_mu)

    # Gestures as sparse combinations of muscle synergies spanning both grids:
    # shared synergies make gestures overlap the way real ones do.
    n_syn = max(3, n_comp)
    synergies = rng.gamma(0.5, 1.0, (n_syn, n_comp))
    synergies /= synergies.max(axis=1, keepdims=True)
    weights = np.zeros((s.n_gestures, n_syn))
    for g in range(s.n_gestures):
        chosen = rng.choice(n_syn, size=rng.integers(1, 4), replace=False)
        weights[g, chosen] = rng.uniform(0.4, 1.0, chosen.size)
    own = rng.gamma(0.6, 0.4, (s.n_gestures, n_comp))  # idiosyncratic part of each gesture
    activation = weights @ synergies + own
    activation *= rng.uniform(0.35, 0.8, (s.n_gestures, 1)) / activation.max(axis=1, keepdims=True)
    activation += rng.uniform(0.0, 0.04, (s.n_gestures, n_comp))  # co-contraction
    delay_s = rng.uniform(0.0, 0.1, (s.n_gestures, n_comp))
    force_map = rng.gamma(0.5, 1.0, (n_comp, N_FORCE))

    n_ch = s.n_grids * s.n_electrodes
    noise_rms = s.noise_rms * rng.lognormal(0.0, 0.25, n_ch)
    line_amp = s.powerline_rms * np.sqrt(2.0) * rng.uniform(0.5, 1.5, n_ch)
    line_phase = rng.uniform(0, 2 * np.pi) + rng.normal(0.0, 0.3, n_ch)
    return _Anatomy(
        mu_grid=mu_comp // s.n_compartments,
        mu_comp=mu_comp,
        mu_xy=mu_xy,
        mu_depth=mu_depth,
        mu_threshold=mu_threshold,
        mu_amp=mu_amp,
        mu_sigma_s=mu_sigma_s,
        mu_rate_max=mu_rate_max,
        activation=activation,
        delay_s=delay_s,
        force_map=force_map,
        noise_rms=noise_rms,
        line_amp=line_amp,
        line_phase=line_phase,
        comp_sigma=float(rng.uniform(0.08, 0.25)),
        volume_conductor=s.volume_conductor,
    )


def _electrodes_mm(n_rows: int = 8, n_cols: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """x (across, = column c) and y (along the fibres, = row r) of a grid's electrodes.

    Channels are ordered ``c * rows + r``, the order of the files' h5py layout
    ``[c, r, t]``, so a block reshapes to that layout without a transpose.
    """
    cols, rows = np.meshgrid(np.arange(n_cols), np.arange(n_rows), indexing="ij")
    return cols.reshape(-1) * IED_MM, rows.reshape(-1) * IED_MM  # (cols, rows) -> (cols*rows,)


def _spike_trains(
    rate_hz: np.ndarray, dt_s: float, fs: float, n_times: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spike trains of each MU for a firing-rate trajectory.

    A MU fires whenever its integrated rate (phase, in expected spikes)
    crosses the next of a series of thresholds spaced by gamma-distributed
    increments of mean 1 (CV 0.15): intervals follow the rate with realistic
    irregularity. The rate is given on a coarse grid (it changes slowly);
    crossing times are interpolated exactly within each coarse step, where
    the phase is linear.

    Parameters
    ----------
    rate_hz : ndarray, shape (n_coarse, n_mu)
        Firing rate over consecutive coarse steps of ``dt_s`` seconds.
    dt_s, fs : float
        Coarse step and sampling rate.
    n_times : int
        Samples covered (``n_coarse * dt_s * fs``, rounded).
    rng : Generator

    Returns
    -------
    mu, sample : ndarray of int64, shape (n_spikes,)
        Firing MU and sample of each discharge.
    amplitude : ndarray of float64, shape (n_spikes,)
        Discharge amplitude, about 1 (small discharge-to-discharge variation).
    """
    n_coarse, n_mu = rate_hz.shape
    edges = np.zeros((n_coarse + 1, n_mu))
    np.cumsum(rate_hz * dt_s, axis=0, out=edges[1:])  # phase at the coarse step edges
    n_max = int(np.ceil(edges[-1].max())) + 2
    shape_k = 1.0 / _ISI_CV**2
    steps = rng.gamma(shape_k, 1.0 / shape_k, (n_max, n_mu))
    steps[0] = rng.uniform(0.0, 1.0, n_mu)  # random phase at recruitment: no synchrony
    thresholds = np.cumsum(steps, axis=0)
    # Search every MU at once: offset MU m's phase and thresholds by m*big so
    # the columns, laid end to end, form one increasing sequence.
    big = max(edges[-1].max(), thresholds[-1].max()) + 10.0
    offset = big * np.arange(n_mu)
    flat_phase = (edges + offset).T.reshape(-1)  # (n_mu, n_coarse+1) -> (n_mu*(n_coarse+1),)
    flat_thr = (thresholds + offset).T.reshape(-1)  # (n_mu, n_max) -> (n_mu*n_max,)
    idx = np.searchsorted(flat_phase, flat_thr)
    mu = np.repeat(np.arange(n_mu), n_max)
    j = idx - mu * (n_coarse + 1)  # first edge of MU m at or past the threshold
    hit = (j >= 1) & (j <= n_coarse)
    j, mu, thr = j[hit], mu[hit], flat_thr[hit] - offset[mu[hit]]
    before = edges[j - 1, mu]
    time_s = (j - 1 + (thr - before) / (edges[j, mu] - before)) * dt_s
    sample = np.minimum((time_s * fs).astype(np.int64), n_times - 1)
    return mu, sample, rng.lognormal(0.0, 0.05, sample.size)


def _waveforms(sigma_s: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Triphasic and biphasic waveforms of each MU, shape (n_mu, n_taps) each, and the centre tap."""
    half = int(np.ceil(4.0 * sigma_s.max() * fs))
    t = np.arange(-half, half + 1)[None, :] / fs / sigma_s[:, None]  # (n_mu, n_taps), in widths
    gauss = np.exp(-0.5 * t**2)
    triphasic = (1.0 - t**2) * gauss  # Hermite-Gauss order 2, peak 1
    biphasic = -t * gauss * np.exp(0.5)  # Hermite-Gauss order 1, peak 1
    return triphasic.astype(np.float32), biphasic.astype(np.float32), half


def _mu_sources(
    spikes: tuple[np.ndarray, np.ndarray, np.ndarray],
    kernels: tuple[np.ndarray, ...],
    half: int,
    n_times: int,
) -> list[np.ndarray]:
    """Each MU's spike train convolved with each of its kernels, taps centred on the spike.

    Spikes are sparse (a few percent of the samples), so each discharge's
    taps are scattered with one ``bincount`` per kernel: cheaper than an FFT
    convolution of the dense trains.

    Parameters
    ----------
    spikes : (mu, sample, amplitude)
        As returned by :func:`_spike_trains`.
    kernels : tuple of ndarray, each shape (n_mu, 2*half + 1)
    half : int
        Centre tap.
    n_times : int

    Returns
    -------
    list of ndarray of float32, each shape (n_mu, n_times)
    """
    mu, sample, amplitude = spikes
    n_mu = kernels[0].shape[0]
    pos = sample[:, None] + np.arange(-half, half + 1)[None, :]  # (n_spikes, n_taps)
    inside = (pos >= 0) & (pos < n_times)
    flat = (mu[:, None] * n_times + pos)[inside]
    return [
        np.bincount(flat, (amplitude[:, None] * k[mu])[inside], minlength=n_mu * n_times)
        .astype(np.float32)
        .reshape(n_mu, n_times)  # (n_mu*n_times,) -> (n_mu, n_times)
        for k in kernels
    ]


def _spatial_maps(
    a: _Anatomy, shift_mm: np.ndarray, grid: tuple[int, int] = _DEFAULT_GRID
) -> tuple[np.ndarray, np.ndarray]:
    """Amplitude of each MU's two waveform components at its grid's electrodes, (n_mu, rows*cols) each."""
    ex, ey = _electrodes_mm(*grid)
    dx = ex[None, :] + shift_mm[a.mu_grid, 0:1] - a.mu_xy[:, 0:1]
    dy = ey[None, :] + shift_mm[a.mu_grid, 1:2] - a.mu_xy[:, 1:2]
    h = a.mu_depth[:, None]
    anisotropy = VOLUME_CONDUCTORS[a.volume_conductor].anisotropy
    rho2 = dx**2 + (dy / anisotropy) ** 2
    main = a.mu_amp[:, None] * (_H_REF_MM / h) * (1.0 + rho2 / h**2) ** (-_DECAY_POWER / 2)
    # The biphasic share flips sign across the MU along the fibres: the
    # potential travels away from the end-plate in both directions.
    shape = _BIPHASIC * main * np.tanh(dy / (anisotropy * h))
    return main.astype(np.float32), shape.astype(np.float32)


@dataclass
class _Block:
    start: int
    emg: np.ndarray  # (n_grids, cols, rows, n) float32 in the files' h5py layout [grid][c, r, t]
    labels: np.ndarray  # (4, n) float64: class, repetition, adjusted_class, adjusted_repetition
    force: np.ndarray  # (N_FORCE, n) float64

    @property
    def n(self) -> int:
        return self.emg.shape[-1]


def _background(
    s: _Settings, a: _Anatomy, start: int, n: int, rng: np.random.Generator
) -> np.ndarray:
    """Electrode noise plus power-line interference, (n_grids*rows*cols, n) float32."""
    out = rng.standard_normal((a.noise_rms.size, n), dtype=np.float32)
    out *= a.noise_rms.astype(np.float32)[:, None]
    if s.powerline_rms > 0:
        # The phase runs on the recording's clock, continuous across blocks;
        # sin(wt + p) = sin(wt) cos(p) + cos(wt) sin(p) keeps it to two sines.
        wt = 2 * np.pi * s.powerline_hz * (start + np.arange(n)) / s.fs
        out += (a.line_amp * np.cos(a.line_phase)).astype(np.float32)[:, None] * np.sin(wt).astype(
            np.float32
        )
        out += (a.line_amp * np.sin(a.line_phase)).astype(np.float32)[:, None] * np.cos(wt).astype(
            np.float32
        )
    return out


def _movement(
    s: _Settings, a: _Anatomy, cls: int, rep: int, start: int, rng: np.random.Generator
) -> _Block:
    """One repetition: the cued movement followed by rest."""
    move_n, n = s.movement_samples, s.movement_samples + s.rest_samples
    n_comp = a.activation.shape[1]
    v = s.variability
    labels = np.zeros((4, n))
    labels[0, :move_n], labels[1, :move_n] = cls, rep
    onset = seconds_to_samples(rng.uniform(*_REACTION_S), s.fs)
    offset = move_n + seconds_to_samples(rng.uniform(*_REACTION_S), s.fs)
    labels[2, onset:offset], labels[3, onset:offset] = cls, rep

    gain = a.activation[cls - 1] * np.exp(
        rng.normal(0.0, 0.15 * v) + rng.normal(0.0, a.comp_sigma * v, n_comp)
    )
    delay = np.clip(a.delay_s[cls - 1] + rng.normal(0.0, 0.02 * v, n_comp), 0.0, None)
    ramp_s = rng.uniform(0.3, 0.8) * rng.uniform(0.8, 1.2, n_comp)
    shift_mm = rng.normal(0.0, 1.0 * v, (s.n_grids, 2))
    t_on = onset / s.fs - _LEAD_S + delay  # (n_comp,) start of each compartment's rise
    t_off = offset / s.fs  # every compartment is silent at the adjusted offset

    tri, bi, half = _waveforms(a.mu_sigma_s, s.fs)
    lo = max(0, int(np.floor(t_on.min() * s.fs)) - half - 1)
    hi = min(n, offset + half + 1)
    # The drive changes over tenths of a second: evaluate it on a 5 ms grid
    # (spike times are still exact to the sample, see _spike_trains).
    n_coarse = int(np.ceil((hi - lo) / s.fs / _COARSE_S))
    t = (
        lo / s.fs + (np.arange(n_coarse)[:, None] + 0.5) * _COARSE_S
    )  # (n_coarse, 1) s into the block
    envelope = _smoothstep((t - t_on) / ramp_s) * (
        1.0 - _smoothstep((t - t_off + _RAMP_DOWN_S) / _RAMP_DOWN_S)
    )
    # Slow force fluctuation (~1-3 Hz) so the drive is not a flat plateau.
    freqs = rng.uniform(0.5, 3.0, (3, n_comp))
    phases = rng.uniform(0, 2 * np.pi, (3, n_comp))
    wobble = 1.0 + 0.03 * np.sin(2 * np.pi * freqs[None] * t[:, :, None] + phases[None]).sum(axis=1)
    drive = gain * envelope * wobble  # (n_coarse, n_comp)

    mu_drive = drive[:, a.mu_comp] - a.mu_threshold  # (n_coarse, n_mu), > 0 once recruited
    slope = (a.mu_rate_max - _RATE_MIN_HZ) / 0.5  # peak rate at 0.5 above threshold
    rate = np.where(mu_drive > 0, np.minimum(_RATE_MIN_HZ + slope * mu_drive, a.mu_rate_max), 0.0)
    spikes = _spike_trains(rate, _COARSE_S, s.fs, hi - lo, rng)
    src_tri, src_bi = _mu_sources(spikes, (tri, bi), half, hi - lo)
    main, shape = _spatial_maps(a, shift_mm, s.grid)

    # (grids * k, n) -> (grids, k, n), k = rows * cols electrodes per grid
    emg = _background(s, a, start, n, rng).reshape(s.n_grids, s.n_electrodes, n)
    for g in range(s.n_grids):
        sel = a.mu_grid == g
        maps = np.concatenate([main[sel], shape[sel]], axis=0)  # (2*n_mu_g, k)
        sources = np.concatenate([src_tri[sel], src_bi[sel]], axis=0)  # (2*n_mu_g, n_active)
        emg[g, :, lo:hi] += maps.T @ sources  # (k, n_active)

    force = rng.normal(0.0, 0.002, (N_FORCE, n))
    t_samples = np.arange(lo, hi) / s.fs
    coarse_force = drive @ a.force_map  # (n_coarse, N_FORCE)
    for k in range(N_FORCE):
        force[k, lo:hi] += np.interp(t_samples, t[:, 0], coarse_force[:, k])
    return _Block(
        start=start, emg=emg.reshape(s.n_grids, s.cols, s.rows, n), labels=labels, force=force
    )  # k -> (cols, rows)


def _rest(s: _Settings, a: _Anatomy, start: int, n: int, rng: np.random.Generator) -> _Block:
    emg = _background(s, a, start, n, rng).reshape(
        s.n_grids, s.cols, s.rows, n
    )  # (grids * k, n) -> (grids, cols, rows, n)
    return _Block(
        start=start, emg=emg, labels=np.zeros((4, n)), force=rng.normal(0.0, 0.002, (N_FORCE, n))
    )


def _block_rng(s: _Settings, i: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(s.seed, spawn_key=(1, i)))


def _block_start(s: _Settings, i: int) -> int:
    """First sample of block ``i`` (0: the lead-in rest, i >= 1: movement i with its rest)."""
    return 0 if i == 0 else s.rest_samples + (i - 1) * (s.movement_samples + s.rest_samples)


def _contact_blocks(s: _Settings, which: Sequence[int] | None = None) -> Iterator[_Block]:
    """The contacts' (monopolar) recording block by block.

    A lead-in rest, then one block per movement; each block has its own
    random stream, so ``which`` (block numbers, increasing) regenerates any
    of them alone, identical to the whole recording's.
    """
    a = _draw_anatomy(s)
    schedule = s.schedule()
    for i in range(len(schedule) + 1) if which is None else which:
        if i == 0:
            yield _rest(s, a, 0, s.rest_samples, _block_rng(s, 0))
        else:
            cls, rep = schedule[i - 1]
            yield _movement(s, a, cls, rep, _block_start(s, i), _block_rng(s, i))


def _derive(s: _Settings, block: _Block) -> _Block:
    """The block as the file records it: contacts differentiated unless ``recording`` is monopolar."""
    if s.recording == "monopolar":
        return block
    # (grids, cols, rows, n) -> the derivation's (grids, n, rows, cols) and back.
    emg = differentiate(block.emg.transpose(0, 3, 2, 1), s.channel_order).transpose(0, 3, 2, 1)
    return _Block(start=block.start, emg=emg, labels=block.labels, force=block.force)


def _blocks(s: _Settings) -> Iterator[_Block]:
    """The recording as written, block by block."""
    for block in _contact_blocks(s):
        yield _derive(s, block)


def _kwargs(s: _Settings) -> dict:
    """The simulator keywords (all but the seed) that made ``s``."""
    return {f: getattr(s, f) for f in s.__dataclass_fields__ if f != "seed"}


def _n_total(s: _Settings) -> int:
    return s.rest_samples + len(s.schedule()) * (s.movement_samples + s.rest_samples)


def simulate_recording(
    seed: int,
    *,
    n_gestures: int = 65,
    n_repetitions: int = 5,
    fs: float = 2048.0,
    movement_s: float = 3.0,
    rest_s: float = 2.0,
    n_compartments: int = 8,
    motor_units: int = 12,
    noise_rms: float = 0.003,
    powerline_rms: float = 0.002,
    powerline_hz: float = 50.0,
    variability: float = 1.0,
    repeat_gesture: int | None = None,
    omit: Sequence[tuple[int, int]] = (),
    recording: str = "differential",
    channel_order: str = "column-major",
    volume_conductor: str = "calibrated",
    n_grids: int = 2,
    grid: Sequence[int] = (8, 8),
) -> dict[str, np.ndarray]:
    """Simulate one subject's session in the database's variables and h5py layout.

    The session is a rest of ``rest_s``, then for each gesture (class 1..
    ``n_gestures``) its ``n_repetitions`` repetitions in a row, each a cued
    movement of ``movement_s`` followed by ``rest_s`` of rest. The full-size
    default (65 gestures x 5 repetitions at 2048 Hz) is 1630 s, 3.3 M samples;
    the real sessions are longer, the defaults keep a synthetic subject at
    1.7 GB of float32 in memory. For the demo on a small CPU,
    ``n_gestures=12, fs=1024`` keeps the simulation short.

    Parameters
    ----------
    seed : int
        Subject seed; the same seed and settings give identical arrays.
    n_gestures : int
        Gestures 1..n_gestures of the database's 65.
    n_repetitions : int
        Repetitions per gesture, at most 5.
    fs : float
        Sampling rate in Hz.
    movement_s, rest_s : float
        Duration of each cued movement and of the rest after it.
    n_compartments : int
        Muscle compartments under each grid.
    motor_units : int
        Motor units per compartment.
    noise_rms : float
        Electrode noise level (mV RMS, varies +-25% between channels).
    powerline_rms, powerline_hz : float
        Residual power-line interference (mV RMS) and its frequency.
    variability : float
        Scale of the repetition-to-repetition variability (effort, per-compartment
        gain, timing, grid shift); 0 repeats each gesture identically but for
        the firing and the noise.
    repeat_gesture : int, optional
        Class label whose repetitions are recorded a second time at the end,
        like the database's repeated movement (the loader keeps the first).
    omit : sequence of (int, int)
        (class, repetition) pairs left out of the session, like the pairs
        missing from some database files.
    recording : {"differential", "monopolar"}
        What the EMG variables hold. ``"differential"`` (the database's
        recording): single differences of neighbouring contacts along the
        channel index, see :mod:`robustemg.data.derivation`;
        ``"monopolar"``: the contacts' potentials themselves (what
        :func:`monopolar_contacts` returns).
    channel_order : {"column-major", "row-major"}
        Where channel index k sits on the grid for the derivation (see
        :func:`robustemg.data.derivation.channel_order_table`); the default is
        MATLAB's column-major reshape, an assumption about the database.
    volume_conductor : {"calibrated", "smooth"}
        Spread of the potentials (fat, source depths, anisotropy):
        ``"calibrated"`` matches a real array's neighbour correlations,
        ``"smooth"`` is the earlier, more redundant field (with
        ``noise_rms=0.004`` it is simulator version 2's signal).
    n_grids : int
        Grids of the array (the database: 2, the extensor and flexor grids).
    grid : (int, int)
        Electrodes per grid, ``[rows, cols]`` (rows along the fibres, 10 mm
        apart like the columns), e.g. ``[16, 4]`` for a FlexEMG-like array.
        The compartments spread across the grid's width and the middle of its
        length. The default two 8 x 8 grids give the database's array (and
        the same signal as before these settings existed).

    Returns
    -------
    dict of str to ndarray
        ``emg_extensors``, ``emg_flexors`` (two grids; else ``emg_grid1``, ...,
        see :func:`settings_geometry`): float32 ``(cols, rows, N)`` (``(8, 8, N)``
        on the database's grids) as h5py sees the files, i.e. ``[c, r, t]`` =
        MATLAB ``emg(t, r, c)``, in mV;
        ``class``, ``repetition``, ``adjusted_class``, ``adjusted_repetition``:
        float64 ``(1, N)``; ``force``: float64 ``(5, N)`` (MATLAB
        ``[N, 5]``); ``fs``: float64 ``(1, 1)``.

    Raises
    ------
    ValueError
        For a setting out of range, naming it.
    """
    settings = dict(locals())
    del settings["seed"]
    return _collect(_make_settings(seed, settings))


def _collect(s: _Settings) -> dict[str, np.ndarray]:
    n_total = _n_total(s)
    variables = emg_variables(settings_geometry(s.seed, **_kwargs(s)))
    out: dict[str, np.ndarray] = {
        name: np.empty((s.cols, s.rows, n_total), dtype=np.float32) for name in variables
    }
    label_names = ("class", "repetition", "adjusted_class", "adjusted_repetition")
    out.update({name: np.zeros((1, n_total)) for name in label_names})
    out["force"] = np.empty((N_FORCE, n_total))
    out["fs"] = np.array([[s.fs]])
    with _one_blas_thread():
        for block in _blocks(s):
            a, b = block.start, block.start + block.n
            for g, name in enumerate(variables):
                out[name][:, :, a:b] = block.emg[g]
            for k, name in enumerate(label_names):
                out[name][0, a:b] = block.labels[k]
            out["force"][:, a:b] = block.force
    return out


def monopolar_contacts(seed: int, start: int, stop: int, **kwargs: object) -> np.ndarray:
    """The contacts' monopolar potentials over samples ``start:stop`` of a subject's recording.

    What the electrodes see before the derivation, for the same seed and
    settings as the subject file (``recording`` and ``channel_order`` do not
    change the contacts). A fault injected here and differentiated with
    :func:`robustemg.data.derivation.differentiate` reaches the channels the
    database would show it on. Only the blocks (movements) overlapping the
    range are simulated.

    Parameters
    ----------
    seed : int
        Subject seed, as given to :func:`write_subject_file`.
    start, stop : int
        Sample range of the recording, ``0 <= start < stop <= N``.
    **kwargs
        Settings of :func:`simulate_recording`.

    Returns
    -------
    ndarray of float32, shape (n_grids, stop - start, rows, cols)
        The loader's layout ``[grid, t, r, c]`` (grid 0 extensors), in mV.

    Raises
    ------
    ValueError
        For a range outside the recording, or a bad setting.
    """
    s = _make_settings(seed, kwargs)
    n_total = _n_total(s)
    start, stop = int(start), int(stop)
    if not 0 <= start < stop <= n_total:
        raise ValueError(
            f"start={start}, stop={stop}: expected 0 <= start < stop <= {n_total} "
            "(the recording's samples)"
        )
    n_blocks = len(s.schedule()) + 1
    starts = np.array([_block_start(s, i) for i in range(n_blocks)] + [n_total])
    first = int(np.searchsorted(starts, start, side="right")) - 1
    last = int(np.searchsorted(starts, stop, side="left")) - 1
    out = np.empty((s.n_grids, stop - start, s.rows, s.cols), dtype=np.float32)
    with _one_blas_thread():
        for block in _contact_blocks(s, range(first, last + 1)):
            a, b = max(start, block.start), min(stop, block.start + block.n)
            # (grids, cols, rows, n) -> (grids, n, rows, cols)
            out[:, a - start : b - start] = block.emg[
                ..., a - block.start : b - block.start
            ].transpose(0, 3, 2, 1)
    return out


def monopolar_segments(
    seed: int, first: Sequence[int] | np.ndarray, n_samples: int, **kwargs: object
) -> np.ndarray:
    """The contacts under each segment a loader table describes, padded like the loader.

    Parameters
    ----------
    seed : int
        Subject seed.
    first : sequence of int, shape (n_segments,)
        First sample of each segment, context included
        (:attr:`robustemg.data.SegmentTable.first`; may be negative).
    n_samples : int
        Samples per segment (:attr:`SegmentTable.n_samples`).
    **kwargs
        Settings of :func:`simulate_recording`.

    Returns
    -------
    ndarray of float32, shape (n_segments, n_grids, n_samples, rows, cols)
        Monopolar contacts in the layout of :meth:`SubjectReader.read`;
        samples past the recording's edges reflect the segment about its
        edge, as the loader pads them, so differentiating this array gives
        exactly what the loader reads from the differential file.
    """
    s = _make_settings(seed, kwargs)
    n_total = _n_total(s)
    first = np.asarray(first, dtype=np.int64).reshape(-1)
    out = np.empty((first.size, s.n_grids, int(n_samples), s.rows, s.cols), dtype=np.float32)
    for k, lo in enumerate(first.tolist()):
        hi = lo + int(n_samples)
        a, b = max(lo, 0), min(hi, n_total)
        contacts = monopolar_contacts(seed, a, b, **kwargs)
        if lo < 0 or hi > n_total:
            contacts = np.pad(contacts, ((0, 0), (a - lo, hi - b), (0, 0), (0, 0)), mode="reflect")
        out[k] = contacts
    return out


def write_subject_file(
    path: str | Path, seed: int, *, dtype: str = "float32", **kwargs: object
) -> Path:
    """Simulate a subject and write it as a MATLAB v7.3 file that :func:`load_subject` reads.

    The file is HDF5 with MATLAB's 512-byte user block and header, one
    contiguous dataset per variable in the h5py shapes of the database
    (``emg_*`` ``(cols, rows, N)``: ``(8, 8, N)`` on the database's grids; labels ``(1, N)``, ``force`` ``(5, N)``, ``fs``
    ``(1, 1)``) with MATLAB class attributes, and the settings as JSON in the
    root attribute ``robustemg_synthetic``. The recording is generated and
    written block by block, so memory stays at one block whatever its length;
    it is written to a temporary file in the same folder and moved into place,
    so a reader never sees a half-written file.

    Parameters
    ----------
    path : str or Path
        Destination, e.g. ``data/s1.mat``; its folder is created if missing.
    seed : int
        Subject seed.
    dtype : {"float32", "float64"}
        Storage type of the signals. The simulator computes in float32 and
        the loader returns float32, so float32 (the default) loses nothing
        and halves the file and its writing time; ``"float64"`` stores them
        like the database does.
    **kwargs
        Settings of :func:`simulate_recording`.

    Returns
    -------
    Path
        ``path``.
    """
    if dtype not in ("float64", "float32"):
        raise ValueError(f"dtype={dtype!r}: expected 'float32' or 'float64'")
    s = _make_settings(seed, kwargs)
    settings = recording_settings(seed, **kwargs)
    meta = {
        "generator": __name__,
        "version": SIMULATOR_VERSION,
        "dtype": dtype,
        "settings": settings,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A unique name in the same folder (os.replace is atomic within a file
    # system); h5py creates it with the usual umask permissions, which
    # tempfile.mkstemp's 0600 would not give.
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:12]}.tmp"
    try:
        _write_hdf5(tmp, s, dtype, json.dumps(meta, sort_keys=True))
        write_mat73_header(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _write_hdf5(path: Path, s: _Settings, dtype: str, meta_json: str) -> None:
    n_total = _n_total(s)
    matlab_class = np.bytes_("double" if dtype == "float64" else "single")
    label_names = ("class", "repetition", "adjusted_class", "adjusted_repetition")
    with h5py.File(path, "w", userblock_size=USERBLOCK_BYTES) as f:
        f.attrs[SETTINGS_ATTRIBUTE] = meta_json
        variables = emg_variables(settings_geometry(s.seed, **_kwargs(s)))
        emg = [f.create_dataset(name, shape=(s.cols, s.rows, n_total), dtype=dtype) for name in variables]
        labels = [
            f.create_dataset(name, shape=(1, n_total), dtype="float64") for name in label_names
        ]
        force = f.create_dataset("force", shape=(N_FORCE, n_total), dtype="float64")
        fs = f.create_dataset("fs", data=np.array([[s.fs]]))
        for ds in emg:
            ds.attrs["MATLAB_class"] = matlab_class
        for ds in [*labels, force, fs]:
            ds.attrs["MATLAB_class"] = np.bytes_("double")
        with _one_blas_thread():
            for block in _blocks(s):
                a, b = block.start, block.start + block.n
                for g, ds in enumerate(emg):
                    ds[:, :, a:b] = block.emg[g]
                for k, ds in enumerate(labels):
                    ds[0, a:b] = block.labels[k]
                force[:, a:b] = block.force


def _stored_meta(path: Path) -> dict | None:
    try:
        with h5py.File(path, "r") as f:
            return json.loads(f.attrs[SETTINGS_ATTRIBUTE])
    except (OSError, KeyError, ValueError, TypeError):
        return None


def written_by_simulator(path: str | Path) -> bool:
    """Whether ``path`` is a subject file this simulator wrote (any version or settings).

    Only such a file may be replaced by :func:`ensure_subject_file`; a database
    recording, a foreign or an unreadable file is never written over.
    """
    meta = _stored_meta(Path(path))
    return isinstance(meta, dict) and meta.get("generator") == __name__


def file_contacts(path: str | os.PathLike[str], first: Sequence[int] | np.ndarray, n_samples: int) -> np.ndarray | None:
    """The contacts behind segments of a subject file this simulator wrote, from the settings it stores.

    Parameters
    ----------
    path : str or path-like
        A subject file.
    first, n_samples
        The segments, as :class:`robustemg.data.SegmentTable` gives them
        (``first`` context included, may be negative).

    Returns
    -------
    ndarray of float32, shape (n_segments, n_grids, n_samples, 8, 8), or None
        As :func:`monopolar_segments`; None for a file this simulator (at
        :data:`SIMULATOR_VERSION`) did not write, e.g. a database recording,
        whose contacts are unknown.
    """
    meta = _stored_meta(Path(path))
    if meta is None or meta.get("generator") != __name__ or meta.get("version") != SIMULATOR_VERSION:
        return None
    settings = dict(meta["settings"])
    seed = settings.pop("seed")
    return monopolar_segments(seed, first, n_samples, **settings)


def ensure_subject_file(
    folder: str | Path,
    subject: int,
    *,
    seed: int | None = None,
    dtype: str = "float32",
    **kwargs: object,
) -> Path:
    """``folder/s{subject}.mat``, written unless it exists with the same settings.

    The settings (seed, every simulator setting with defaults filled in,
    storage dtype and :data:`SIMULATOR_VERSION`) are compared with those
    stored in the file's ``robustemg_synthetic`` attribute; a missing file,
    or one this simulator wrote with other settings or at another version, is
    (re)written (atomically: a temporary file, then a rename). Any other file
    at that path (a database recording, an unreadable file) is never touched.

    Parameters
    ----------
    folder : str or Path
        Where the subject files live.
    subject : int
        Subject number (the file name).
    seed : int, optional
        Default :func:`default_seed` ``(subject)``, so subjects differ.
    dtype : {"float32", "float64"}
        Storage type of the signals, see :func:`write_subject_file`.
    **kwargs
        Settings of :func:`simulate_recording`.

    Returns
    -------
    Path
        The subject file.

    Raises
    ------
    FileExistsError
        ``folder/s{subject}.mat`` exists and this simulator did not write it.
    """
    seed = default_seed(subject) if seed is None else seed
    path = Path(folder) / f"s{int(subject)}.mat"
    wanted = {
        "generator": __name__,
        "version": SIMULATOR_VERSION,
        "dtype": dtype,
        "settings": recording_settings(seed, **kwargs),
    }
    if path.exists() or path.is_symlink():
        stored = _stored_meta(path) if path.is_file() else None
        if stored == json.loads(json.dumps(wanted, sort_keys=True)):
            return path
        if not (path.is_file() and written_by_simulator(path)):
            # Never write over what the simulator did not write: with data.folder
            # pointing at the real database, s1.mat is a recording, not a cache entry.
            raise FileExistsError(
                f"{path}: exists and was not written by the simulator (no "
                f"{SETTINGS_ATTRIBUTE!r} attribute naming {__name__}); refusing to overwrite "
                "it with synthetic data. Point data.folder (or $ROBUSTEMG_SYNTHETIC_CACHE) "
                "at a folder of its own for the synthetic cache, or remove the file."
            )
    return write_subject_file(path, seed, dtype=dtype, **kwargs)
