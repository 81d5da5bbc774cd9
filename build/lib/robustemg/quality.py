"""A channel-quality monitor: flags bad electrodes window by window, causally.

The monitor is fitted on a subject's training recordings (per-channel
reference statistics of each criterion, in raw mV), then scores
consecutive windows of ``window_s`` of any recording of the same layout:
any number of grids, any grid shape ``(R, C)``, any sampling rate. Each
window's score uses only samples up to its end (a causal band-pass and
low-pass, run over the whole recording with their states started at the
first sample, so a constant offset causes no transient).

Criteria (each a parameter of :class:`QualityThresholds`; the first that
fires names the flag):

1. ``flat``: the raw window's standard deviation below ``flat_ratio`` times
   the channel's training 1st percentile (a lost contact reads its
   amplifier's noise, a dead input nothing).
2. ``clipping``: a run of at least ``clip_run_s`` at the window's extreme
   value (a saturated amplifier holds its rail; healthy or quantised EMG
   does not stay at its extreme for consecutive samples that long).
3. ``powerline``: the RMS within ``mains_width_hz`` of the mains frequency
   and its 3rd and 5th harmonics above ``powerline_ratio`` times the
   channel's training 99th percentile, while these bands hold more than
   ``powerline_share`` of the band power (a lifted contact hums).
4. ``rms_high`` / ``rms_low``: the band-passed RMS above ``rms_high`` times
   the channel's training 99th percentile, or below ``rms_low`` times its
   1st percentile.
5. ``low_freq``: the RMS below ``lf_hz`` (10 Hz) over the band-passed RMS
   above ``lf_ratio`` times the training 99th percentile (motion and drift).
6. ``neighbour``: disagreement with the interpolation from the live
   neighbours on the same grid (the mean of the 4-neighbours not flagged by
   criteria 1-5 in this window), ``RMS(x - x_hat) / RMS(x_hat)`` on the
   band-passed window, above ``neighbour_ratio`` times the channel's
   training 99th percentile at the same activity level (training windows in
   6 bins of the interpolation's RMS: at rest the neighbours' independent
   noise makes healthy disagreement high, in movement low). It runs twice:
   the second pass leaves the first pass's suspects out of the
   interpolation, so a healthy channel beside a bad one is cleared. Farago &
   Chan 2023 found this test far ahead of RMS rules.
7. ``bridge``: a neighbour identical to the channel,
   ``RMS(x - x_nb) / RMS(x)`` below ``bridge_ratio`` (a gel bridge; healthy
   neighbours differ by their own noise at least).

Reference statistics are per channel, each clipped to within
``reference_spread`` times the grid's median of that statistic, so a
channel whose training recording was itself bad (a real contact problem
from the start) is still judged against its grid.

Hysteresis: a channel is flagged once at least ``k`` of its last ``n``
windows fired a criterion, and cleared after ``m`` clean windows in a row.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import scipy.signal

__all__ = ["CRITERIA", "QualityThresholds", "QualityReport", "QualityMonitor", "live_neighbour_mean"]

#: Criterion names; ``QualityReport.criterion`` holds 1 + the index (0 = none).
CRITERIA = ("flat", "clipping", "powerline", "rms_high", "rms_low", "low_freq", "neighbour", "bridge")
_QUANTILES = (0.01, 0.5, 0.99)
#: Activity-level bins of the neighbour criterion's reference.
_LEVEL_BINS = 6


@dataclass(frozen=True)
class QualityThresholds:
    """Thresholds of the monitor (defaults measured: see ``docs/faults.md``).

    Attributes
    ----------
    window_s : float
        Scoring window (non-overlapping), seconds.
    flat_ratio, clip_run_s, powerline_ratio, powerline_share, rms_high,
    rms_low, lf_hz, lf_ratio, neighbour_ratio, bridge_ratio
        See the module docstring.
    mains_hz, mains_width_hz : float
        Mains frequency (50 Hz in Europe, 60 Hz in the Americas) and the
        half-width of each hum band.
    low_hz, high_hz : float
        Band of the band-passed criteria (a causal Butterworth of order 2).
    reference_spread : float
        Each channel's reference clipped to [median / spread, median * spread]
        of the grid's channels.
    k, n, m : int
        Hysteresis: flag after ``k`` of the last ``n`` windows fired, clear
        after ``m`` clean windows.
    """

    window_s: float = 0.05
    flat_ratio: float = 0.6
    clip_run_s: float = 0.01
    powerline_ratio: float = 3.0
    powerline_share: float = 0.3
    rms_high: float = 3.0
    rms_low: float = 0.3
    lf_hz: float = 10.0
    lf_ratio: float = 3.0
    neighbour_ratio: float = 1.5
    bridge_ratio: float = 0.05
    mains_hz: float = 50.0
    mains_width_hz: float = 5.0
    low_hz: float = 10.0
    high_hz: float = 500.0
    reference_spread: float = 3.0
    k: int = 2
    n: int = 3
    m: int = 4

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
                raise ValueError(f"{f.name}={v!r}: expected a positive number")
        for name in ("k", "n", "m"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(f"{name}={getattr(self, name)!r}: expected a positive integer")
        if self.k > self.n:
            raise ValueError(f"k={self.k}, n={self.n}: expected k <= n (flag after k of the last n windows)")
        if self.low_hz >= self.high_hz:
            raise ValueError(f"low_hz={self.low_hz}, high_hz={self.high_hz}: expected low_hz < high_hz")

    @classmethod
    def from_dict(cls, values: dict | None, *, name: str = "detector") -> QualityThresholds:
        """Thresholds from a mapping (a grid file's ``faults.detector``); unknown keys are an error."""
        values = dict(values or {})
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(values) - set(valid))
        if unknown:
            raise ValueError(f"{name}: unknown key(s) {unknown}; valid keys: {', '.join(valid)}")
        return cls(**values)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class QualityReport:
    """The monitor's output for one recording.

    Attributes
    ----------
    bad : ndarray of bool, shape (n_segments, n_windows, n_grids, R, C)
        After hysteresis: the electrode is flagged at the end of the window.
    fired : ndarray of bool, same shape
        Before hysteresis: some criterion fired in the window.
    criterion : ndarray of int8, same shape
        1 + index into :data:`CRITERIA` of the criterion behind the flag (the
        last one that fired while the flag holds), 0 where not flagged.
    window_samples : int
        Samples per window; window ``w`` ends at sample ``(w + 1) * window_samples``.
    """

    bad: np.ndarray
    fired: np.ndarray
    criterion: np.ndarray
    window_samples: int

    def sample_mask(self, n_samples: int, *, start: int = 0) -> np.ndarray:
        """The flags as a per-sample mask, causally: a window's decision holds from its end on.

        Parameters
        ----------
        n_samples : int
            Samples of the recording the report was made on.
        start : int
            First sample to return (e.g. the context of a segment).

        Returns
        -------
        ndarray of bool, shape (n_segments, n_grids, n_samples - start, R, C)
        """
        w = self.window_samples
        n_seg, n_win = self.bad.shape[:2]
        # Decision of window j (ends at (j+1)*w) holds on samples [(j+1)*w, (j+2)*w).
        which = np.arange(n_samples) // w - 1  # window whose decision holds at each sample
        which = np.minimum(which, n_win - 1)
        held = np.concatenate([np.zeros_like(self.bad[:, :1]), self.bad], axis=1)  # index 0: none yet
        out = held[:, which + 1]  # (S, T, G, R, C)
        return np.ascontiguousarray(np.moveaxis(out, 1, 2)[:, :, start:])

    def electrode_flags(self) -> np.ndarray:
        """Electrodes flagged in any window of each segment, shape (n_segments, n_grids, R, C)."""
        return self.bad.any(axis=1)


def live_neighbour_mean(x: np.ndarray, live: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean of each electrode's live 4-neighbours on its grid.

    Parameters
    ----------
    x : ndarray, shape (..., n_grids, R, C) or with more axes between (broadcast with ``live``)
        Signal, the grid's rows and columns last.
    live : ndarray of bool, broadcastable to ``x``
        Electrodes that may be used.

    Returns
    -------
    mean : ndarray, shape of ``x``
        0 where no neighbour is live.
    count : ndarray of int, the broadcast shape
        Live neighbours used.
    """
    shape = np.broadcast_shapes(np.shape(live), np.shape(x))
    live = np.asarray(live, dtype=bool)
    live = live.reshape((1,) * (len(shape) - live.ndim) + live.shape)
    xl = np.where(live, x, 0.0)
    total = np.zeros(xl.shape, dtype=np.result_type(xl.dtype, np.float32))
    # Counted on the mask's own shape: a mask without a time axis is not summed once per sample.
    count = np.zeros(live.shape, dtype=np.int64)
    for axis in (-2, -1):
        for shift in (1, -1):
            src = [slice(None)] * xl.ndim
            dst = [slice(None)] * xl.ndim
            if shift == 1:
                src[axis], dst[axis] = slice(0, -1), slice(1, None)
            else:
                src[axis], dst[axis] = slice(1, None), slice(0, -1)
            total[tuple(dst)] += xl[tuple(src)]
            count[tuple(dst)] += live[tuple(src)]
    # Where no neighbour is live, nothing was added: the total is already the 0 wanted.
    mean = np.divide(total, np.maximum(count, 1), out=total, where=count > 0)
    return mean, np.broadcast_to(count, shape)


def _neighbour_views(x: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each of the 4 directions: (neighbour value, neighbour exists) arrays of x's shape."""
    out = []
    for axis in (-2, -1):
        for shift in (1, -1):
            nb = np.zeros_like(x)
            ok = np.zeros(x.shape[-2:], dtype=bool)
            src = [slice(None)] * x.ndim
            dst = [slice(None)] * x.ndim
            if shift == 1:
                src[axis], dst[axis] = slice(0, -1), slice(1, None)
            else:
                src[axis], dst[axis] = slice(1, None), slice(0, -1)
            nb[tuple(dst)] = x[tuple(src)]
            ok[tuple(dst[-2:])] = True
            out.append((nb, ok))
    return out


class QualityMonitor:
    """Channel-quality monitor fitted on training data, scoring windows causally.

    Parameters
    ----------
    fs : float
        Sampling rate in Hz.
    thresholds : QualityThresholds, optional

    Examples
    --------
    >>> monitor = QualityMonitor(fs).fit(train_raw)        # (n_seg, G, T, R, C), mV
    >>> report = monitor.score(test_raw)
    >>> report.bad.shape                                   # (n_seg, n_windows, G, R, C)
    """

    def __init__(self, fs: float, thresholds: QualityThresholds | None = None):
        if not fs > 0:
            raise ValueError(f"fs={fs}: expected a positive sampling rate in Hz")
        self.fs = float(fs)
        self.thresholds = thresholds or QualityThresholds()
        th = self.thresholds
        self.window_samples = max(8, int(round(th.window_s * self.fs)))
        high = min(th.high_hz, 0.45 * self.fs)
        if th.low_hz >= high:
            raise ValueError(f"low_hz={th.low_hz} at fs={fs:g}: expected below {high:g} Hz")
        self._band = scipy.signal.butter(2, [th.low_hz, high], btype="band", fs=self.fs, output="sos")
        self._low = scipy.signal.butter(2, min(th.lf_hz, 0.45 * self.fs), btype="low", fs=self.fs, output="sos")
        self.reference: dict[str, np.ndarray] | None = None
        self.shape: tuple[int, int, int] | None = None

    # -- features
    def _causal(self, sos: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Causal filter along axis 2 of (S, G, T, R, C), state started at the first sample."""
        zi = scipy.signal.sosfilt_zi(sos)  # (n_sections, 2), steady state for a unit step
        x_t = np.moveaxis(x, 2, -1)  # (S, G, R, C, T)
        z0 = zi[:, None, None, None, None, :] * x_t[None, ..., :1]  # (n_sections, S, G, R, C, 2)
        y, _ = scipy.signal.sosfilt(sos, x_t, axis=-1, zi=z0)
        return np.moveaxis(y, -1, 2)

    def _windows(self, x: np.ndarray) -> np.ndarray:
        """(S, G, T, R, C) -> (S, n_win, G, W, R, C), the whole windows only."""
        w = self.window_samples
        n_win = x.shape[2] // w
        if n_win == 0:
            raise ValueError(f"emg: {x.shape[2]} samples per segment, fewer than one window of {w}")
        s, g, _, r, c = x.shape
        return np.moveaxis(x[:, :, : n_win * w].reshape(s, g, n_win, w, r, c), 2, 1)

    def features(self, emg: np.ndarray) -> dict[str, np.ndarray]:
        """Window features, each of shape (n_segments, n_windows, n_grids, R, C) (``neighbour`` aside)."""
        th = self.thresholds
        x = np.asarray(emg, dtype=np.float64)
        if x.ndim != 5:
            raise ValueError(f"emg: expected shape (n_segments, n_grids, n_samples, R, C), got {x.shape}")
        raw = self._windows(x)  # (S, N, G, W, R, C)
        band = self._windows(self._causal(self._band, x))
        low = self._windows(self._causal(self._low, x))
        centred = raw - raw.mean(axis=3, keepdims=True)
        feats = {"raw_std": centred.std(axis=3)}
        band_rms = np.sqrt(np.mean(band**2, axis=3))
        feats["band_rms"] = band_rms
        low_c = low - low.mean(axis=3, keepdims=True)
        # Drift and motion within the window: the low-passed signal's change, not its level.
        feats["low_freq"] = np.sqrt(np.mean(low_c**2, axis=3)) / (band_rms + 1e-12)
        # Longest run at the window's extreme value.
        ext = raw.max(axis=3, keepdims=True)
        mn = raw.min(axis=3, keepdims=True)
        at = ((raw == ext) | (raw == mn)) & (ext > mn)
        feats["clip_run"] = _longest_run(at, axis=3) / self.fs
        # Spectrum of the window (Hann), shares of the band's power.
        spec = np.abs(np.fft.rfft(centred * np.hanning(raw.shape[3])[:, None, None], axis=3)) ** 2
        freqs = np.fft.rfftfreq(raw.shape[3], 1.0 / self.fs)
        in_band = (freqs >= th.low_hz) & (freqs <= th.high_hz)
        hum = np.zeros_like(freqs, dtype=bool)
        for h in (1, 3, 5):
            hum |= np.abs(freqs - h * th.mains_hz) <= max(th.mains_width_hz, self.fs / raw.shape[3])
        total = np.tensordot(spec, in_band.astype(float), axes=([3], [0]))
        hum_power = np.tensordot(spec, (hum & in_band).astype(float), axes=([3], [0]))
        # Hum RMS in mV (Parseval with the Hann window's power), judged against the
        # channel's own training hum, which an attached contact keeps small.
        norm = (np.hanning(raw.shape[3]) ** 2).sum() * raw.shape[3] / 2
        feats["powerline"] = np.sqrt(hum_power / norm)
        feats["powerline_share"] = hum_power / (total + 1e-30)
        feats["_band"] = band.astype(np.float32)  # the neighbour criteria's bulk work in float32
        return feats

    def _neighbour_scores(
        self, band: np.ndarray, live: np.ndarray, *, closest: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Disagreement with the live-neighbour mean, the closest neighbour's relative difference,
        and the interpolation's RMS (the activity level the disagreement is judged at).

        band : (S, N, G, W, R, C); live : (S, N, G, R, C).
        """
        live_w = live[:, :, :, None]  # (S, N, G, 1, R, C)
        interp, count = live_neighbour_mean(band, live_w)
        rms = lambda a: np.sqrt(np.mean(a**2, axis=3))  # noqa: E731
        level = rms(interp)
        disagree = np.where(count[:, :, :, 0] > 0, rms(band - interp) / (level + 1e-12), np.nan)
        if not closest:
            return disagree, None, level
        own = rms(band) + 1e-12
        nearest = np.full(own.shape, np.inf)
        for nb, ok in _neighbour_views(band):
            nearest = np.where(ok, np.minimum(nearest, rms(band - nb) / own), nearest)
        return disagree, nearest, level

    # -- fitting and scoring
    def fit(self, emg: np.ndarray, *, chunk_segments: int = 16) -> QualityMonitor:
        """Fit the per-channel references on training recordings (raw, mV).

        Parameters
        ----------
        emg : ndarray, shape (n_segments, n_grids, n_samples, R, C)
        chunk_segments : int
            Segments processed at a time (bounds memory).

        Returns
        -------
        self
        """
        x = np.asarray(emg)
        if x.ndim != 5:
            raise ValueError(f"emg: expected shape (n_segments, n_grids, n_samples, R, C), got {x.shape}")
        parts: dict[str, list[np.ndarray]] = {}
        for s0 in range(0, x.shape[0], chunk_segments):
            f = self.features(x[s0 : s0 + chunk_segments])
            band = f.pop("_band")
            live = np.ones(f["raw_std"].shape, dtype=bool)
            f["neighbour"], f["closest"], f["level"] = self._neighbour_scores(band, live)
            for k, v in f.items():
                parts.setdefault(k, []).append(v.reshape(-1, *v.shape[2:]))  # (S*N, G, R, C)
        ref = {}
        spread = self.thresholds.reference_spread
        level = np.concatenate(parts.pop("level"))
        disagree = np.concatenate(parts["neighbour"])
        # The disagreement expected of a healthy channel falls with the activity:
        # its 99th percentile per channel within each activity-level bin.
        edges = np.nanquantile(level, np.linspace(0, 1, _LEVEL_BINS + 1)[1:-1], axis=0)  # (B-1, G, R, C)
        which = (level[None] > edges[:, None]).sum(axis=0)  # (n_windows, G, R, C), bin index
        by_level = np.stack([
            np.nanquantile(np.where(which == b, disagree, np.nan), 0.99, axis=0) for b in range(_LEVEL_BINS)
        ])  # (B, G, R, C)
        self._level_edges = edges
        self._neighbour_by_level = np.fmax.accumulate(by_level[::-1], axis=0)[::-1]  # never rising with level
        for k, v in parts.items():
            all_w = np.concatenate(v)
            q = np.nanquantile(all_w, _QUANTILES, axis=0)  # (3, G, R, C)
            grid_median = np.nanmedian(q.reshape(3, q.shape[1], -1), axis=-1)[:, :, None, None]
            ref[k] = np.clip(q, grid_median / spread, grid_median * spread)
        self.reference = ref
        self.shape = tuple(x.shape[i] for i in (1, 3, 4))
        return self

    def score(self, emg: np.ndarray) -> QualityReport:
        """Score consecutive windows of recordings with the fitted references.

        Parameters
        ----------
        emg : ndarray, shape (n_segments, n_grids, n_samples, R, C)
            Raw signal in mV, the layout the monitor was fitted on.

        Returns
        -------
        QualityReport
        """
        if self.reference is None:
            raise ValueError("QualityMonitor.score: fit the monitor on training data first")
        x = np.asarray(emg)
        if x.ndim != 5 or tuple(x.shape[i] for i in (1, 3, 4)) != self.shape:
            raise ValueError(
                f"emg: expected shape (n_segments, {self.shape[0]}, n_samples, {self.shape[1]}, "
                f"{self.shape[2]}) like the training data, got {x.shape}"
            )
        th, ref = self.thresholds, self.reference
        f = self.features(x)
        band = f.pop("_band")
        q01 = {k: v[0] for k, v in ref.items()}
        q99 = {k: v[2] for k, v in ref.items()}
        tests = [
            f["raw_std"] < th.flat_ratio * q01["raw_std"],
            f["clip_run"] >= th.clip_run_s,
            (f["powerline"] > th.powerline_ratio * q99["powerline"]) & (f["powerline_share"] > th.powerline_share),
            f["band_rms"] > th.rms_high * q99["band_rms"],
            f["band_rms"] < th.rms_low * q01["band_rms"],
            f["low_freq"] > th.lf_ratio * q99["low_freq"],
        ]
        first = np.zeros(f["raw_std"].shape, dtype=np.int8)
        for i in range(len(tests) - 1, -1, -1):
            first = np.where(tests[i], np.int8(i + 1), first)
        disagree, closest, level = self._neighbour_scores(band, first == 0)
        which = (level[None] > self._level_edges[:, None, None]).sum(axis=0)  # (S, N, G, R, C)
        limit = np.choose(which, self._neighbour_by_level)  # the reference at each window's level
        neighbour = (first == 0) & (disagree > th.neighbour_ratio * limit)
        # Second pass without the first pass's suspects: a healthy channel beside a bad
        # one disagrees only through that neighbour, and is cleared here.
        disagree, _, _ = self._neighbour_scores(band, (first == 0) & ~neighbour, closest=False)
        neighbour = (first == 0) & (disagree > th.neighbour_ratio * limit)
        bridge = (first == 0) & ~neighbour & (closest < th.bridge_ratio)
        first = np.where(neighbour, np.int8(7), first)
        first = np.where(bridge, np.int8(8), first)
        fired = first > 0
        bad, criterion = _hysteresis(fired, first, th.k, th.n, th.m)
        return QualityReport(bad=bad, fired=fired, criterion=criterion, window_samples=self.window_samples)


def _longest_run(a: np.ndarray, axis: int) -> np.ndarray:
    """Length of the longest run of True along ``axis``."""
    a = np.moveaxis(a, axis, -1)
    best = np.zeros(a.shape[:-1], dtype=np.int64)
    cur = np.zeros(a.shape[:-1], dtype=np.int64)
    for i in range(a.shape[-1]):
        cur = np.where(a[..., i], cur + 1, 0)
        np.maximum(best, cur, out=best)
    return best


def _hysteresis(fired: np.ndarray, first: np.ndarray, k: int, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Flag after k of the last n windows fired; clear after m clean windows (axis 1 is time)."""
    n_win = fired.shape[1]
    bad = np.zeros_like(fired)
    crit = np.zeros_like(first)
    state = np.zeros(fired.shape[:1] + fired.shape[2:], dtype=bool)
    reason = np.zeros(state.shape, dtype=np.int8)
    clean_run = np.zeros(state.shape, dtype=np.int64)
    for w in range(n_win):
        recent = fired[:, max(0, w - n + 1) : w + 1].sum(axis=1)
        clean_run = np.where(fired[:, w], 0, clean_run + 1)
        state = np.where(state, clean_run < m, recent >= k)
        reason = np.where(fired[:, w], first[:, w], reason)
        bad[:, w] = state
        crit[:, w] = np.where(state, reason, 0)
    return bad, crit
