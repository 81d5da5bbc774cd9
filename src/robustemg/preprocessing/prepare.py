"""Preprocessing of the paper: band-pass, z-score fitted on training repetitions, rectify.

The order is the paper's (section II-B): a 4th-order Butterworth band-pass
10-500 Hz, zero-phase (``scipy.signal.sosfiltfilt``) over each segment with
its context, then the context is cropped; z-score per channel (grid x
electrode) with mean and standard deviation fitted on the training
repetitions only and applied to both splits; then the absolute value.

The pieces (:func:`bandpass_sos`, :func:`bandpass`, :func:`fit_zscore`,
:func:`apply_zscore`, :func:`rectify`) work on any array laid out
``(..., n_grids, n_times, 8, 8)``, so a streaming decoder can reuse them on
chunks ``(n_grids, n_times, 8, 8)``.

:func:`load_prepared_subject` prepares a subject straight from its file,
reading and filtering a chunk of segments at a time into the prepared arrays,
so the loaded segments (with context) never exist whole.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypedDict, Unpack

import numpy as np
import scipy.signal

from ..data.loader import DatabaseWarning, open_subject
from ..data.segments import Segments

__all__ = [
    "PreparedSubject",
    "apply_zscore",
    "bandpass",
    "bandpass_sos",
    "filter_sos",
    "fit_zscore",
    "load_prepared_subject",
    "notch_sos",
    "rectify",
]

# Filtering converts to float64; blocks of this many samples bound the
# temporaries (~3 copies of a block) whatever the subject's size.
_BLOCK_VALUES = 1 << 22
# A channel whose training std is below this is flat (a dead electrode).
_FLAT_STD = 1e-12
#: Segments :func:`load_prepared_subject` reads and filters at a time: a buffer
#: small beside a subject's prepared arrays, yet enough segments per read that
#: the per-read overhead is amortised (larger chunks buy little speed for
#: their memory; bench/bench_memory.py measures it).
DEFAULT_CHUNK_SEGMENTS = 16


class FilterKwargs(TypedDict):
    """The filter's keyword arguments of :func:`bandpass` (:attr:`PreparedSubject.filter_kwargs`)."""

    low_hz: float
    high_hz: float
    order: int
    notch_hz: float | None
    notch_q: float


def bandpass_sos(
    fs: float, low_hz: float = 10.0, high_hz: float = 500.0, order: int = 4
) -> np.ndarray:
    """Second-order sections of the Butterworth band-pass.

    Parameters
    ----------
    fs : float
        Sampling rate in Hz.
    low_hz, high_hz : float
        Pass band edges (-3 dB), ``0 < low_hz < high_hz < fs / 2``.
    order : int
        Butterworth order of each edge (``scipy.signal.butter(order, ...,
        btype="band")``; the band-pass has ``2 * order`` poles). Also usable
        causally with ``scipy.signal.sosfilt`` and ``sosfilt_zi`` for streaming.

    Returns
    -------
    ndarray, shape (order, 6)

    Raises
    ------
    ValueError
        If the band does not fit below the Nyquist frequency ``fs / 2``, or
        an argument is out of range.
    """
    if not fs > 0:
        raise ValueError(f"fs={fs}: expected a positive sampling rate in Hz")
    if not 0 < low_hz < high_hz:
        raise ValueError(f"band low_hz={low_hz}, high_hz={high_hz}: expected 0 < low_hz < high_hz")
    if high_hz >= fs / 2:
        raise ValueError(
            f"band {low_hz:g}-{high_hz:g} Hz at fs={fs:g} Hz: expected high_hz below the "
            f"Nyquist frequency fs/2 = {fs / 2:g} Hz"
        )
    if int(order) != order or order < 1:
        raise ValueError(f"order={order}: expected a positive integer")
    return scipy.signal.butter(int(order), [low_hz, high_hz], btype="band", fs=fs, output="sos")


def notch_sos(fs: float, notch_hz: float, q: float = 30.0) -> np.ndarray:
    """Second-order sections of a mains notch at ``notch_hz`` and each harmonic below ``fs / 2``.

    One ``scipy.signal.iirnotch`` per harmonic ``k * notch_hz`` (``k = 1, 2, ...``;
    -3 dB width ``k * notch_hz / q``, so every harmonic's notch has the same ``q``),
    as one second-order section each.

    Parameters
    ----------
    fs : float
        Sampling rate in Hz.
    notch_hz : float
        Mains frequency (50 or 60 Hz), below ``fs / 2``.
    q : float
        Quality factor of each notch.

    Returns
    -------
    ndarray, shape (n_harmonics, 6)

    Raises
    ------
    ValueError
        If ``notch_hz`` is not in ``(0, fs / 2)`` or ``q`` is not positive.
    """
    if not 0 < notch_hz < fs / 2:
        raise ValueError(
            f"notch_hz={notch_hz} at fs={fs:g} Hz: expected a mains frequency between 0 and "
            f"the Nyquist frequency fs/2 = {fs / 2:g} Hz"
        )
    if not q > 0:
        raise ValueError(f"notch_q={q}: expected a positive quality factor")
    sections = []
    for k in range(1, int(np.ceil(fs / 2 / notch_hz))):
        f0 = k * notch_hz
        if f0 >= fs / 2:
            break
        b, a = scipy.signal.iirnotch(f0, q, fs=fs)
        sections.append(np.concatenate([b, a]))
    return np.asarray(sections, dtype=np.float64)


def filter_sos(
    fs: float,
    low_hz: float = 10.0,
    high_hz: float = 500.0,
    order: int = 4,
    notch_hz: float | None = None,
    notch_q: float = 30.0,
) -> np.ndarray:
    """The band-pass's sections followed by the notches' (none when ``notch_hz`` is None)."""
    sos = bandpass_sos(fs, low_hz, high_hz, order)
    if notch_hz is None:
        return sos
    return np.concatenate([sos, notch_sos(fs, notch_hz, notch_q)])


def bandpass(
    x: np.ndarray,
    fs: float,
    *,
    low_hz: float = 10.0,
    high_hz: float = 500.0,
    order: int = 4,
    notch_hz: float | None = None,
    notch_q: float = 30.0,
    crop_samples: int = 0,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Zero-phase band-pass (and mains notch) along the time axis, then crop both ends.

    Parameters
    ----------
    x : ndarray, shape (..., n_times, rows, cols)
        Signal with time third from last, e.g. segments ``(n_segments,
        n_grids, n_times, 8, 8)`` or a chunk ``(n_grids, n_times, 8, 8)`` (any grid:
        the last two axes are the electrodes).
    fs : float
        Sampling rate in Hz.
    low_hz, high_hz, order
        See :func:`bandpass_sos`.
    notch_hz, notch_q : float
        Mains notch and its harmonics (:func:`notch_sos`), in the same zero-phase
        pass; None (the default) for none.
    crop_samples : int
        Samples dropped from each end after filtering (the context loaded
        around each segment so the filter's edge transients fall outside it).
        ``sosfiltfilt`` itself extends each end by odd reflection of
        ``3 * (2 * len(sos) + 1)`` samples.
    out : ndarray of float32, shape (..., n_times - 2 * crop_samples, rows, cols), optional
        C-contiguous array to write into (e.g. rows of a preallocated
        output), not overlapping ``x``.

    Returns
    -------
    ndarray of float32, shape (..., n_times - 2 * crop_samples, rows, cols)
        C-contiguous; ``out`` if given.
    """
    x = np.asarray(x)
    if x.ndim < 3:
        raise ValueError(f"x: expected shape (..., n_times, rows, cols), got {x.shape}")
    n_times, grid = x.shape[-3], tuple(x.shape[-2:])  # any electrode array (rows, cols)
    n_el = grid[0] * grid[1]
    if not (0 <= crop_samples and 2 * crop_samples < n_times):
        raise ValueError(
            f"crop_samples={crop_samples}: expected 0 <= 2*crop_samples < n_times={n_times}"
        )
    sos = filter_sos(fs, low_hz, high_hz, order, notch_hz, notch_q)
    lead = x.shape[:-3]
    n_out = n_times - 2 * crop_samples
    if out is None:
        out = np.empty((*lead, n_out, *grid), dtype=np.float32)
    elif out.shape != (*lead, n_out, *grid) or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(
            f"out: expected a C-contiguous float32 array of shape {(*lead, n_out, *grid)}, got "
            f"{out.dtype} {out.shape}{'' if out.flags.c_contiguous else ' (not C-contiguous)'}"
        )
    flat = x.reshape(-1, n_times, n_el)  # (..., n_times, rows, cols) -> (n_lead, n_times, n_el)
    flat_out = out.reshape(-1, n_out, n_el)  # a view of out
    step = max(1, _BLOCK_VALUES // (n_times * n_el))
    for i in range(0, flat.shape[0], step):
        # Time last and contiguous: sosfiltfilt runs its C loop along the last axis.
        block = np.ascontiguousarray(flat[i : i + step].transpose(0, 2, 1), dtype=np.float64)
        filtered = scipy.signal.sosfiltfilt(sos, block, axis=-1)
        flat_out[i : i + step] = filtered[:, :, crop_samples : n_times - crop_samples].transpose(
            0, 2, 1
        )
    return out


def _channel_axes(x: np.ndarray) -> tuple[int, ...]:
    """Axes reduced over for per-channel statistics of ``(..., n_grids, n_times, rows, cols)``."""
    if x.ndim < 4:
        raise ValueError(f"x: expected shape (..., n_grids, n_times, rows, cols), got {x.shape}")
    return (*range(x.ndim - 4), x.ndim - 3)


def _squared_deviation(block: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``(block - centre) ** 2`` in float64, squared in place: one temporary, not two."""
    deviation = block - centre
    return np.square(deviation, out=deviation)


def fit_zscore(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and standard deviation (ddof 0) over everything but grid and electrode.

    Accumulated in float64, a block of segments at a time, so no full-size
    float64 copy is made. A flat channel (std below 1e-12, e.g. a dead
    electrode) gets std 1 and a warning, so it stays at zero after z-scoring
    instead of becoming NaN.

    Parameters
    ----------
    x : ndarray, shape (..., n_grids, n_times, rows, cols)

    Returns
    -------
    mean, std : ndarray of float32, shape (n_grids, rows, cols)
    """
    x = np.asarray(x)
    axes = _channel_axes(x)
    count = x.size // (x.shape[-4] * x.shape[-2] * x.shape[-1])
    if count == 0:
        raise ValueError(f"x: no samples to fit z-score statistics on (shape {x.shape})")
    blocks = [x] if x.ndim == 4 else [x[i : i + 16] for i in range(0, x.shape[0], 16)]
    mean = sum(np.sum(b, axis=axes, dtype=np.float64) for b in blocks) / count
    # Two passes: the sum of squared deviations is exact where E[x^2]-E[x]^2 is not.
    centre = np.expand_dims(mean, -3)  # (n_grids, rows, cols) -> (n_grids, 1, rows, cols)
    var = sum(np.sum(_squared_deviation(b, centre), axis=axes) for b in blocks) / count
    std = np.sqrt(var)
    flat = std < _FLAT_STD
    if flat.any():
        where = [tuple(int(i) for i in idx) for idx in np.argwhere(flat)]
        warnings.warn(
            f"fit_zscore: {flat.sum()} flat channel(s) (grid, row, col) {where[:8]}: std set to 1",
            RuntimeWarning,
            stacklevel=2,
        )
        std = np.where(flat, 1.0, std)
    return mean.astype(np.float32), std.astype(np.float32)


def apply_zscore(
    x: np.ndarray, mean: np.ndarray, std: np.ndarray, *, out: np.ndarray | None = None
) -> np.ndarray:
    """``(x - mean) / std`` per channel.

    Parameters
    ----------
    x : ndarray, shape (..., n_grids, n_times, rows, cols)
    mean, std : ndarray, shape (n_grids, rows, cols)
        From :func:`fit_zscore`.
    out : ndarray of float32, optional
        Where to write (may be ``x`` itself to work in place).

    Returns
    -------
    ndarray of float32, shape of ``x``
    """
    _channel_axes(x)
    expected = (x.shape[-4], *x.shape[-2:])
    if mean.shape != expected or std.shape != mean.shape:
        raise ValueError(
            f"mean {mean.shape}, std {std.shape}: expected {expected} for x of shape {x.shape}"
        )
    centre = np.expand_dims(mean.astype(np.float32), -3)  # (n_grids, rows, cols) -> (n_grids, 1, rows, cols)
    scale = np.expand_dims(1.0 / std.astype(np.float32), -3)
    if out is None:
        out = np.empty(x.shape, dtype=np.float32)
    np.subtract(x, centre, out=out)
    np.multiply(out, scale, out=out)
    return out


def rectify(x: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """Absolute value (``out`` may be ``x`` to work in place)."""
    return np.abs(x, out=out)


@dataclass(frozen=True)
class PreparedSubject:
    """One subject's signals ready for windowing.

    Attributes
    ----------
    train, test : Segments
        Filtered, context cropped, z-scored with the training statistics and
        rectified (unless prepared with ``rectified=False``); ``emg`` float32 C-contiguous ``(n, n_grids, n_samples, 8,
        8)``; ``context_samples`` 0.
    mean, std : ndarray of float32, shape (n_grids, rows, cols)
        The z-score statistics, fitted on ``train`` (after filtering).
    low_hz, high_hz : float
        The pass band.
    order : int
        The Butterworth order.
    notch_hz, notch_q : float or None, float
        The mains notch (None: none), see :func:`notch_sos`.
    """

    train: Segments
    test: Segments
    mean: np.ndarray
    std: np.ndarray
    low_hz: float = 10.0
    high_hz: float = 500.0
    order: int = 4
    notch_hz: float | None = None
    notch_q: float = 30.0

    @property
    def filter_kwargs(self) -> FilterKwargs:
        """The filter's keyword arguments of :func:`bandpass`, to filter more data the same way."""
        return {"low_hz": self.low_hz, "high_hz": self.high_hz, "order": self.order,
                "notch_hz": self.notch_hz, "notch_q": self.notch_q}


def _repetitions(name: str, reps: Iterable[int]) -> tuple[int, ...]:
    reps = tuple(int(r) for r in reps)
    if len(set(reps)) != len(reps):
        raise ValueError(f"{name}={reps}: expected distinct repetitions")
    return reps


def _splits(
    train_repetitions: Iterable[int], test_repetitions: Iterable[int]
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The checked train and test repetitions: each distinct, the two disjoint."""
    train_reps = _repetitions("train_repetitions", train_repetitions)
    test_reps = _repetitions("test_repetitions", test_repetitions)
    if set(train_reps) & set(test_reps):
        raise ValueError(
            f"train_repetitions={train_reps} and test_repetitions={test_reps}: expected disjoint "
            "splits (shared repetitions would leak test data into the z-score statistics)"
        )
    return train_reps, test_reps


def _split_index(
    repetition: np.ndarray, train_reps: tuple[int, ...], test_reps: tuple[int, ...], subject: str
) -> tuple[np.ndarray, np.ndarray]:
    """Positions of the training and test segments, in file order; no training segment is an error."""
    train_idx = np.flatnonzero(np.isin(repetition, train_reps))
    test_idx = np.flatnonzero(np.isin(repetition, test_reps))
    if train_idx.size == 0:
        raise ValueError(
            f"train_repetitions={train_reps}: no segment of {subject} has these "
            f"repetitions (present: {sorted(set(repetition.tolist()))})"
        )
    return train_idx, test_idx


def _normalise_in_place(
    train_emg: np.ndarray, test_emg: np.ndarray, rectified: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Fit the z-score on the filtered training emg, then z-score (and rectify) both splits in place."""
    mean, std = fit_zscore(train_emg)
    for emg in (train_emg, test_emg):
        apply_zscore(emg, mean, std, out=emg)
        if rectified:
            rectify(emg, out=emg)
    return mean, std


def _filtered(segments: Segments, index: np.ndarray, fs: float, **band: Unpack[FilterKwargs]) -> np.ndarray:
    """Band-passed, context-cropped emg of ``segments[index]``, a block of segments at a time."""
    n_out = segments.labelled_samples
    grid = segments.emg.shape[-2:]
    out = np.empty((index.size, segments.n_grids, n_out, *grid), dtype=np.float32)
    step = max(1, _BLOCK_VALUES // (segments.n_grids * segments.n_samples * grid[0] * grid[1]))
    for i in range(0, index.size, step):
        rows = index[i : i + step]
        bandpass(
            segments.emg[rows],
            fs,
            crop_samples=segments.context_samples,
            out=out[i : i + rows.size],
            **band,
        )
    return out


def load_prepared_subject(
    path: str | Path,
    *,
    train_repetitions: Iterable[int] = (1, 3, 4),
    test_repetitions: Iterable[int] = (2, 5),
    duration_s: float = 1.2,
    context_s: float = 0.0,
    labels: Literal["adjusted", "cue"] = "adjusted",
    fs: float | None = None,
    subject: str | None = None,
    low_hz: float = 10.0,
    high_hz: float = 500.0,
    order: int = 4,
    chunk_segments: int = DEFAULT_CHUNK_SEGMENTS,
    rectified: bool = True,
    notch_hz: float | None = None,
    notch_q: float = 30.0,
    opener: Callable[..., Any] | None = None,
) -> PreparedSubject:
    """Band-pass, crop the context, z-score with training statistics, rectify: a subject file.

    Reads the segment table once, allocates the prepared train and test
    arrays, then reads ``chunk_segments`` segments at a time (in file order,
    so compressed chunks are decompressed once) and band-passes each into its
    rows of the output; the z-score is then fitted on the training output and
    applied, with the rectification, in place. Peak memory is the prepared
    arrays plus one chunk and the filter's scratch: the loaded segments (with
    context) never exist whole. The result equals, to the bit, preprocessing
    the whole loaded subject at once (``tests.reference.prepare_subject``,
    which the tests compare against): the same filter per channel and the same
    z-score arithmetic on an identical training array.

    Parameters
    ----------
    path : str or Path
        A subject file, see :func:`robustemg.data.load_subject`.
    train_repetitions, test_repetitions : iterable of int
        The paper's split: train on 1, 3, 4 and test on 2, 5. Must not
        overlap; a repetition absent from the file simply contributes no
        segments; ``test_repetitions`` may be empty. Segments of repetitions
        in neither split are never read (so not checked for NaN/Inf).
    duration_s, context_s, labels, fs, subject
        See :func:`robustemg.data.load_subject`.
    low_hz, high_hz, order
        The band-pass, see :func:`bandpass_sos`; checked against the file's
        sampling rate before any signal is read.
    chunk_segments : int
        Segments read and filtered at a time: a buffer of ``chunk_segments x
        n_grids x n_samples x 64`` float32 (about 1.8 MB per segment at 2048 Hz
        with 0.25 s context).
    rectified : bool
        As :func:`prepare_subject`.
    notch_hz, notch_q : float or None, float
        Mains notch with its harmonics in the same zero-phase filter (:func:`notch_sos`);
        None (the default) for none.
    opener : callable, optional
        Opens the file: called as :func:`robustemg.data.open_subject` is
        (``path`` and the keywords ``duration_s``, ``context_s``, ``labels``,
        ``fs``, ``subject``), it returns a reader of that interface whose
        ``table.geometry`` gives the array's shape; a data source's
        :meth:`robustemg.sources.Source.opener`. Default
        :func:`robustemg.data.open_subject` (the database's format and array).

    Returns
    -------
    PreparedSubject
        ``train``/``test`` carry the loader's ``fs``, ``subject`` and ``skipped``.

    Raises
    ------
    DatabaseError
        As :func:`robustemg.data.load_subject`.
    ValueError
        If the band does not fit below the file's ``fs / 2`` (naming fs and the
        band), the splits overlap, no segment has a training repetition, or
        ``chunk_segments`` is below 1; and as :func:`robustemg.data.load_subject`.

    Warns
    -----
    DatabaseWarning
        What was left out or padded, as :func:`robustemg.data.load_subject` warns.
    """
    train_reps, test_reps = _splits(train_repetitions, test_repetitions)
    if (
        isinstance(chunk_segments, bool)
        or int(chunk_segments) != chunk_segments
        or chunk_segments < 1
    ):
        raise ValueError(f"chunk_segments={chunk_segments}: expected a positive integer")
    chunk_segments = int(chunk_segments)
    band: FilterKwargs = {"low_hz": low_hz, "high_hz": high_hz, "order": order,
                          "notch_hz": notch_hz, "notch_q": notch_q}
    path = Path(path)
    with (opener or open_subject)(
        path, duration_s=duration_s, context_s=context_s, labels=labels, fs=fs, subject=subject
    ) as reader:
        table = reader.table
        geometry = table.geometry
        filter_sos(table.fs, low_hz, high_hz, order, notch_hz, notch_q)  # validate before reading signal
        train_idx, test_idx = _split_index(table.repetition, train_reps, test_reps, table.subject)
        n_out = table.n_samples - 2 * table.context_samples
        outputs = [
            np.empty((index.size, geometry.n_grids, n_out, *geometry.shape), dtype=np.float32)
            for index in (train_idx, test_idx)
        ]
        # For every segment: which output (0 train, 1 test, -1 neither) and its row there.
        split_of = np.full(table.n_segments, -1, dtype=np.int64)
        row_of = np.zeros(table.n_segments, dtype=np.int64)
        for k, index in enumerate((train_idx, test_idx)):
            split_of[index], row_of[index] = k, np.arange(index.size)
        wanted = np.flatnonzero(split_of >= 0)  # file order
        raw = np.empty(
            (min(chunk_segments, wanted.size), geometry.n_grids, table.n_samples, *geometry.shape),
            dtype=np.float32,
        )
        for start in range(0, wanted.size, chunk_segments):
            rows = wanted[start : start + chunk_segments]
            chunk = reader.read(rows, out=raw[: rows.size])
            # A run of consecutive segments of one split fills consecutive rows of
            # its output: filter each run straight into them (no second buffer).
            breaks = np.flatnonzero(np.diff(split_of[rows])) + 1
            for a, b in zip([0, *breaks.tolist()], [*breaks.tolist(), rows.size], strict=True):
                first_row = int(row_of[rows[a]])
                bandpass(
                    chunk[a:b],
                    table.fs,
                    crop_samples=table.context_samples,
                    out=outputs[split_of[rows[a]]][first_row : first_row + b - a],
                    **band,
                )
        del raw, chunk
    if table.skipped:
        warnings.warn(f"{path}: " + "; ".join(table.skipped), DatabaseWarning, stacklevel=2)
    train_emg, test_emg = outputs
    mean, std = _normalise_in_place(train_emg, test_emg, rectified)

    def split(index: np.ndarray, emg: np.ndarray) -> Segments:
        return Segments(
            emg=emg,
            gesture=table.gesture[index],
            repetition=table.repetition[index],
            fs=table.fs,
            subject=table.subject,
            context_samples=0,
            skipped=table.skipped,
            geometry=geometry,
        )

    return PreparedSubject(
        train=split(train_idx, train_emg),
        test=split(test_idx, test_emg),
        mean=mean,
        std=std,
        low_hz=float(low_hz),
        high_hz=float(high_hz),
        order=int(order),
        notch_hz=None if notch_hz is None else float(notch_hz),
        notch_q=float(notch_q),
    )
