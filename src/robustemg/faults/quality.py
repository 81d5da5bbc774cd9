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
   noise makes healthy disagreement high, in movement low), and at least
   ``neighbour_array`` times the grid's median disagreement in the same
   window (the per-channel references are the training session's; another
   wearing shifts each contact's disagreement with its impedance, while a
   noisy or humming contact stands 3-30 times above its grid). It runs twice:
   the second pass leaves the first pass's suspects out of the
   interpolation, so a healthy channel beside a bad one is cleared; a channel
   whose live neighbours were all suspects keeps its first verdict where it
   disagrees more than each of them (it is the source). Farago & Chan 2023
   found this test far ahead of RMS rules.
7. ``bridge``: a neighbour identical to the channel,
   ``RMS(x - x_nb) / RMS(x)`` below ``bridge_ratio`` (a gel bridge; healthy
   neighbours differ by their own noise at least); judged on drifting
   channels too (a contact bridged to a drifting one drifts with it).
8. ``motion`` (named only where no other criterion fires): the window's jump
   of the low-passed (below ``lf_hz``) signal, ``sqrt(var + step**2)`` with
   ``step`` the change of its mean from the last window, over the grid's
   median jump in the same window, above ``motion_jump`` and above
   ``motion_ratio`` times the channel's training 99th percentile of that
   ratio. A motion burst moves one contact by mV while its grid's slow signal
   moves by uV; a movement that shifts the whole array (arm, cable) moves the
   median too. Drifting channels are spared (their drift is what the
   decoder's band-pass removes).

9. ``nonfinite``: a NaN or infinite sample in the window (a corrupt
   reading or a dropped packet). It names the window whatever else fires,
   and the filters see the channel's last finite sample in its place, so
   the reading spoils no later window; the hysteresis is the others'.

Reference statistics are per channel, each clipped to within
``reference_spread`` times the grid's median of that statistic, so a
channel whose training recording was itself bad (a real contact problem
from the start) is still judged against its grid.

Hysteresis: a channel is flagged once at least ``k`` of its last ``n``
windows fired a criterion, and cleared after ``m`` clean windows in a row, or
longer where the flag's episode saw a criterion with a hold (whichever
criterion named the window: a motion burst fires ``rms_high`` or
``neighbour`` too): ``low_freq_hold_s`` for ``low_freq`` and ``drift``,
``motion_hold_s`` for ``motion`` (motion artefacts come in bursts 0.25-1 s
apart, and a contact that moved is suspect between them).

The array (real contacts are often bad for a whole session, in the training
recordings too, where the per-channel references cannot see them):

* At fit time each channel is compared with its grid, segment by segment,
  by robust statistics over the grid's channels (the median): raw RMS (mean
  removed), band-passed RMS, the share of power below ``lf_hz``, the mains
  share of the band power, the disagreement with the live-neighbour
  interpolation, flatness. A channel that fails one criterion in at least
  ``fit_share`` of the training segments is *bad at fit*
  (:attr:`QualityMonitor.bad_at_fit_`, with its criterion and evidence):
  ``flat`` (raw RMS <= ``array_flat`` x the median), ``powerline`` (mains
  share >= ``array_mains`` x the median and >= ``powerline_share``),
  ``drift`` (raw RMS >= ``drift_rms`` x the median with >= ``drift_low_share``
  of it below ``lf_hz``), ``neighbour`` (disagreement >= ``fit_neighbour`` x
  the median). Such a channel is left out of the references (its own are the
  grid's median) and of every interpolation (fit and score), and is flagged
  from the first scored window on.
* At score time the same array criteria run on causal running statistics of
  the last ``span_s`` (the grid median over the channels not bad at fit), so
  a channel that drifts, hums or goes flat relative to its neighbours is
  flagged whatever its history (criteria ``drift``, ``powerline``, ``flat``).
  The grid's median there is trimmed (``grid_trim``: taken again over the
  channels within [median / trim, median * trim] of the first), so a quarter
  of the grid gone loud does not make the rest look flat.
* Flagged is not always masked. :attr:`QualityReport.bad` is the mask for
  decoding; :attr:`QualityReport.flagged` adds the channels that are flagged
  only. The rule for a drifting channel: the decoder sees its band-passed
  signal, and the drift (below ``lf_hz``) is what the band-pass removes, so
  it is masked in a window only where its band-passed signal is itself bad:
  running band-passed RMS >= ``drift_band`` x the grid median (the drift
  leaks into the band or the contact adds artefacts there), or one of the
  band-passed window criteria fires (flat, clipping, powerline, rms_high,
  rms_low, bridge). ``low_freq`` and ``motion`` (the drift itself) and ``neighbour`` (the leak of a
  drift of tens of mV through the monitor's order-2 band edge at 10 Hz makes
  its disagreement high where the decoder's order-4 band-pass sees EMG) do not
  mask a drifting channel. Other array criteria (``flat``, ``powerline``) and
  the bad-at-fit ``flat``/``powerline``/``neighbour`` channels are masked.

Another session: the per-channel references are the training session's;
after the array is put on again a contact's impedance, hence its level, hum
and drift, changes. The array criteria are relative to the scored window's
own grid, so they hold across sessions; the per-channel criteria are kept
(their thresholds are multiples of the training spread).

The mains frequency is found from the training data (``mains_hz`` None: the
grid's median spectrum at 50 and 60 Hz, each against its neighbouring
bins) unless set; :attr:`QualityMonitor.mains_hz_` holds it.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal, cast, overload

import numpy as np
import scipy.signal

__all__ = ["CRITERIA", "QualityThresholds", "QualityReport", "QualityMonitor", "find_mains", "hold_nonfinite",
           "live_neighbour_mean"]

#: Criterion names; ``QualityReport.criterion`` holds 1 + the index (0 = none).
CRITERIA = ("flat", "clipping", "powerline", "rms_high", "rms_low", "low_freq", "neighbour", "bridge", "drift",
            "motion", "nonfinite")
_QUANTILES = (0.01, 0.5, 0.99)
#: Activity-level bins of the neighbour criterion's reference.
_LEVEL_BINS = 6
#: Low edge (Hz) of the array criteria's band-pass (order 4, to ``high_hz``).
_CLEAN_LOW_HZ = 20.0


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
    low_freq_hold_s : float
        A flag whose episode saw ``low_freq`` or ``drift`` clears after this
        long clean (seconds).
    span_s : float
        Span of the running statistics of the array criteria at score time.
    drift_rms, drift_low_share, drift_band, array_flat, array_mains,
    fit_neighbour, fit_share
        The array criteria (see the module docstring); ``fit_share`` is the
        share of training segments a criterion must fail in for the channel
        to be bad at fit.
    release_s, drift_release_s, fit_release_s, active_ratio
        A channel bad at fit by ``drift`` is released only after ``release_s`` of windows
        that show it healthy against its grid while the grid is active (its
        running band-passed RMS at least ``active_ratio`` times its quietest so
        far in the segment), with no window against it in between (windows at
        rest count neither way: at rest a contact that drifts or goes flat with
        movement looks like its grid); a drift found at score after
        ``drift_release_s`` of them, one bad at fit by another criterion (flat,
        powerline, neighbour: it reads so in any movement) after
        ``fit_release_s``. Subject 1's drifting contacts drift with
        one or two of the four gestures and read like their grid for up to 15 s
        between, hence the long ``release_s``.
    drift_again : float
        Once released, a channel that drifted at fit is held again (for
        ``release_s``) by a window whose running raw RMS is at least this many
        times the grid's (below ``drift_rms``: a Schmitt trigger), the grid
        active, at least ``drift_low_share`` of it below ``lf_hz``.
    neighbour_array : float
        The ``neighbour`` criterion also needs the disagreement at least this
        many times the grid's median disagreement in the window.
    grid_trim : float
        The array criteria's grid median at score, trimmed to the channels
        within [median / trim, median * trim] of it.
    motion_jump, motion_ratio, motion_hold_s
        The ``motion`` criterion: the window's change of the low-passed
        (below ``lf_hz``) signal against the grid's median change in the same
        window above ``motion_jump`` and above ``motion_ratio`` times the
        channel's training 99th percentile of that ratio; a flag whose episode
        saw it clears after ``motion_hold_s`` clean (bursts come 0.25-1 s apart).

    ``mains_hz`` None (the default) finds 50 or 60 Hz from the training data.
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
    mains_hz: float | None = None
    mains_width_hz: float = 5.0
    low_hz: float = 10.0
    high_hz: float = 500.0
    reference_spread: float = 3.0
    k: int = 2
    n: int = 3
    m: int = 4
    low_freq_hold_s: float = 0.2
    span_s: float = 5.0
    drift_rms: float = 10.0
    drift_low_share: float = 0.9
    drift_band: float = 3.0
    array_flat: float = 0.3
    array_mains: float = 4.0
    fit_neighbour: float = 6.0
    fit_share: float = 0.5
    release_s: float = 20.0
    drift_release_s: float = 5.0
    fit_release_s: float = 5.0
    drift_again: float = 5.0
    active_ratio: float = 2.0
    neighbour_array: float = 2.0
    flat_grid: float = 0.5
    powerline_grid: float = 3.0
    grid_trim: float = 3.0
    motion_jump: float = 30.0
    motion_ratio: float = 10.0
    motion_hold_s: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "mains_hz" and v is None:
                continue  # found from the training data
            if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
                raise ValueError(f"{f.name}={v!r}: expected a positive number")
        for name in ("k", "n", "m"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(f"{name}={getattr(self, name)!r}: expected a positive integer")
        if self.k > self.n:
            raise ValueError(f"k={self.k}, n={self.n}: expected k <= n (flag after k of the last n windows)")
        for name in ("drift_low_share", "fit_share"):
            if getattr(self, name) > 1:
                raise ValueError(f"{name}={getattr(self, name)!r}: expected a share in (0, 1]")
        if self.grid_trim <= 1:
            raise ValueError(f"grid_trim={self.grid_trim!r}: expected above 1 (a band around the median)")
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
        last one that fired while the flag holds), 0 where not flagged
        (``flagged``; where flagged but not ``bad``, ``drift``).
    window_samples : int
        Samples per window; window ``w`` ends at sample ``(w + 1) * window_samples``.
    flagged : ndarray of bool, same shape
        ``bad`` and the channels flagged but kept for decoding (drifting,
        with a band-passed signal like the grid's; see the module docstring).
    """

    bad: np.ndarray
    fired: np.ndarray
    criterion: np.ndarray
    window_samples: int
    flagged: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.flagged is None:
            self.flagged = self.bad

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
        # bad is (S, N, G, R, C): any over one axis is an array (numpy's stubs allow a np.bool).
        return cast(np.ndarray, self.bad.any(axis=1))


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
    mean, count = _neighbour_mean(np.asarray(x), np.asarray(live, dtype=bool), shape)
    return np.ascontiguousarray(mean), np.broadcast_to(count, shape)


def _neighbour_mean(x: np.ndarray, live: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`live_neighbour_mean` of ``x`` and ``live`` broadcast to ``shape``: the mean as a view
    (C order, each grid row one element longer in memory), the count on ``live``'s own shape."""
    live = live.reshape((1,) * (len(shape) - live.ndim) + live.shape)
    rows, cols = shape[-2:]
    # Each grid row padded with a zero column, the grid flattened: the 4 neighbours are then the
    # flat signal shifted by +-(cols + 1) and +-1 (a shift across a row's end reads the pad),
    # four long contiguous additions where shifted slices of (R, C) made inner loops of C.
    # Summed in the same order as before (above, below, left, right, from 0): an added pad
    # (+0) changes no sum (a sum started at +0 is never -0), so the totals are the same bits.
    dtype = np.result_type(x.dtype, np.float32)
    padded = np.zeros((*shape[:-1], cols + 1), dtype=dtype)
    np.copyto(padded[..., :cols], x, where=live, casting="unsafe")  # the dead and the pads stay 0
    flat = padded.reshape(*shape[:-2], rows * (cols + 1))
    total = np.zeros(padded.shape, dtype=dtype)
    tf = total.reshape(flat.shape)
    k = cols + 1
    tf[..., k:] += flat[..., :-k]
    tf[..., :-k] += flat[..., k:]
    tf[..., 1:] += flat[..., :-1]
    tf[..., :-1] += flat[..., 1:]
    # Counted on the mask's own shape: a mask without a time axis is not summed once per sample.
    count = np.zeros(live.shape, dtype=np.int64)
    count[..., 1:, :] += live[..., :-1, :]
    count[..., :-1, :] += live[..., 1:, :]
    count[..., :, 1:] += live[..., :, :-1]
    count[..., :, :-1] += live[..., :, 1:]
    # Where no neighbour is live, nothing was added: the total is already the 0 wanted.
    # (The division runs in the total's type: for float32, the float64 quotient an int64 count
    # made, rounded to float32, is the float32 quotient -- a double rounding is exact for a
    # division when 53 >= 2 * 24 + 2 bits -- without a float64 copy of the window. It runs on
    # the padded rows, the pads over 1: contiguous.)
    divisor = np.ones((*live.shape[:-1], cols + 1), dtype=dtype)
    np.maximum(count, 1, out=divisor[..., :cols], casting="unsafe")
    return (total / divisor)[..., :cols], count


def _loudest_neighbour(x: np.ndarray) -> np.ndarray:
    """The largest of each channel's 4-neighbours' values on its grid (0 where larger), x (..., R, C) >= 0."""
    out = np.zeros_like(x)
    for dst, src in (((slice(1, None), slice(None)), (slice(0, -1), slice(None))),
                     ((slice(0, -1), slice(None)), (slice(1, None), slice(None))),
                     ((slice(None), slice(1, None)), (slice(None), slice(0, -1))),
                     ((slice(None), slice(0, -1)), (slice(None), slice(1, None)))):
        here = out[(Ellipsis, *dst)]
        np.maximum(here, x[(Ellipsis, *src)], out=here)
    return out


def _beside(changed: np.ndarray) -> np.ndarray:
    """The channels (..., R, C) with a 4-neighbour in ``changed``."""
    out = np.zeros_like(changed)
    out[..., 1:, :] |= changed[..., :-1, :]
    out[..., :-1, :] |= changed[..., 1:, :]
    out[..., :, 1:] |= changed[..., :, :-1]
    out[..., :, :-1] |= changed[..., :, 1:]
    return out


@functools.cache
def _neighbour_table(rows: int, cols: int) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]:
    """For each 4-neighbour, in the order live_neighbour_mean adds them (above, below, left,
    right): its row and column of each channel (R, C) (clipped to the grid), and whether it is
    on the grid."""
    r, c = np.indices((rows, cols))
    out = []
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        rr, cc = r + dr, c + dc
        inside = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
        out.append((np.clip(rr, 0, rows - 1), np.clip(cc, 0, cols - 1), inside))
    return tuple(out)


def _redo_disagreement(band_c: np.ndarray, live2: np.ndarray, changed: np.ndarray,
                       disagree: np.ndarray) -> np.ndarray:
    """The disagreement of :meth:`QualityMonitor._neighbour_scores` with ``live2``, from one
    with ``live2 | changed``: recomputed at the channels beside a ``changed`` one, kept elsewhere
    (their live neighbours, hence their numbers, are the same).

    Parameters
    ----------
    band_c : ndarray of float32, shape (S, N, G, W, R, C), C order
        The band-passed windows.
    live2, changed : ndarray of bool, shape (S, N, G, R, C)
        The second pass's live channels, and the first pass's live channels it dropped.
    disagree : ndarray, shape (S, N, G, R, C)
        The first pass's disagreement.

    Returns
    -------
    ndarray, shape (S, N, G, R, C)
        The same numbers as the whole second pass: each redone channel's interpolation summed
        in live_neighbour_mean's order, its RMS over time in the window's order (a (W, k)
        C-order array's sum over time adds in time order, as the (..., W, R, C) window's does;
        k >= 2, as a single column's would be summed pairwise).
    """
    redo = _beside(changed)
    if not redo.any():
        return disagree
    w_len, rows, cols = band_c.shape[-3:]
    at = np.nonzero(redo)
    if at[0].size == 1:
        at = tuple(np.repeat(i, 2) for i in at)
    *head, r, c = at
    total = np.zeros((r.size, w_len), dtype=band_c.dtype)
    count = np.zeros(r.size, dtype=np.int64)
    # The window indices are named with a type: mypy checks a tuple display inside [] against
    # numpy's all-array index overload, and a slice among the arrays fails it.
    nb_windows: tuple[Any, ...]
    for nb_r, nb_c, inside in _neighbour_table(rows, cols):
        rr, cc = nb_r[r, c], nb_c[r, c]
        ok = inside[r, c] & live2[(*head, rr, cc)]
        nb_windows = (*head, slice(None), rr, cc)
        total += np.where(ok[:, None], band_c[nb_windows], 0.0)
        count += ok
    interp = np.ascontiguousarray((total / np.maximum(count, 1).astype(band_c.dtype)[:, None]).T)  # (W, k)
    own_windows: tuple[Any, ...] = (*head, slice(None), r, c)
    own = np.ascontiguousarray(band_c[own_windows].T)
    rms = lambda a: np.sqrt(_mean(a**2, 0))  # noqa: E731
    level = rms(interp)
    out = disagree.copy()
    out[at] = np.where(count > 0, rms(own - interp) / (level + 1e-12), np.nan)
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
        # The array criteria's band: as steep as the decoder's band-pass (order 4), from 20 Hz,
        # so a drift of tens of mV does not leak into it through the band edge.
        self._clean = scipy.signal.butter(4, [min(_CLEAN_LOW_HZ, 0.5 * high), high], btype="band", fs=self.fs,
                                          output="sos")
        self.reference: dict[str, np.ndarray] | None = None
        self.shape: tuple[int, int, int] | None = None
        #: Mains frequency used (Hz): ``thresholds.mains_hz`` or found at fit.
        self.mains_hz_: float = 50.0 if th.mains_hz is None else float(th.mains_hz)
        #: Channels bad from the start: one dict per channel (see :meth:`fit`).
        self.bad_at_fit_: list[dict] = []
        self._fit_bad: np.ndarray | None = None
        self._fit_masked: np.ndarray | None = None
        self._fit_code: np.ndarray | None = None
        self._spectral_cache: dict[tuple[int, float], tuple[np.ndarray, np.ndarray, np.ndarray, float]] = {}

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
        x = np.asarray(emg, dtype=np.float64)
        if x.ndim != 5:
            raise ValueError(f"emg: expected shape (n_segments, n_grids, n_samples, R, C), got {x.shape}")
        return self._window_features(
            self._windows(x),
            self._windows(self._causal(self._band, x)),
            self._windows(self._causal(self._low, x)),
            self._windows(self._causal(self._clean, x)),
        )

    def _window_features(self, raw: np.ndarray, band: np.ndarray, low: np.ndarray, clean: np.ndarray,
                         prev_low_mean: np.ndarray | None = None, *, keep_clean: bool = True) -> dict[str, np.ndarray]:
        """The features of whole windows, each (S, N, G, W, R, C): raw, band-passed, low-passed and
        the array criteria's band. ``prev_low_mean`` (S, G, R, C): the low-passed mean of the window
        before the first (a stream's last window; None: the first window has none, its step is 0).
        A window's features depend on nothing else, so a stream scoring one window at a time
        (:class:`robustemg.realtime.quality_stream.StreamingQuality`) computes the same numbers.
        ``keep_clean`` False: no ``_clean`` (the array criteria's band-passed windows in float32,
        which only :meth:`fit` reads)."""
        # Each mean once (the same numbers as each use's own), by _mean and _var: np.mean's and
        # np.var's arithmetic without their Python wrappers (a stream's window pays per call).
        raw_mean = _mean(raw, 3, keepdims=True)
        centred = raw - raw_mean
        feats = {"raw_std": np.sqrt(_var(centred, 3))}
        band_rms = np.sqrt(_mean(band**2, 3))
        feats["band_rms"] = band_rms
        low_mean = _mean(low, 3, keepdims=True)
        low_c = low - low_mean
        # Drift and motion within the window: the low-passed signal's change, not its level.
        feats["low_freq"] = np.sqrt(_mean(low_c**2, 3)) / (band_rms + 1e-12)
        # Longest run at the window's extreme value.
        ext = np.maximum.reduce(raw, axis=3, keepdims=True)
        mn = np.minimum.reduce(raw, axis=3, keepdims=True)
        at = ((raw == ext) | (raw == mn)) & (ext > mn)
        feats["clip_run"] = _longest_run(at, axis=3) / self.fs
        # Spectrum of the window (Hann), shares of the band's power.
        hann, in_band, hum_band, norm = self._spectral_weights(raw.shape[3])
        spec = np.abs(np.fft.rfft(centred * hann, axis=3)) ** 2
        # np.tensordot(spec, weights, axes=([3], [0])) for both weights: its frequency-last
        # matrix (the same copy) made once, then its two dot products.
        lead = spec.shape[:3] + spec.shape[4:]
        by_freq = spec.transpose(0, 1, 2, 4, 5, 3).reshape(-1, spec.shape[3])
        total = np.dot(by_freq, in_band).reshape(lead)
        hum_power = np.dot(by_freq, hum_band).reshape(lead)
        # Hum RMS in mV (Parseval with the Hann window's power), judged against the
        # channel's own training hum, which an attached contact keeps small.
        feats["powerline"] = np.sqrt(hum_power / norm)
        feats["powerline_share"] = hum_power / (total + 1e-30)
        # A jump of the low-passed signal (within the window and from the last window's mean), against
        # the grid's median jump in the same window: a motion burst moves one contact by mV while the
        # grid's slow signal moves by uV (a movement that shifts the whole array moves the median too).
        low_mean = low_mean[:, :, :, 0]
        # np.diff(low_mean, axis=1, prepend=the mean before): the same subtractions, no concatenation.
        step = np.empty_like(low_mean)
        np.subtract(low_mean[:, :1], low_mean[:, :1] if prev_low_mean is None else prev_low_mean[:, None],
                    out=step[:, :1])
        np.subtract(low_mean[:, 1:], low_mean[:, :-1], out=step[:, 1:])
        low_var = _var(low_c, 3)
        jump = np.sqrt(low_var + step**2)
        feats["jump"] = jump / (_grid_median_plain(jump) + 1e-12)
        feats["_band"] = band.astype(np.float32)  # the neighbour criteria's bulk work in float32
        # What the array criteria's running statistics are made of (per window).
        feats["_raw_mean"] = raw_mean[:, :, :, 0]
        feats["_low_mean"] = low_mean
        feats["_low_var"] = low_var
        feats["_hum_power"] = hum_power
        feats["_band_power"] = total
        feats["_clean_power"] = _mean(clean**2, 3)
        if keep_clean:
            feats["_clean"] = clean.astype(np.float32)
        return feats

    def _spectral_weights(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """What a window of ``n`` samples' spectral features weigh it by, computed once per ``n``.

        Returns
        -------
        hann : ndarray, shape (n, 1, 1)
            The Hann window, to multiply the (..., n, R, C) window by.
        in_band, hum_band : ndarray of float, shape (n // 2 + 1, 1)
            1 on the rfft bins of the band (``low_hz`` to ``high_hz``), and of the hum bands
            within it (``mains_width_hz``, or a bin, around the mains and its 3rd and 5th
            harmonics), else 0.
        norm : float
            The Hann window's power times ``n / 2`` (Parseval: the hum's power to its RMS).
        """
        cache = self._spectral_cache
        key = (n, self.mains_hz_)  # the mains is found at fit: a refit may change it
        if key not in cache:
            th = self.thresholds
            freqs = np.fft.rfftfreq(n, 1.0 / self.fs)
            in_band = (freqs >= th.low_hz) & (freqs <= th.high_hz)
            hum = np.zeros_like(freqs, dtype=bool)
            for h in (1, 3, 5):
                hum |= np.abs(freqs - h * self.mains_hz_) <= max(th.mains_width_hz, self.fs / n)
            norm = float((np.hanning(n) ** 2).sum() * n / 2)
            cache[key] = (np.hanning(n)[:, None, None], in_band.astype(float)[:, None],
                          (hum & in_band).astype(float)[:, None], norm)
        return cache[key]

    @overload
    def _neighbour_scores(
        self, band: np.ndarray, live: np.ndarray, *, closest: Literal[True] = ..., band_c: np.ndarray | None = ...
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    @overload
    def _neighbour_scores(
        self, band: np.ndarray, live: np.ndarray, *, closest: Literal[False], band_c: np.ndarray | None = ...
    ) -> tuple[np.ndarray, None, np.ndarray]: ...

    def _neighbour_scores(
        self, band: np.ndarray, live: np.ndarray, *, closest: bool = True, band_c: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Disagreement with the live-neighbour mean, the closest neighbour's relative difference,
        and the interpolation's RMS (the activity level the disagreement is judged at).

        band : (S, N, G, W, R, C); live : (S, N, G, R, C); band_c : ``np.ascontiguousarray(band)``
        (a caller's second call reuses it).
        """
        live_w = live[:, :, :, None]  # (S, N, G, 1, R, C)
        # The interpolation in C order (the grid innermost): its shifted sums run along rows, and
        # its RMS over time adds the windows' samples in the order it always did (the order of a
        # reduction follows the memory layout: a C-order array's is sequential in time).
        if band_c is None:
            band_c = np.ascontiguousarray(band)
        interp, count = _neighbour_mean(band_c, live_w, band_c.shape)
        rms = lambda a: np.sqrt(_mean(a**2, 3))  # noqa: E731
        level = rms(interp)
        disagree = np.where(count[:, :, :, 0] > 0, rms(band_c - interp) / (level + 1e-12), np.nan)
        if not closest:
            return disagree, None, level
        own = rms(band) + 1e-12
        nearest = np.full(own.shape, np.inf)
        # Each direction on the channels that have that neighbour only (slices, not zero-padded
        # copies of the whole window: the same numbers at those channels, a stream's cost halved).
        # A pair's RMS difference is the same either way round (x - y squares to (y - x)**2 exactly):
        # one per axis, divided by each end's own RMS.
        for axis in (-2, -1):
            hi = [slice(None)] * band.ndim
            lo = [slice(None)] * band.ndim
            hi[axis], lo[axis] = slice(1, None), slice(0, -1)
            pair = rms(band[tuple(hi)] - band[tuple(lo)])
            for dst in (hi, lo):  # the channel below (right of) its neighbour, then above (left of) it
                here = tuple(dst[:3] + dst[4:])  # the same channels without the window's time axis
                nearest[here] = np.minimum(nearest[here], pair / own[here])
        return disagree, nearest, level

    # -- the array's statistics
    def _span_stats(self, f: dict[str, np.ndarray], span: int | None,
                    trail: _Trail | None = None) -> dict[str, np.ndarray]:
        """Running statistics over the trailing ``span`` windows (None: the whole segment).

        Pops the window features' private parts; each output has shape
        (S, N, G, R, C) (``span`` None: (S, G, R, C)). ``raw_rms`` is the RMS
        of the raw signal with the span's mean removed, ``low_share`` the
        share of that power below ``lf_hz``, ``band_rms`` the RMS band-passed
        from 20 Hz (order 4),
        ``mains_share`` the hum's share of the band power. ``trail``: the
        running sums of the windows before these (a stream's; None: these
        windows are the segment's first), advanced past them.
        """
        raw_mean, low_mean, low_var = f.pop("_raw_mean"), f.pop("_low_mean"), f.pop("_low_var")
        hum, total, clean = f.pop("_hum_power"), f.pop("_band_power"), f.pop("_clean_power")
        f.pop("_clean", None)
        n_win = raw_mean.shape[1]
        if trail is None:
            trail = _Trail(n_win if span is None else max(1, int(span)))
        # The nine running means in one call, stacked on a last axis (each is elementwise: the
        # same numbers as nine calls, a ninth of NumPy's per-call cost for a stream's window).
        parts = [f["raw_std"] ** 2, raw_mean**2, raw_mean, low_var, low_mean**2, low_mean, clean, hum, total]
        stacked = np.empty((*parts[0].shape, len(parts)))
        for i, part in enumerate(parts):
            stacked[..., i] = part
        means = trail("all", stacked)
        raw_sq, mean_sq, mean, low_v, low_sq, low_m, clean_m, hum_m, total_m = (means[..., i] for i in range(len(parts)))
        # Variance over the span = mean within-window variance + variance of the window means.
        raw_var = raw_sq + mean_sq - mean**2
        low_var_span = low_v + low_sq - low_m**2
        raw_var = np.maximum(raw_var, 0.0)
        out = {
            "raw_rms": np.sqrt(raw_var),
            "low_share": np.clip(low_var_span, 0.0, None) / (raw_var + 1e-30),
            "band_rms": np.sqrt(clean_m),
            "mains_share": hum_m / (total_m + 1e-30),
        }
        trail.advance(n_win)
        if span is None:
            out = {k: v[:, -1] for k, v in out.items()}
        return out

    @staticmethod
    def _grid_median(a: np.ndarray, exclude: np.ndarray | None, trim: float | None = None) -> np.ndarray:
        """Median over each grid's channels (the last two axes), ``exclude`` (G, R, C) left out;
        ``trim``: then again over the channels within [median / trim, median * trim] of it, so
        that a quarter of the grid gone loud (hum, motion) does not make the rest look flat."""
        if exclude is not None and exclude.any():
            a = np.where(exclude, np.nan, a)
        med = _grid_nanmedian(a)
        if trim is not None:
            near = (a >= med / trim) & (a <= med * trim)
            med = _grid_nanmedian(np.where(near, a, np.nan))
        return med

    def _fit_criteria(self, stats: dict[str, np.ndarray], band: np.ndarray) -> tuple[np.ndarray, dict]:
        """Array criteria of whole training segments: codes (S, G, R, C) and the ratios behind them."""
        th = self.thresholds
        med = {k: self._grid_median(v, None) for k, v in stats.items()}
        ratio = {
            "raw_rms": stats["raw_rms"] / (med["raw_rms"] + 1e-30),
            "band_rms": stats["band_rms"] / (med["band_rms"] + 1e-30),
            "low_share": stats["low_share"],
            "mains": stats["mains_share"] / (med["mains_share"] + 1e-30),
        }
        flat = (ratio["raw_rms"] <= th.array_flat) & (ratio["band_rms"] <= 2 * th.array_flat)
        hum = (ratio["mains"] >= th.array_mains) & (stats["mains_share"] >= th.powerline_share)
        drift = (ratio["raw_rms"] >= th.drift_rms) & (stats["low_share"] >= th.drift_low_share)
        suspect = flat | hum | drift
        # Disagreement over the whole segment, the suspects left out of the interpolation.
        interp, count = live_neighbour_mean(band, ~suspect[:, None, :, None])
        err = np.sqrt(np.mean((band - interp) ** 2, axis=(1, 3)))
        level = np.sqrt(np.mean(interp**2, axis=(1, 3)))
        disagree = np.where(count[:, 0, :, 0] > 0, err / (level + 1e-12), np.nan)
        # suspect is (S, G, R, C): all over axis 0 is an array (numpy's stubs allow a np.bool).
        ratio["neighbour"] = disagree / (self._grid_median(disagree, cast(np.ndarray, suspect[:1].all(axis=0))) + 1e-12)
        neighbour = ~suspect & (ratio["neighbour"] >= th.fit_neighbour)
        code = np.zeros(flat.shape, dtype=np.int8)
        for name, hit in (("neighbour", neighbour), ("drift", drift), ("powerline", hum), ("flat", flat)):
            code = np.where(hit, np.int8(CRITERIA.index(name) + 1), code)
        return code, ratio

    def _mains_share(self, x: np.ndarray) -> np.ndarray:
        """Share of the band power within 2 Hz of the mains and its 3rd and 5th harmonics over
        whole segments (Welch, 1 Hz bins: a 50 ms window cannot tell hum from EMG), (S, G, R, C)."""
        th = self.thresholds
        nper = min(x.shape[2], int(self.fs))
        freqs, psd = scipy.signal.welch(np.asarray(x, dtype=np.float64), fs=self.fs, nperseg=nper, axis=2)
        in_band = (freqs >= th.low_hz) & (freqs <= th.high_hz)
        hum = np.zeros(freqs.shape, dtype=bool)
        for h in (1, 3, 5):
            hum |= np.abs(freqs - h * self.mains_hz_) <= max(2.0, self.fs / nper)
        return psd[:, :, hum & in_band].sum(axis=2) / (psd[:, :, in_band].sum(axis=2) + 1e-30)

    def _health_evidence(self, raw_ratio, span, med, state: _ScoreState) -> tuple[np.ndarray, np.ndarray]:
        """Windows (S, N, G, R, C) that show each channel clearly healthy against its grid, and
        windows that show it not, for the criterion it is held by (its fit-time criterion;
        ``drift`` where it has none).

        Evidence of health needs the statistics at most half-way (geometrically: the square
        root of the threshold) to the criterion; evidence either way needs, but for
        ``powerline``, a grid that is active: its running band-passed RMS at least
        ``active_ratio`` times its quietest so far in the segment (causal). At rest a contact
        that drifts or goes flat with movement reads like its grid (subject 1: channels 23/24
        of session 1 and 16/56 of session 2 read 0.2-2.6x the grid's median raw RMS in each
        trial's first 5 s of rest, 10-60x in movement).
        """
        th = self.thresholds
        level = med["band_rms"]  # (S, N, G, 1, 1)
        active = level >= th.active_ratio * state.quietest(level)
        ok = raw_ratio < np.sqrt(th.drift_rms)
        gate = np.broadcast_to(active, raw_ratio.shape)
        # The channels held by another fit criterion than drift (the codes are disjoint; a
        # criterion no channel has is skipped: where it would change nothing).
        here = state.fixed.fit_here
        if "flat" in here:
            ok = np.where(here["flat"], raw_ratio > np.sqrt(th.array_flat), ok)
        if "powerline" in here:  # judged at rest too
            ok = np.where(here["powerline"], span["mains_share"] < np.sqrt(th.array_mains) * med["mains_share"], ok)
            gate = gate | here["powerline"]
        if "neighbour" in here:
            band_ratio = span["band_rms"] / (med["band_rms"] + 1e-30)
            ok = np.where(here["neighbour"],
                          (band_ratio < np.sqrt(th.drift_band)) & (band_ratio > 1 / np.sqrt(th.drift_band)), ok)
        return gate & ok, gate & ~ok

    # -- fitting and scoring
    def fit(self, emg: np.ndarray, *, chunk_segments: int = 16) -> QualityMonitor:
        """Fit the per-channel references on training recordings (raw, mV), the array's first.

        Channels bad from the start (see the module docstring) are found
        first, segment by segment against their grid, and reported in
        :attr:`bad_at_fit_`: one dict per channel with ``grid``, ``row``,
        ``col`` (0-based), ``criterion``, ``segments`` (training segments it
        failed in, of ``n_segments``), ``masked`` (``"always"``, or for
        ``drift`` ``"by window"``: where its band-passed signal is bad), the
        medians over the training segments of its ``raw_rms``, ``band_rms``,
        ``mains`` and ``neighbour`` ratios to the grid's median and of its
        ``low_share``, and ``evidence`` (those in words).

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
        th = self.thresholds
        if th.mains_hz is None:
            self.mains_hz_ = find_mains(x, self.fs)
        # 1. The array: each training segment's channels against their grid.
        codes: list[np.ndarray] = []
        ratio_parts: dict[str, list[np.ndarray]] = {}
        for s0 in range(0, x.shape[0], chunk_segments):
            f = self.features(x[s0 : s0 + chunk_segments])
            f.pop("_band")
            clean = f["_clean"]
            stats = self._span_stats(f, None)
            stats["mains_share"] = self._mains_share(x[s0 : s0 + chunk_segments])
            code, ratio = self._fit_criteria(stats, clean)
            codes.append(code)
            for k, v in ratio.items():
                ratio_parts.setdefault(k, []).append(v)
        code = np.concatenate(codes)  # (S, G, R, C)
        ratios = {k: np.concatenate(v) for k, v in ratio_parts.items()}
        n_seg = code.shape[0]
        fit_code = np.zeros(code.shape[1:], dtype=np.int8)
        for name in ("neighbour", "drift", "powerline", "flat"):  # the last set wins: flat first
            i = CRITERIA.index(name) + 1
            fit_code = np.where((code == i).mean(axis=0) >= th.fit_share, np.int8(i), fit_code)
        bad_fit = fit_code > 0
        self._fit_code, self._fit_bad = fit_code, bad_fit
        self._fit_masked = bad_fit & (fit_code != CRITERIA.index("drift") + 1)
        self.bad_at_fit_ = []
        for g, r, c in zip(*np.nonzero(bad_fit), strict=True):
            name = CRITERIA[fit_code[g, r, c] - 1]
            ev = {k: float(np.nanmedian(v[:, g, r, c])) for k, v in ratios.items()}
            self.bad_at_fit_.append({
                "grid": int(g), "row": int(r), "col": int(c), "criterion": name,
                "segments": int((code[:, g, r, c] == fit_code[g, r, c]).sum()), "n_segments": n_seg,
                "masked": "by window" if name == "drift" else "always",
                **ev,
                "evidence": (
                    f"{name} in {int((code[:, g, r, c] == fit_code[g, r, c]).sum())} of {n_seg} training "
                    f"segments: raw RMS {ev['raw_rms']:.2g}x the grid's median, band-passed RMS "
                    f"{ev['band_rms']:.2g}x, {100 * ev['low_share']:.0f}% of the power below "
                    f"{th.lf_hz:g} Hz, mains share {ev['mains']:.2g}x, neighbour disagreement "
                    f"{ev['neighbour']:.2g}x (medians over the segments)"
                ),
            })
        # 2. The per-channel references, the bad channels out of every interpolation.
        parts: dict[str, list[np.ndarray]] = {}
        for s0 in range(0, x.shape[0], chunk_segments):
            f = self.features(x[s0 : s0 + chunk_segments])
            band = f.pop("_band")
            self._span_stats(f, 1)  # drop the private parts
            live = np.broadcast_to(~bad_fit, f["raw_std"].shape)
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
        self._level_edges = _grid_fill(edges, bad_fit)
        self._neighbour_by_level = _grid_fill(np.fmax.accumulate(by_level[::-1], axis=0)[::-1], bad_fit)
        for k, v in parts.items():
            all_w = np.concatenate(v)
            q = np.nanquantile(all_w, _QUANTILES, axis=0)  # (3, G, R, C)
            # The grid's median without the channels bad at fit; theirs is the grid's.
            q = _grid_fill(q, bad_fit)
            grid_median = np.nanmedian(np.where(bad_fit, np.nan, q).reshape(3, q.shape[1], -1), axis=-1)
            grid_median = grid_median[:, :, None, None]
            ref[k] = np.clip(q, grid_median / spread, grid_median * spread)
        self.reference = ref
        self.shape = tuple(x.shape[i] for i in (1, 3, 4))
        return self

    def score(self, emg: np.ndarray, *, sequential: bool = True) -> QualityReport:
        """Score consecutive windows of recordings with the fitted references and the array.

        Parameters
        ----------
        emg : ndarray, shape (n_segments, n_grids, n_samples, R, C)
            Raw signal in mV, the layout the monitor was fitted on.
        sequential : bool
            The segments are consecutive recordings of one wearing, in time
            order: a channel held bad (bad at fit, or drifting) and the
            evidence that releases it carry on from one segment to the next,
            so a channel bad at fit is held from the first segment's first
            window until ``release_s`` of active windows have shown it healthy,
            whichever segments they fall in. False: each segment on its own.

        Returns
        -------
        QualityReport

        Notes
        -----
        A non-finite sample (NaN, infinity) fires the criterion ``nonfinite``
        in its window, and the filters see the channel's last finite sample
        in its place (0 before the first), so it spoils no later window.
        """
        if self.reference is None or self.shape is None:
            raise ValueError("QualityMonitor.score: fit the monitor on training data first")
        x = np.asarray(emg)
        if x.ndim != 5 or tuple(x.shape[i] for i in (1, 3, 4)) != self.shape:
            raise ValueError(
                f"emg: expected shape (n_segments, {self.shape[0]}, n_samples, {self.shape[1]}, "
                f"{self.shape[2]}) like the training data, got {x.shape}"
            )
        nonfinite = ~np.isfinite(x)
        if nonfinite.any():
            x = hold_nonfinite(x, axis=2)
        state = self.score_state(x.shape[0], sequential=sequential)
        # (S, N, G, R, C); any over one axis of the (S, N, G, W, R, C) windows is an array
        # (numpy's stubs allow a np.bool).
        nonfinite_w = cast(np.ndarray, self._windows(nonfinite).any(axis=3))
        return self.decide(self.features(x), nonfinite_w, state)

    def score_state(self, n_segments: int, *, sequential: bool = True) -> _ScoreState:
        """The sequential part of :meth:`score` before its first window: the running sums of
        the array criteria, the latches and the hysteresis. :meth:`decide` moves it on."""
        if self.reference is None or self._fit_bad is None or self._fit_code is None:
            raise ValueError("QualityMonitor: fit the monitor on training data first")
        th = self.thresholds
        span = max(1, int(round(th.span_s * self.fs / self.window_samples)))
        none = np.zeros(self._fit_bad.shape, dtype=bool)
        drift_code = np.int8(CRITERIA.index("drift") + 1)
        fit_drift = self._fit_bad & (self._fit_code == drift_code)
        # A drift (with some gestures only) needs release_s of evidence; a flat, humming or
        # disagreeing contact reads so in any movement, and is let go after fit_release_s.
        release = np.where(fit_drift, th.release_s, th.fit_release_s)
        n_release = lambda s: np.maximum(1, np.round(np.asarray(s) * self.fs / self.window_samples)).astype(np.int64)  # noqa: E731
        return _ScoreState(
            trail=_Trail(span),
            held=_Latch(self._fit_bad, n_release(release), n_segments, sequential),
            drifting=_Latch(none, n_release(th.drift_release_s), n_segments, sequential),
            hysteresis=_Hysteresis(th.k, th.n, th.m, (n_segments, *self._fit_bad.shape)),
            fixed=self._fixed(fit_drift),
        )

    def _fixed(self, fit_drift: np.ndarray) -> _Fixed:
        """The per-monitor constants of :meth:`decide` (see :class:`_Fixed`)."""
        th, ref = self.thresholds, self.reference
        assert ref is not None and self._fit_code is not None
        q01 = {k: v[0] for k, v in ref.items()}
        q99 = {k: v[2] for k, v in ref.items()}
        here = {name: self._fit_code == CRITERIA.index(name) + 1 for name in ("flat", "powerline", "neighbour")}
        windows = lambda s: max(th.m, int(np.ceil(s * self.fs / self.window_samples)))  # noqa: E731
        return _Fixed(
            fit_drift=fit_drift,
            channels=np.arange(fit_drift.size),
            fit_here={k: v for k, v in here.items() if v.any()},
            limits={
                "flat": th.flat_ratio * q01["raw_std"],
                "powerline": th.powerline_ratio * q99["powerline"],
                "rms_high": th.rms_high * q99["band_rms"],
                "rms_low": th.rms_low * q01["band_rms"],
                "low_freq": th.lf_ratio * q99["low_freq"],
                "motion": th.motion_ratio * q99["jump"],
            },
            low_freq_windows=max(th.m, windows(th.low_freq_hold_s)),
            motion_windows=windows(th.motion_hold_s),
        )

    def decide(self, f: dict[str, np.ndarray], nonfinite: np.ndarray, state: _ScoreState) -> QualityReport:
        """The flags of windows from their features (:meth:`features`), moving ``state`` on.

        Parameters
        ----------
        f : dict of ndarray
            The windows' features, (S, N, G, R, C) each (``_band`` (S, N, G, W, R, C)); consumed.
        nonfinite : ndarray of bool, shape (S, N, G, R, C)
            Channels with a non-finite sample in the window.
        state : _ScoreState
            From :meth:`score_state`, or as the windows before these left it.

        Returns
        -------
        QualityReport
            Of these N windows.
        """
        # state comes from score_state, which refuses a monitor not fitted (fit sets these).
        assert self._fit_masked is not None and self._fit_code is not None
        th, fixed = self.thresholds, state.fixed
        band = f.pop("_band")
        span = self._span_stats(f, state.trail.span, trail=state.trail)
        excl = self._fit_bad
        # One median over the stacked statistics (the same numbers per slice, a quarter of the calls:
        # what a stream pays per window is mostly NumPy's per-call cost).
        keys = list(span)
        stacked = self._grid_median(np.stack([span[k] for k in keys]), excl, trim=th.grid_trim)
        med = dict(zip(keys, stacked, strict=True))
        raw_ratio = span["raw_rms"] / (med["raw_rms"] + 1e-30)
        drift_a = (raw_ratio >= th.drift_rms) & (span["low_share"] >= th.drift_low_share)
        healthy, against = self._health_evidence(raw_ratio, span, med, state)
        drift_code = np.int8(CRITERIA.index("drift") + 1)
        fit_drift = fixed.fit_drift
        # Bad at fit: held from the first window until clear evidence of health (release_s of
        # windows in a row, the grid active). A drift found at score is held the same way: the
        # contact drifts with movement and reads like its grid between movements.
        # Released, a channel that drifted at fit is held again where it drifts again at
        # drift_again x the grid's raw RMS (below drift_rms: a Schmitt trigger, so a contact that
        # drifts with some gestures only is not let go by one quiet stretch), the grid active.
        again = fit_drift & against & (raw_ratio >= th.drift_again) & (span["low_share"] >= th.drift_low_share)
        held = state.held(again, healthy, against)
        drifting = state.drifting(drift_a, healthy, against)
        known = held & fit_drift  # drifting since the fit: masked by its band-passed signal only
        drifting |= known
        excl = held
        flat_a = (raw_ratio <= th.array_flat) & (span["band_rms"] <= 2 * th.array_flat * med["band_rms"])
        hum_a = (span["mains_share"] >= th.array_mains * med["mains_share"]) & (
            span["mains_share"] >= th.powerline_share)
        band_high = span["band_rms"] >= th.drift_band * med["band_rms"]
        limit_of = fixed.limits
        # The per-channel flat and hum tests also against the grid in the same window: the
        # references are the training session's, and a quieter wearing or a hum on the whole array
        # (another session's mains) is no contact's fault.
        grid_raw, grid_hum = self._grid_median(np.stack([f["raw_std"], f["powerline"]]), excl)
        tests = [
            ((f["raw_std"] < limit_of["flat"]) & (f["raw_std"] <= th.flat_grid * grid_raw)) | flat_a,
            f["clip_run"] >= th.clip_run_s,
            ((f["powerline"] > limit_of["powerline"]) & (f["powerline_share"] > th.powerline_share)
             & (f["powerline"] >= th.powerline_grid * grid_hum))
            | hum_a,
            f["band_rms"] > limit_of["rms_high"],
            f["band_rms"] < limit_of["rms_low"],
            # The drift itself does not mask a drifting channel (the decoder's band-pass removes it).
            (f["low_freq"] > limit_of["low_freq"]) & ~drifting,
        ]
        motion = (f["jump"] > th.motion_jump) & (f["jump"] > limit_of["motion"]) & ~drifting
        first = np.zeros(f["raw_std"].shape, dtype=np.int8)
        for i in range(len(tests) - 1, -1, -1):
            first = np.where(tests[i], np.int8(i + 1), first)
        # A drifting channel is masked where its band-passed signal is bad against the grid's.
        first = np.where(drifting & (first == 0) & band_high, drift_code, first)
        # A non-finite sample names its window whatever else fired (the filters saw it held).
        nonfinite_code = np.int8(CRITERIA.index("nonfinite") + 1)
        first = np.where(nonfinite, nonfinite_code, first)
        # Drifting channels and the channels held bad from the fit are no one's interpolation.
        live = (first == 0) & ~drifting & ~excl
        band_c = np.ascontiguousarray(band)  # both passes' interpolation (see _neighbour_scores)
        disagree, closest, level = self._neighbour_scores(band, live, band_c=band_c)
        which = np.add.reduce(level[None] > self._level_edges[:, None, None], axis=0)  # (S, N, G, R, C)
        # The reference at each window's level: np.choose(which, self._neighbour_by_level), picked
        # by one fancy index (np.choose broadcasts all six levels).
        by_level = self._neighbour_by_level.reshape(len(self._neighbour_by_level), -1)  # (B, G * R * C)
        limit = by_level[which.reshape(-1, by_level.shape[1]), fixed.channels].reshape(which.shape)
        neighbour = live & (disagree > th.neighbour_ratio * limit)
        # Second pass without the first pass's suspects: a healthy channel beside a bad
        # one disagrees only through that neighbour, and is cleared here. A channel whose
        # live neighbours were all suspects (a humming contact beside a held one: its
        # other neighbours disagree through it) has no second opinion: its first stands where it
        # disagrees more than any of those neighbours (it is the source; a healthy channel amid
        # bad ones disagrees less than they do).
        live2 = live & ~neighbour
        if neighbour.any():
            ratio1 = np.where(neighbour, disagree / (th.neighbour_ratio * limit), 0.0)
            # The second pass's interpolation differs from the first's only beside a suspect:
            # recomputed there (what _neighbour_scores(band, live2, closest=False) gives).
            disagree2 = _redo_disagreement(band_c, live2, neighbour, disagree)
            first_stands = neighbour & (ratio1 > _loudest_neighbour(ratio1))
        else:
            # No suspect: the second pass's interpolation is the first's (the same numbers; a
            # stream's usual window skips half the neighbour work).
            disagree2, first_stands = disagree, neighbour
        # Against the array too: at least neighbour_array x the grid's median disagreement in the
        # same window (its live channels). The per-channel references are the training
        # session's; after the array is put on again a contact's disagreement shifts by its own
        # impedance (session 1 -> 2 and 3: 1.7% of the channel-windows, median 2x the grid's),
        # while a noisy or humming contact stands 3-30x above the grid's.
        with np.errstate(all="ignore"):  # a window whose grid has no live channel left: NaN, no flag
            grid1, grid2 = self._grid_median(
                np.stack([np.where(live, disagree, np.nan), np.where(live2, disagree2, np.nan)]), None)
        neighbour = live & np.where(
            np.isnan(disagree2),
            first_stands & (disagree >= th.neighbour_array * grid1),
            (disagree2 > th.neighbour_ratio * limit) & (disagree2 >= th.neighbour_array * grid2),
        )
        # A bridge is judged on the band-passed signals, so a drifting channel is not spared it
        # (bridged to a drifting contact, a healthy one drifts too).
        bridge = ((first == 0) | drifting) & ~neighbour & ~(held & self._fit_masked) & (closest < th.bridge_ratio)
        first = np.where(neighbour, np.int8(7), first)
        first = np.where(bridge, np.int8(8), first)
        # Channels masked from the start: every window fires, with their criterion where none other.
        fit_masked = held & self._fit_masked
        first = np.where(fit_masked & (first == 0), self._fit_code, first)
        first = np.where(motion & (first == 0), np.int8(CRITERIA.index("motion") + 1), first)
        first = np.where(nonfinite, nonfinite_code, first)  # (a bridge or motion may have named it)
        fired = first > 0
        # Clean windows each fired window asks for before the flag clears: the longest hold of
        # the criteria that fired in it, not only of the one that names it (a motion burst
        # also fires rms_high or neighbour, which come first in the order).
        need = np.full(fired.shape, th.m, dtype=np.int64)
        need = np.where(tests[5] | (first == drift_code), fixed.low_freq_windows, need)
        need = np.where(motion, np.maximum(need, fixed.motion_windows), need)
        bad, criterion = state.hysteresis(fired, first, need)
        drift_flag = drifting  # the latch is its hold
        # Bad at fit: flagged (and masked, but a drifting one) from the first window on.
        bad |= fit_masked
        criterion = np.where(bad & (criterion == 0), self._fit_code, criterion)
        flagged = bad | drift_flag | excl
        criterion = np.where(flagged & ~bad, np.where(excl, self._fit_code, drift_code), criterion)
        return QualityReport(bad=bad, fired=fired | drifting | excl, criterion=criterion.astype(np.int8),
                             window_samples=self.window_samples, flagged=flagged)


def _mean(a: np.ndarray, axis: int, *, keepdims: bool = False) -> np.ndarray:
    """``np.mean(a, axis=axis, keepdims=keepdims)`` of a float array: the calls it makes (the sum,
    then the division by the count as an intp, in place), without its Python wrapper."""
    # numpy's stubs type keepdims only as Literal[False] or Literal[True], not bool
    total = np.add.reduce(a, axis=axis, keepdims=keepdims)  # type: ignore[call-overload]
    return np.true_divide(total, np.intp(a.shape[axis]), out=total, casting="unsafe")


def _var(a: np.ndarray, axis: int) -> np.ndarray:
    """``np.var(a, axis=axis)`` of a float array: the calls it makes (the mean, the squared
    deviations in place, their mean), without its Python wrapper."""
    count = np.intp(a.shape[axis])
    mean = np.add.reduce(a, axis=axis, keepdims=True)
    np.true_divide(mean, count, out=mean, casting="unsafe")
    dev = np.subtract(a, mean)
    np.square(dev, out=dev)
    total = np.add.reduce(dev, axis=axis)
    return np.true_divide(total, count, out=total, casting="unsafe")


def _grid_nanmedian(a: np.ndarray) -> np.ndarray:
    """``np.nanmedian(a, axis=(-2, -1), keepdims=True)``, the same numbers at a fraction of the cost.

    NumPy's nanmedian of small slices goes through masked arrays (about 1 ms for a
    window's grids, most of a stream's scoring step); this is its arithmetic (the
    sorted values, NaN last, the two middle ones summed and halved) on plain arrays.
    All-NaN slices give NaN (without nanmedian's warning).
    """
    a = np.asarray(a)
    flat = np.sort(a.reshape(-1, a.shape[-2] * a.shape[-1]), axis=-1)  # NaN sort last
    count = flat.shape[-1] - np.add.reduce(np.isnan(flat), axis=-1)
    # The two middle values of the count finite ones (the same one where the count is odd); with
    # none finite, index -1 picks a NaN (the last), so the median is NaN without a test.
    rows = np.arange(flat.shape[0])
    med = (flat[rows, (count - 1) // 2] + flat[rows, count // 2]) / 2.0
    return med.reshape(*a.shape[:-2], 1, 1)


def _grid_median_plain(a: np.ndarray) -> np.ndarray:
    """``np.median(a, axis=(-2, -1), keepdims=True)``, the same numbers with a tenth of its calls.

    The sorted values of each grid, the two middle ones summed and halved (as ``np.median``
    averages them); NaN where the grid has one (``np.median`` propagates NaN).
    """
    flat = np.sort(a.reshape(*a.shape[:-2], -1), axis=-1)  # NaN sort last
    n = flat.shape[-1]
    med = (flat[..., (n - 1) // 2] + flat[..., n // 2]) / 2.0 if n % 2 == 0 else flat[..., n // 2] * 1.0
    med = np.where(np.isnan(flat[..., -1]), np.nan, med)
    return med.reshape(*a.shape[:-2], 1, 1)


def _grid_fill(a: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """``a`` (..., G, R, C) with the ``bad`` channels' values set to their grid's median of the others."""
    if not bad.any():
        return a
    fill = np.nanmedian(np.where(bad, np.nan, a).reshape(*a.shape[:-2], -1), axis=-1)[..., None, None]
    return np.where(bad, fill, a)


def find_mains(emg: np.ndarray, fs: float, *, default: float = 50.0, prominence: float = 5.0) -> float:
    """The mains frequency of recordings, 50 or 60 Hz, from the channels that hum.

    Welch's periodogram (1 s segments, or the segment's length) of each
    channel and segment, mean removed; at 50 and 60 Hz (and their 3rd
    harmonics) the peak bin over the median of the bins 3-8 Hz away (EMG's
    broad spectrum gives about 1.5); the 99th percentile of that ratio over
    the channels and segments (hum is often on a few contacts only). The
    frequency whose peak stands out more wins if it stands ``prominence``
    times above its neighbours; else (nothing hums) ``default``.

    Parameters
    ----------
    emg : ndarray, shape (n_segments, n_grids, n_samples, R, C)
        Raw signal (up to 16 segments are used).
    fs : float

    Returns
    -------
    float
        50.0 or 60.0, or ``default``.
    """
    x = np.asarray(emg[:16], dtype=np.float64)
    nper = min(x.shape[2], int(fs))
    freqs, psd = scipy.signal.welch(x, fs=fs, nperseg=nper, axis=2, detrend="constant")
    spec = np.moveaxis(psd, 2, -1).reshape(-1, freqs.size)  # (segments * channels, F)
    score: dict[float, float] = {}
    for f0 in (50.0, 60.0):
        parts = [0.0]
        for h in (1, 3):
            fc = h * f0
            if fc + 8 >= fs / 2:
                continue
            peak = spec[:, np.abs(freqs - fc) <= max(1.0, fs / nper)].max(axis=1)
            side = (np.abs(freqs - fc) >= 3) & (np.abs(freqs - fc) <= 8)
            if not side.any():
                continue
            parts.append(float(np.quantile(peak / (np.median(spec[:, side], axis=1) + 1e-30), 0.99)))
        score[f0] = max(parts)
    best = max(score, key=score.__getitem__)
    return best if score[best] >= prominence else float(default)


def _longest_run(a: np.ndarray, axis: int) -> np.ndarray:
    """Length of the longest run of True along ``axis``."""
    n = a.shape[axis]
    out_shape = a.shape[:axis] + a.shape[axis + 1 :]
    if n == 0:
        return np.zeros(out_shape, dtype=np.int64)
    # No two Trues in a row anywhere (a window's extreme is usually one sample): every run is 1
    # long, and the longest is whether there is one.
    ahead = [slice(None)] * a.ndim
    behind = [slice(None)] * a.ndim
    ahead[axis], behind[axis] = slice(1, None), slice(0, -1)
    if not (a[tuple(ahead)] & a[tuple(behind)]).any():
        # The callers' a is N-d (the windows, N >= 2): any over one axis is an array (numpy's
        # stubs allow a np.bool; a 1-d a would give an np.int64, as it always did).
        return cast(np.ndarray, a.any(axis=axis).astype(np.int64))
    # Each sample's distance to the last False at or before it is the run it ends (0 at a False);
    # accumulated along the axis in place (no moved copy: the inner axes stay contiguous).
    index = np.arange(n).reshape((n,) + (1,) * (a.ndim - axis % a.ndim - 1))
    last_false = np.maximum.accumulate(np.where(a, -1, index), axis=axis)
    return (index - last_false).max(axis=axis).astype(np.int64)


def hold_nonfinite(x: np.ndarray, *, axis: int, hold: np.ndarray | None = None) -> np.ndarray:
    """``x`` with each non-finite sample replaced by the last finite one before it along ``axis``.

    Parameters
    ----------
    x : ndarray
        Samples, time on ``axis``.
    axis : int
    hold : ndarray, optional
        The value before the first sample (``x``'s shape without ``axis``): a stream's last
        finite sample; 0 where None.

    Returns
    -------
    ndarray of float64, shape of ``x`` (a new array)
    """
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, -1)
    finite = np.isfinite(x)
    start = np.zeros(x.shape[:-1]) if hold is None else np.asarray(hold, dtype=np.float64)
    # Index of the last finite sample at or before each one (-1: none yet, the hold).
    last = np.maximum.accumulate(np.where(finite, np.arange(x.shape[-1]), -1), axis=-1)
    filled = np.take_along_axis(np.where(finite, x, 0.0), np.maximum(last, 0), axis=-1)
    out = np.where(last >= 0, filled, start[..., None])
    return np.moveaxis(out, -1, axis)


class _Trail:
    """Running means over the trailing ``span`` windows (axis 1), carried from call to call.

    A mean is a cumulative sum's difference, as a whole segment's ``np.cumsum`` computes it:
    a stream scoring one window at a time adds the same numbers in the same order, so its
    means equal the offline ones bit for bit.
    """

    def __init__(self, span: int):
        self.span = int(span)
        self.seen = 0  # windows before the current call
        self._carry: dict[str, np.ndarray] = {}  # each sum's last value, (S, 1, ...)
        # Each sum's last `span` values, (S, <=span, ...), in order; or, once a call of one window
        # has come (a stream's), a ring (S, span, ...) with window w's value in slot w % span, so
        # a window costs one slot's write and not a copy of the whole history.
        self._history: dict[str, np.ndarray] = {}
        self._ring: set[str] = set()

    def __call__(self, key: str, a: np.ndarray) -> np.ndarray:
        """Means over windows (w - span, w] of ``a`` (S, N, ...), fewer at the start: causal."""
        if a.shape[1] == 1:
            return self._one(key, a)
        n, L = a.shape[1], self.span
        carry = self._carry.get(key, np.zeros_like(a[:, :1]))
        cs = np.cumsum(np.concatenate([carry, a], axis=1), axis=1)[:, 1:]  # 0 + a0 == a0: exact
        past = self._ordered(key, cs[:, :0])
        full = np.concatenate([past, cs], axis=1)
        h = past.shape[1]
        out = cs.copy()
        j0 = max(0, L - self.seen)  # the first window with a predecessor `span` windows back
        if j0 < n:
            out[:, j0:] -= full[:, h + j0 - L : h + n - L]
        self._carry[key] = cs[:, -1:]
        self._history[key] = full[:, -L:]
        count = np.minimum(np.arange(self.seen + 1, self.seen + n + 1), L)
        return out / count.reshape(1, -1, *([1] * (a.ndim - 2)))

    def _ordered(self, key: str, empty: np.ndarray) -> np.ndarray:
        """The history of ``key`` in window order (``empty`` where there is none yet)."""
        past = self._history.get(key, empty)
        if key in self._ring:
            self._ring.discard(key)
            h = min(self.seen, self.span)
            past = past[:, np.arange(self.seen - h, self.seen) % self.span]
        return past

    def _one(self, key: str, a: np.ndarray) -> np.ndarray:
        """:meth:`__call__` of one window (S, 1, ...): the same numbers, the history a ring."""
        L, w = self.span, self.seen
        carry = self._carry.get(key)
        cs = (0.0 + a) if carry is None else carry + a  # np.cumsum's second value of [carry (0 at first), a]
        if key not in self._ring:
            past = self._ordered(key, cs[:, :0])
            ring = np.zeros((a.shape[0], L, *a.shape[2:]), dtype=cs.dtype)
            h = past.shape[1]
            ring[:, np.arange(w - h, w) % L] = past
            self._history[key] = ring
            self._ring.add(key)
        ring = self._history[key]
        slot = w % L
        out = cs - ring[:, slot : slot + 1] if w >= L else cs  # window w - span's sum is in the slot
        ring[:, slot] = cs[:, 0]
        self._carry[key] = cs
        return out / min(w + 1, L)

    def advance(self, n: int) -> None:
        """The call's ``n`` windows are done (every sum of them has been taken)."""
        self.seen += n


class _Latch:
    """Held from a trigger (or the first window, ``start_on`` (G, R, C)) until ``n_release``
    ``healthy`` windows with no window ``against`` in between; arrays (S, N, G, R, C), time on
    axis 1. ``sequential``: the segments are consecutive (the state and the evidence carry on
    from one segment's end to the next one's start; ``start_on`` holds at the first one). The
    state carries on from call to call (a stream)."""

    def __init__(self, start_on: np.ndarray, n_release: np.ndarray, n_segments: int, sequential: bool):
        self.start_on, self.n_release, self.sequential = start_on, n_release, sequential
        rows = 1 if sequential else n_segments
        self.state = np.broadcast_to(start_on, (rows, *start_on.shape)).copy()
        self.run = np.zeros(self.state.shape, dtype=np.int64)

    def __call__(self, trigger: np.ndarray, healthy: np.ndarray, against: np.ndarray) -> np.ndarray:
        n_seg, n_win = trigger.shape[:2]
        out = np.zeros(trigger.shape, dtype=bool)
        # Rows as slices (views; a stream's one row costs no fancy indexing).
        groups = [slice(s, s + 1) for s in range(n_seg)] if self.sequential else [slice(None)]
        state, run = self.state, self.run
        for idx in groups:
            for w in range(n_win):
                run = np.where(against[idx, w], 0, run + healthy[idx, w])
                state = (state & (run < self.n_release)) | trigger[idx, w]
                run = np.where(state, run, 0)
                out[idx, w] = state
        self.state, self.run = state, run
        return out


class _Hysteresis:
    """Flag after k of the last n windows fired; clear after the clean windows the episode asks
    for (axis 1 is time); the state and the last n - 1 windows carry on from call to call."""

    def __init__(self, k: int, n: int, m: int, shape: tuple[int, ...]):
        self.k, self.n, self.m = k, n, m
        self.state = np.zeros(shape, dtype=bool)
        self.reason = np.zeros(shape, dtype=np.int8)
        self.clean_run = np.zeros(shape, dtype=np.int64)
        self.hold = np.full(shape, m, dtype=np.int64)  # clean windows the current episode asks for
        self._fired = np.zeros((shape[0], 0, *shape[1:]), dtype=bool)  # the last n - 1 windows
        self._need = np.zeros(self._fired.shape, dtype=np.int64)

    def __call__(self, fired: np.ndarray, first: np.ndarray, need: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k, n, m = self.k, self.n, self.m
        need_w = np.where(fired, np.maximum(need, m), m)  # clean windows each fired window asks for
        h = self._fired.shape[1]
        all_fired = np.concatenate([self._fired, fired], axis=1)
        all_need = np.concatenate([self._need, need_w], axis=1)
        bad = np.zeros_like(fired)
        crit = np.zeros_like(first)
        state, reason, clean_run, hold = self.state, self.reason, self.clean_run, self.hold
        for w in range(fired.shape[1]):
            lo, hi = max(0, h + w - n + 1), h + w + 1
            recent = np.add.reduce(all_fired[:, lo:hi], axis=1)
            clean_run = np.where(fired[:, w], 0, clean_run + 1)
            hold = np.where(state, np.maximum(hold, need_w[:, w]), np.maximum.reduce(all_need[:, lo:hi], axis=1))
            state = np.where(state, clean_run < hold, recent >= k)
            reason = np.where(fired[:, w], first[:, w], reason)
            bad[:, w] = state
            crit[:, w] = np.where(state, reason, 0)
        self.state, self.reason, self.clean_run, self.hold = state, reason, clean_run, hold
        self._fired, self._need = all_fired[:, -(n - 1):] if n > 1 else all_fired[:, :0], \
            all_need[:, -(n - 1):] if n > 1 else all_need[:, :0]
        return bad, crit


@dataclass(frozen=True)
class _Fixed:
    """What :meth:`QualityMonitor.decide` reads of the fitted monitor, each window the same:
    computed once a scoring (:meth:`QualityMonitor.score_state`), by the same operations."""

    fit_drift: np.ndarray  # (G, R, C): bad at fit by drift
    channels: np.ndarray  # np.arange(G * R * C)
    fit_here: dict[str, np.ndarray]  # (G, R, C): bad at fit by flat, powerline, neighbour (those some channel is)
    limits: dict[str, np.ndarray]  # each per-channel test's threshold times its reference, (G, R, C)
    low_freq_windows: int  # clean windows a low_freq or drift flag asks for
    motion_windows: int  # and a motion flag


@dataclass
class _ScoreState:
    """What :meth:`QualityMonitor.decide` carries from window to window of a segment."""

    trail: _Trail
    held: _Latch
    drifting: _Latch
    hysteresis: _Hysteresis
    fixed: _Fixed
    quiet: np.ndarray | None = None  # the grid's quietest running band-passed RMS so far, (S, 1, G, 1, 1)

    def quietest(self, level: np.ndarray) -> np.ndarray:
        """The running minimum of ``level`` (S, N, G, 1, 1) along the windows, this call's included."""
        low = np.minimum.accumulate(level, axis=1)
        if self.quiet is not None:
            low = np.minimum(low, self.quiet)
        self.quiet = low[:, -1:]
        return low


def _hysteresis(fired: np.ndarray, first: np.ndarray, k: int, n: int, m: int, *,
                holds: dict[int, int] | None = None, need: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Flag after k of the last n windows fired; clear after m clean windows (axis 1 is time).

    A flag whose episode (or the n windows that raised it) saw a criterion
    code of ``holds`` clears after that code's number of clean windows instead
    (the longest of those seen). ``need`` (the shape of ``fired``): the clean
    windows each fired window asks for, given directly (``holds`` then unused).
    """
    lookup = np.full(len(CRITERIA) + 1, m, dtype=np.int64)
    for code, windows in (holds or {}).items():
        lookup[code] = max(m, int(windows))
    if need is None:
        need = lookup[first.astype(np.int64)]
    return _Hysteresis(k, n, m, fired.shape[:1] + fired.shape[2:])(fired, first, need)
