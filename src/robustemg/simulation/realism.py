"""Statistics that compare HD-sEMG signals, real or simulated, and a reader for a real array.

The real recordings are the FlexEMG dataset's raw files (A. Moin et al., ISCAS
2018, GPL-3.0), kept outside the project at ``<repo>/../shared/real/flexemg``:
a monopolar 16 x 4 array at 1 kHz, 64 live channels of 96, one trial per file
(5 s rest, four gestures of 5 s, rest). Their electrode pitch is not given, so
spatial statistics are compared in electrode steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.io
import scipy.signal
import scipy.stats

__all__ = [
    "FLEXEMG_FS",
    "RealArray",
    "contact_problems",
    "flexemg_folder",
    "kurtosis",
    "neighbour_correlations",
    "read_flexemg",
    "spectrum_figures",
]

FLEXEMG_FS = 1000.0
_FLEXEMG_LSB_MV = 0.00305176
_FLEXEMG_CHANNELS = 64


def flexemg_folder(repo_root: str | Path) -> Path:
    """Where CI and the worktrees keep the real recordings: ``<repo>/../shared/real/flexemg``."""
    return Path(repo_root).resolve().parent / "shared" / "real" / "flexemg"


def _bandpass(x: np.ndarray, fs: float, band: tuple[float, float], axis: int) -> np.ndarray:
    sos = scipy.signal.butter(4, band, btype="band", fs=fs, output="sos")
    return scipy.signal.sosfiltfilt(sos, x, axis=axis)


def neighbour_correlations(
    segments: np.ndarray,
    fs: float,
    *,
    valid: np.ndarray | None = None,
    offsets: tuple[tuple[int, int], ...] = ((1, 0), (2, 0), (0, 1), (0, 2)),
    band: tuple[float, float] | None = (20.0, 450.0),
) -> dict[tuple[int, int], float]:
    """Median Pearson correlation between electrodes a given grid offset apart.

    Each segment is band-passed (zero phase), the correlation of every pair
    of valid electrodes ``(r, c)`` and ``(r + dr, c + dc)`` is taken within
    each segment, and the median is over all pairs and segments together.

    Parameters
    ----------
    segments : ndarray, shape (n_segments, n_samples, n_rows, n_cols)
        Signals on a rectangular grid (a 8 x 8 grid, the 16 x 4 real array).
    fs : float
        Sampling rate in Hz.
    valid : ndarray of bool, shape (n_rows, n_cols), optional
        Electrodes to use (e.g. without contact problems); all by default.
    offsets : tuple of (dr, dc)
        Grid offsets, non-negative.
    band : (low, high) in Hz, optional
        Band-pass before correlating; ``None`` correlates the signals as given.

    Returns
    -------
    dict of (dr, dc) to float
        Median correlation at each offset (NaN where no pair fits).
    """
    x = np.asarray(segments, dtype=np.float64)
    if x.ndim != 4:
        raise ValueError(
            f"segments: expected (n_segments, n_samples, n_rows, n_cols), got {x.shape}"
        )
    n_seg, n_samples, n_rows, n_cols = x.shape
    valid = np.ones((n_rows, n_cols), dtype=bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != (n_rows, n_cols):
        raise ValueError(f"valid: expected shape {(n_rows, n_cols)}, got {valid.shape}")
    if band is not None:
        x = _bandpass(x, fs, band, axis=1)
    flat = x.reshape(n_seg, n_samples, n_rows * n_cols)  # (n, t, rows, cols) -> (n, t, rows*cols)
    flat = flat - flat.mean(axis=1, keepdims=True)
    flat = flat / np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-30)
    corr = flat.transpose(0, 2, 1) @ flat  # (n, rows*cols, rows*cols)
    out = {}
    for dr, dc in offsets:
        a = [
            (r * n_cols + c, (r + dr) * n_cols + c + dc)
            for r in range(n_rows - dr)
            for c in range(n_cols - dc)
            if valid[r, c] and valid[r + dr, c + dc]
        ]
        if not a:
            out[(dr, dc)] = float("nan")
            continue
        i, j = np.array(a).T
        out[(dr, dc)] = float(np.median(corr[:, i, j]))
    return out


def spectrum_figures(x: np.ndarray, fs: float, *, axis: int = -1) -> dict[str, float]:
    """Spectral peak, median frequency and the share of power in 20-450 Hz.

    Welch's periodogram (0.25 s segments) of each signal, mean removed,
    averaged over all signals.

    Parameters
    ----------
    x : ndarray
        Signals with time along ``axis``.
    fs : float

    Returns
    -------
    dict
        ``peak_hz``, ``median_hz``, ``band_share`` (0..1).
    """
    freqs, psd = scipy.signal.welch(
        np.moveaxis(np.asarray(x, dtype=np.float64), axis, -1), fs=fs, nperseg=int(0.25 * fs)
    )
    psd = psd.reshape(-1, freqs.size).mean(axis=0)
    cum = np.cumsum(psd)
    band = (freqs >= 20) & (freqs <= 450)
    return {
        "peak_hz": float(freqs[np.argmax(psd)]),
        "median_hz": float(freqs[np.searchsorted(cum, cum[-1] / 2)]),
        "band_share": float(psd[band].sum() / psd.sum()),
    }


def kurtosis(x: np.ndarray, fs: float, *, axis: int = -1) -> float:
    """Median excess kurtosis of the band-passed (20-450 Hz) signals (0 for Gaussian noise)."""
    y = _bandpass(np.asarray(x, dtype=np.float64), fs, (20.0, 450.0), axis=axis)
    return float(np.median(scipy.stats.kurtosis(y, axis=axis)))


@dataclass(frozen=True)
class RealArray:
    """The real array's trials, in mV, with its geometry.

    Attributes
    ----------
    raw : ndarray of float64, shape (n_trials, n_samples, 64)
        Electrode channels 1-64 (column k = channel k + 1), mean not removed.
    sequence : ndarray of int64, shape (n_trials, 4)
        Gesture label (1-based, ``labelnames`` order) of each 5 s gesture period.
    arraymap : ndarray of int64, shape (16, 4)
        0-based channel at each array position (rows 1-8 and 9-16 are the two
        halves; the 16-electrode axis is the long one).
    label_names : tuple of str
    gesture_samples, rest_samples : int
        Length of each gesture period and of the leading rest.
    """

    raw: np.ndarray
    sequence: np.ndarray
    arraymap: np.ndarray
    label_names: tuple[str, ...]
    gesture_samples: int
    rest_samples: int

    def gesture_periods(self) -> tuple[np.ndarray, np.ndarray]:
        """Each trial's four gesture periods on the array layout.

        Returns
        -------
        segments : ndarray of float64, shape (n_trials * 4, gesture_samples, 16, 4)
        labels : ndarray of int64, shape (n_trials * 4,)
        """
        n = self.gesture_samples
        parts = [
            self.raw[:, self.rest_samples + j * n : self.rest_samples + (j + 1) * n]
            for j in range(self.sequence.shape[1])
        ]
        x = np.stack(parts, axis=1)  # (trials, 4, n, 64)
        x = x[..., self.arraymap].reshape(-1, n, *self.arraymap.shape)  # -> (trials*4, n, 16, 4)
        return x, self.sequence.reshape(-1)

    def rest_period(self) -> np.ndarray:
        """The leading rest of each trial (after the first 0.5 s), (n_trials, n, 16, 4)."""
        start = int(0.5 * FLEXEMG_FS)
        return self.raw[:, start : self.rest_samples][..., self.arraymap]


def read_flexemg(folder: str | Path, trials: str = "001-Session1Test") -> RealArray:
    """Read the FlexEMG trials under ``folder/data/<trials>`` with ``scipy.io.loadmat``.

    Parameters
    ----------
    folder : str or Path
        The dataset folder (holding ``arraymap.mat`` and ``data/``).
    trials : str
        The subfolder of ``data`` with one ``.mat`` file per trial.

    Returns
    -------
    RealArray

    Raises
    ------
    FileNotFoundError
        If the folder or its trial files are missing.
    """
    folder = Path(folder)
    files = sorted((folder / "data" / trials).glob("*.mat"))
    if not files or not (folder / "arraymap.mat").is_file():
        raise FileNotFoundError(
            f"{folder}: expected arraymap.mat and data/{trials}/*.mat (the FlexEMG raw files)"
        )
    arraymap = scipy.io.loadmat(folder / "arraymap.mat")["arraymap"].astype(np.int64) - 1
    raw, sequence = [], []
    for f in files:
        m = scipy.io.loadmat(f, squeeze_me=True, struct_as_record=False)
        p = m["p"]
        raw.append(m["raw"][:, :_FLEXEMG_CHANNELS].astype(np.float64) * float(p.lsbmV))
        sequence.append(np.atleast_1d(p.sequence).astype(np.int64))
        names = tuple(str(n) for n in np.atleast_1d(p.labelnames))
        gesture, rest = int(p.timegest), int(p.timerest)
    n = min(r.shape[0] for r in raw)
    return RealArray(
        raw=np.stack([r[:n] for r in raw]),
        sequence=np.stack(sequence),
        arraymap=arraymap,
        label_names=names,
        gesture_samples=gesture,
        rest_samples=rest,
    )


def read_flexemg_trials(folder: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The trials of :func:`read_flexemg` on the array layout, with their movement samples.

    Parameters
    ----------
    folder : str or Path
        The dataset folder (see :func:`read_flexemg`).

    Returns
    -------
    emg : ndarray of float64, shape (n_trials, 1, n_samples, 16, 4)
        mV, one grid; element ``[..., r, c]`` is the electrode at row r, column c
        of ``arraymap``.
    movement : ndarray of bool, shape (n_trials, n_samples)
        Samples inside the four gesture periods of each trial.
    """
    real = read_flexemg(folder)
    emg = real.raw[..., real.arraymap][:, None]  # (trials, T, 64) -> (trials, 1, T, 16, 4)
    movement = np.zeros(real.raw.shape[:2], dtype=bool)
    n_gestures = real.sequence.shape[1]
    movement[:, real.rest_samples : real.rest_samples + n_gestures * real.gesture_samples] = True
    return emg, movement


def contact_problems(
    raw: np.ndarray, fs: float, *, rms_factor: float = 10.0, low_share: float = 0.9
) -> dict[int, str]:
    """Channels with a contact problem: large slow drifts instead of EMG.

    A channel is flagged if, in any trial, its raw RMS (mean removed) is more
    than ``rms_factor`` times the trial's median channel RMS *and* more than
    ``low_share`` of its power lies below 10 Hz: a loose or drying contact
    whose half-cell potential wanders, not a muscle (EMG has little power
    below 10 Hz).

    Parameters
    ----------
    raw : ndarray, shape (n_trials, n_samples, n_channels)
    fs : float

    Returns
    -------
    dict of int to str
        0-based channel -> the evidence (worst trial's RMS factor and low share).
    """
    x = raw - raw.mean(axis=1, keepdims=True)
    rms = np.sqrt(np.mean(x**2, axis=1))  # (trials, channels)
    factor = rms / np.median(rms, axis=1, keepdims=True)
    freqs, psd = scipy.signal.welch(x, fs=fs, nperseg=int(fs), axis=1)  # (trials, f, channels)
    share = psd[:, freqs < 10].sum(axis=1) / psd.sum(axis=1)
    bad = (factor > rms_factor) & (share > low_share)
    out = {}
    for ch in np.flatnonzero(bad.any(axis=0)):
        k = int(np.argmax(np.where(bad[:, ch], factor[:, ch], -np.inf)))
        out[int(ch)] = (
            f"raw RMS {factor[k, ch]:.0f}x the median channel, {100 * share[k, ch]:.0f}% of power "
            f"below 10 Hz (trial {k + 1}; flagged in {int(bad[:, ch].sum())} of {bad.shape[0]} trials)"
        )
    return out
