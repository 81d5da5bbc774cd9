"""The quality monitor on a stream: raw chunks in, the bad-electrode mask out, as ``score`` flags it.

:class:`StreamingQuality` runs a fitted :class:`~robustemg.faults.quality.QualityMonitor`
causally on raw chunks of any length. It keeps each of the monitor's causal filters'
state from chunk to chunk (started at the stream's first sample, as ``score`` starts
them at a segment's), buffers the samples of the window in progress, and when a
window is complete computes its features and its decision with the monitor's own
code (:meth:`~robustemg.faults.quality.QualityMonitor.decide`, whose running sums,
latches and hysteresis carry on from window to window). The flags are therefore those
of ``monitor.score`` on the same recording (one segment), bit for bit, on every
electrode of the array.

A window's decision holds from the window's end on (as
:meth:`~robustemg.faults.quality.QualityReport.sample_mask`): :meth:`StreamingQuality.push`
returns the mask of each sample of the chunk, so a window that ends inside a chunk
changes the mask from that sample on.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.signal

from ..faults.quality import CRITERIA, QualityMonitor, hold_nonfinite

__all__ = ["MaskSource", "QualityEvent", "StreamingQuality"]

log = logging.getLogger("robustemg.realtime.quality")


def _checked_kernel() -> Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None:
    """The kernel behind ``scipy.signal.sosfilt`` if it filters in place as sosfilt does, else None.

    On a 20-sample chunk sosfilt's argument checks and axis moves cost three times the
    filtering. The kernel is private: it is used only if it imports and gives sosfilt's numbers
    on a small case (another scipy may move or change it; sosfilt is then the fallback).
    """
    try:
        from scipy.signal._sosfilt import _sosfilt as kernel
    except ImportError:  # pragma: no cover - another scipy layout
        return None
    sos = scipy.signal.butter(2, [0.1, 0.4], btype="band", output="sos")
    x = np.sin(np.arange(24.0)).reshape(3, 8)
    zi = np.linspace(-1, 1, 3 * sos.shape[0] * 2).reshape(3, sos.shape[0], 2)
    want, want_zf = scipy.signal.sosfilt(sos, x, axis=-1, zi=np.moveaxis(zi, 1, 0))
    y, z = x.copy(), zi.copy()
    try:
        kernel(np.ascontiguousarray(sos), y, z)
    except (TypeError, ValueError):  # pragma: no cover - another signature
        return None
    if not (np.array_equal(y, want) and np.array_equal(z, np.moveaxis(want_zf, 0, 1))):
        return None  # pragma: no cover
    return kernel


_sosfilt_kernel = _checked_kernel()


def _sosfilt_inplace(sos: np.ndarray, x: np.ndarray, zi: np.ndarray) -> None:
    """Filter each row of ``x`` in place, its state ``zi`` carried in place.

    Parameters
    ----------
    sos : ndarray, shape (n_sections, 6)
        C-contiguous float64.
    x : ndarray of float64, shape (n_signals, n_samples)
        C-contiguous; overwritten by the filtered signal.
    zi : ndarray of float64, shape (n_signals, n_sections, 2)
        C-contiguous; the state before ``x``, overwritten by the state after it.

    The same numbers as ``scipy.signal.sosfilt(sos, x, axis=-1, zi=...)`` (which calls the
    kernel on these very layouts).
    """
    if _sosfilt_kernel is not None:
        _sosfilt_kernel(sos, x, zi)
        return
    y, zf = scipy.signal.sosfilt(sos, x, axis=-1, zi=np.moveaxis(zi, 1, 0))
    x[...] = y
    zi[...] = np.moveaxis(zf, 0, 1)


@dataclass(frozen=True)
class QualityEvent:
    """One change of an electrode's state.

    Attributes
    ----------
    grid, row, col : int
        The electrode (0-based).
    bad : bool
        True: flagged bad (masked for decoding) from ``time_s`` on; False: cleared.
    criterion : str
        What fired (:data:`~robustemg.faults.quality.CRITERIA`); for a clear, the
        criterion of the flag that ends.
    time_s : float
        Stream time of the change: the end of the window that decided it, seconds
        since the first sample (or the last :meth:`StreamingQuality.reset`).
    window : int
        Index of that window.
    """

    grid: int
    row: int
    col: int
    bad: bool
    criterion: str
    time_s: float
    window: int

    def __str__(self) -> str:
        what = "bad" if self.bad else "clear"
        return (f"electrode grid {self.grid} row {self.row} col {self.col}: {what} ({self.criterion}) "
                f"at {self.time_s:.3f} s")


class MaskSource(Protocol):
    """What a :class:`~robustemg.realtime.StreamingDecoder` reads of its monitor (``decoder.quality``):
    :class:`StreamingQuality`, or :class:`~robustemg.realtime.fault_replay.OracleMask` (the true
    faulty electrodes)."""

    bad: np.ndarray
    events: list

    def push(self, chunk: np.ndarray) -> np.ndarray: ...

    def reset(self) -> None: ...

    def criteria(self) -> np.ndarray: ...


class StreamingQuality:
    """A fitted :class:`~robustemg.faults.quality.QualityMonitor`, fed chunk by chunk.

    Parameters
    ----------
    monitor : QualityMonitor
        Fitted on the stream's array (its ``shape`` ``(n_grids, R, C)``) at the
        stream's sampling rate.
    on_change : callable, optional
        Called with each :class:`QualityEvent` as it happens (besides the log line on
        the ``robustemg.realtime.quality`` logger, level INFO).

    Attributes
    ----------
    bad : ndarray of bool, shape (n_grids, R, C)
        The electrodes flagged bad (to mask) after the last complete window.
    criterion : ndarray of int8, shape (n_grids, R, C)
        1 + index into :data:`~robustemg.faults.quality.CRITERIA` of what fired, where
        flagged (``flagged``), else 0.
    flagged : ndarray of bool, shape (n_grids, R, C)
        ``bad`` and the channels flagged but kept for decoding (drifting with a
        healthy band-passed signal).
    events : list of QualityEvent
        The changes of the last :meth:`push`.
    n_windows : int
        Windows decided since the last :meth:`reset`.
    """

    def __init__(self, monitor: QualityMonitor, *, on_change: Callable[[QualityEvent], None] | None = None):
        if not isinstance(monitor, QualityMonitor):
            raise ValueError(f"quality: expected a fitted robustemg.faults.quality.QualityMonitor, got "
                             f"{type(monitor).__name__}")
        if monitor.reference is None or monitor.shape is None:
            raise ValueError("quality: the QualityMonitor is not fitted; expected one fitted on the "
                             "subject's training recordings (QualityMonitor(fs).fit(train_raw))")
        self.monitor = monitor
        self.fs = monitor.fs
        self.shape = tuple(monitor.shape)
        self.window_samples = monitor.window_samples
        self.on_change = on_change
        # The monitor's causal filters, in the order of QualityMonitor.features (the kernel
        # wants them C-contiguous float64).
        self._sos = tuple(np.ascontiguousarray(sos, dtype=np.float64)
                          for sos in (monitor._band, monitor._low, monitor._clean))
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next chunk starts a new recording (filters, running sums, flags).

        What follows is scored as ``monitor.score`` scores that recording alone: a contact bad
        at fit is held from its first window again (``score(..., sequential=True)`` over several
        segments instead carries the latches from one segment to the next).
        """
        g, r, c = self.shape
        n_ch, w = g * r * c, self.window_samples
        # Each filter's state, (channels, sections, 2): the layout of scipy's kernel, kept from
        # chunk to chunk (None until the first sample starts it).
        self._zi: list[np.ndarray] | None = None
        # The window in progress: its raw samples and their three filtered versions, time last,
        # (4, G, R, C, W) -- the layout np.concatenate of (G, R, C, n) pieces along time gives, so
        # the window's reductions add in the same order as before -- filled up to _pending_n.
        self._window = np.empty((1 + len(self._sos), g, r, c, w))
        # Its four parts as the monitor's windows, (1, 1, G, W, R, C) views (what
        # QualityMonitor._windows makes of a (1, G, W, R, C) segment), made once.
        self._window_views = tuple(part.transpose(0, 3, 1, 2)[None, None] for part in self._window)
        self._pending_n = 0
        self._pending_nonfinite = np.zeros((1, g, r, c), dtype=bool)
        self._hold = np.zeros((g, r, c))  # last finite sample of each channel
        self._n_ch = n_ch
        self._prev_low_mean: np.ndarray | None = None
        self._state = self.monitor.score_state(1)
        self.bad = np.zeros(self.shape, dtype=bool)
        self.criterion = np.zeros(self.shape, dtype=np.int8)
        self.flagged = np.zeros(self.shape, dtype=bool)
        self.events: list[QualityEvent] = []
        self.n_windows = 0
        self.n_received = 0

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """Feed raw samples; the bad mask that holds at each of them.

        Parameters
        ----------
        chunk : array_like, shape (n_grids, n_samples, R, C)
            Raw signal in the monitor's units (mV), any number of samples.

        Returns
        -------
        ndarray of bool, shape (n_samples, n_grids, R, C)
            :attr:`bad` as it holds at each sample: a window's decision holds from
            its end on, so the mask changes inside a chunk where a window ends.
        """
        x = np.asarray(chunk)
        g, r, c = self.shape
        if x.ndim != 4 or (x.shape[0], *x.shape[2:]) != self.shape:
            raise ValueError(f"chunk has shape {x.shape}; expected (n_grids={g}, n_samples, {r}, {c}) like "
                             "the monitor's training data")
        n = x.shape[1]
        self.events = []
        masks = np.empty((n, *self.shape), dtype=bool)
        if n == 0:
            return masks
        x_t = x.transpose(0, 2, 3, 1)  # (G, R, C, n): time last, as QualityMonitor._causal
        nonfinite = ~np.isfinite(x_t)
        any_nonfinite = bool(nonfinite.any())
        if any_nonfinite:
            x_t = hold_nonfinite(x_t, axis=-1, hold=self._hold)
        x_t = x_t.astype(np.float64, copy=False)
        self._hold = x_t[..., -1].copy()  # a copy: the caller may reuse its chunk's buffer
        if self._zi is None:
            # Started at the stream's first sample, as QualityMonitor._causal starts a segment's.
            first = x_t[..., 0].reshape(-1, 1, 1)
            self._zi = [scipy.signal.sosfilt_zi(sos)[None] * first for sos in self._sos]
        done = 0
        w = self.window_samples
        while done < n:
            take = min(n - done, w - self._pending_n)
            # Filtered as the samples arrive (the state carried: the same numbers as one pass over
            # the recording), so a window's end pays for its features and decision only.
            self._filter(x_t[..., done : done + take])
            if any_nonfinite:
                self._pending_nonfinite |= nonfinite[..., done : done + take].any(axis=-1)
            self._pending_n += take
            masks[done : done + take] = self.bad  # the last decision holds until a window ends
            done += take
            self.n_received += take
            if self._pending_n == w:
                self._decide()
        return masks

    def _filter(self, piece: np.ndarray) -> None:
        """Write ``piece`` (G, R, C, n) and its three filtered versions into the window in progress.

        One scratch array holds the four (a broadcast copy), the filters run in place on its rows
        (scipy's kernel wants each signal's samples contiguous), and one assignment stores it:
        six NumPy calls a chunk where ``scipy.signal.sosfilt`` made about forty.
        """
        g, r, c, take = piece.shape
        at = self._pending_n
        scratch = np.empty((len(self._sos) + 1, self._n_ch, take))
        scratch.reshape(-1, g, r, c, take)[:] = piece
        for i, (sos, zi) in enumerate(zip(self._sos, self._zi, strict=True)):  # type: ignore[arg-type]
            _sosfilt_inplace(sos, scratch[i + 1], zi)
        self._window[..., at : at + take] = scratch.reshape(-1, g, r, c, take)

    def _decide(self) -> None:
        """Score the complete window in ``_pending`` and update the flags."""
        monitor = self.monitor
        raw, band, low, clean = self._window_views  # each (1, 1, G, W, R, C)
        f = monitor._window_features(raw, band, low, clean, prev_low_mean=self._prev_low_mean, keep_clean=False)
        self._prev_low_mean = f["_low_mean"][:, -1]
        report = monitor.decide(f, self._pending_nonfinite[:, None], self._state)  # (1, 1, G, R, C) flags
        self._pending_n = 0  # (the features are copies: the window's buffer is free again)
        self._pending_nonfinite = np.zeros_like(self._pending_nonfinite)
        bad = report.bad[0, 0]
        criterion = report.criterion[0, 0]
        changed = bad != self.bad
        time_s = self.n_received / self.fs
        for gi, ri, ci in zip(*np.nonzero(changed), strict=True):
            code = criterion[gi, ri, ci] if bad[gi, ri, ci] else self.criterion[gi, ri, ci]
            event = QualityEvent(int(gi), int(ri), int(ci), bool(bad[gi, ri, ci]),
                                 CRITERIA[code - 1] if code > 0 else "none", time_s, self.n_windows)
            self.events.append(event)
            log.info("%s", event)
            if self.on_change is not None:
                self.on_change(event)
        assert report.flagged is not None  # QualityReport.__post_init__ fills it
        self.bad, self.criterion, self.flagged = bad, criterion, report.flagged[0, 0]
        self.n_windows += 1

    def criteria(self) -> np.ndarray:
        """The criterion of each flagged electrode by name, ``""`` elsewhere, str ``(n_grids, R, C)``."""
        names = np.array(["", *CRITERIA], dtype=object)
        return names[self.criterion]
