"""Read subjects of the Malešević et al. 2021 HD-sEMG database into :class:`Segments`.

A subject file holds each grid's signals (``emg_<grid name>``; h5py shape
``(cols, rows, N)``, MATLAB ``[N, rows, cols]``: ``(8, 8, N)`` for the
database's two grids) and label vectors (``(1, N)``) for the whole session, several GB
of float64. The loader finds the labelled segments from the label vectors (a
few tens of MB), then reads only each segment's samples from the two signal
datasets, so its memory is about the returned arrays plus the label vectors.
:func:`open_subject` is the first half on its own: the segment table, then
:meth:`SubjectReader.read` for any subset of segments, so a caller can
process a subject a chunk at a time (``robustemg.preprocessing.prepare.load_prepared_subject``).

Both MATLAB v7.3 (HDF5, read with h5py) and v5 files (``scipy.io.loadmat``,
which reads the variables whole) are accepted; the format is read from the
file's first bytes, not from its extension.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypedDict, Unpack

import h5py
import numpy as np
import scipy.io

from .geometry import DATABASE_GEOMETRY, ArrayGeometry
from .matfile import mat_format
from .segments import GRID_NAMES, N_GESTURES, DatabaseError, Segments
from .windows import seconds_to_samples

__all__ = [
    "DATABASE_FS",
    "EMG_VARIABLES",
    "emg_variables",
    "check_subject_header",
    "LABEL_VARIABLES",
    "N_REPETITIONS",
    "DatabaseWarning",
    "LabelRuns",
    "SegmentTable",
    "SubjectReader",
    "label_runs",
    "load_database",
    "load_subject",
    "open_subject",
    "read_labels",
]

#: Sampling rate of the database (Hz), used when a file stores no ``fs`` variable.
DATABASE_FS = 2048.0
#: Repetitions per gesture in the database protocol (labels 1..5).
N_REPETITIONS = 5
#: Signal variables in grid order (grid 0 extensors, grid 1 flexors).
EMG_VARIABLES = tuple(f"emg_{name}" for name in GRID_NAMES)


def emg_variables(geometry: ArrayGeometry) -> tuple[str, ...]:
    """The signal variables of a file of ``geometry``, in grid order.

    ``emg_<grid name>`` for named grids (the database: :data:`EMG_VARIABLES`),
    else ``emg_grid1``, ``emg_grid2``, ...
    """
    names = geometry.grid_names or tuple(f"grid{g + 1}" for g in range(geometry.n_grids))
    return tuple(f"emg_{name}" for name in names)
#: Label vectors (class, repetition) for each ``labels=`` choice.
LABEL_VARIABLES = {
    "adjusted": ("adjusted_class", "adjusted_repetition"),
    "cue": ("class", "repetition"),
}
_FS_VARIABLE = "fs"
_SUBJECT_FILE = re.compile(r"^s(\d+)\.mat$")


class DatabaseWarning(UserWarning):
    """Something in a database file was left out or padded; see ``Segments.skipped``."""


@dataclass(frozen=True)
class LabelRuns:
    """Runs of constant, non-zero (class, repetition) labels, in file order.

    Attributes
    ----------
    label : ndarray of int64, shape (n_runs,)
        Class label as stored in the file, 1..65.
    repetition : ndarray of int64, shape (n_runs,)
        Repetition label, 1..5.
    start, stop : ndarray of int64, shape (n_runs,)
        First sample of the run and one past its last sample.
    """

    label: np.ndarray
    repetition: np.ndarray
    start: np.ndarray
    stop: np.ndarray


def label_runs(class_labels: np.ndarray, repetition_labels: np.ndarray) -> LabelRuns:
    """Find the movement segments: maximal runs of one non-zero (class, repetition).

    Parameters
    ----------
    class_labels, repetition_labels : ndarray of int, shape (n_samples,)
        Per-sample labels; class 0 is rest.

    Returns
    -------
    LabelRuns
        One entry per run of constant (class, repetition) with class > 0.
    """
    cls = np.asarray(class_labels, dtype=np.int64)
    rep = np.asarray(repetition_labels, dtype=np.int64)
    # One integer per (class, repetition) pair, 0 for rest: a run ends wherever it changes.
    code = np.where(cls > 0, cls * (N_REPETITIONS + 1) + rep, 0)
    edges = np.flatnonzero(np.diff(code)) + 1
    starts = np.concatenate(([0], edges))
    stops = np.concatenate((edges, [code.size]))
    moving = code[starts] > 0
    starts, stops = starts[moving], stops[moving]
    return LabelRuns(label=cls[starts], repetition=rep[starts], start=starts, stop=stops)


class _Source:
    """The variables of one open subject file, in one of the two formats."""

    path: Path
    #: ``(rows, cols)`` of every signal variable's grid.
    grid: tuple[int, int] = (8, 8)

    def close(self) -> None:  # pragma: no cover - overridden
        pass

    # What each format implements (_Hdf5Source, _V5Source).
    def names(self) -> list[str]:  # pragma: no cover - overridden
        raise NotImplementedError

    def emg_samples(self, name: str) -> int:  # pragma: no cover - overridden
        raise NotImplementedError

    def vector(self, name: str) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def read(self, name: str, start: int, stop: int) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def __enter__(self) -> _Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _error(self, name: str, expected: str) -> DatabaseError:
        return DatabaseError(f"{self.path}: variable '{name}': {expected}")


class _Hdf5Source(_Source):
    """MATLAB v7.3 file through h5py; signals are read segment by segment."""

    def __init__(self, path: Path, variables: tuple[str, ...], grid: tuple[int, int]) -> None:
        self.path = path
        self.grid = grid
        self._variables = variables
        try:
            self.file = h5py.File(path, "r")
        except OSError as err:
            raise DatabaseError(
                f"{path}: not a readable HDF5 (MATLAB v7.3) file, truncated or corrupt: {err}"
            ) from err
        self._chunk_cache()

    def _chunk_cache(self) -> None:
        # Compressed, chunked datasets (MATLAB's default) decompress whole chunks;
        # a cache that holds one chunk of each grid spares re-decompressing a
        # chunk shared by consecutive segments. Contiguous files need none.
        chunk_bytes = 0
        for name in self._variables:
            obj = self.file.get(name)
            if isinstance(obj, h5py.Dataset) and obj.chunks is not None:
                chunk_bytes += int(np.prod(obj.chunks)) * obj.dtype.itemsize
        if chunk_bytes > 1 << 20:
            self.file.close()
            nbytes = min(2 * chunk_bytes, 256 << 20)
            self.file = h5py.File(self.path, "r", rdcc_nbytes=nbytes, rdcc_nslots=10007)

    def close(self) -> None:
        self.file.close()

    def names(self) -> list[str]:
        return list(self.file.keys())

    def _dataset(self, name: str) -> h5py.Dataset:
        obj = self.file.get(name)
        if obj is None:
            raise self._error(
                name, f"missing; expected a dataset; the file holds {sorted(self.file)}"
            )
        if not isinstance(obj, h5py.Dataset) or obj.dtype.kind not in "fiu":
            raise self._error(name, f"expected a real numeric dataset, found {obj!r}")
        return obj

    def emg_samples(self, name: str) -> int:
        shape = self._dataset(name).shape
        rows, cols = self.grid
        if len(shape) != 3 or shape[:2] != (cols, rows):
            raise self._error(
                name, f"expected h5py shape ({cols}, {rows}, n_samples) (MATLAB [N, {rows}, {cols}]), "
                f"got {shape}"
            )
        return shape[2]

    def vector(self, name: str) -> np.ndarray:
        ds = self._dataset(name)
        if ds.ndim != 2 or 1 not in ds.shape:
            raise self._error(name, f"expected h5py shape (1, n_samples), got {ds.shape}")
        try:
            return np.asarray(ds[()], dtype=np.float64).reshape(-1)  # (1, N) -> (N,)
        except OSError as err:
            raise self._error(name, f"unreadable ({err})") from err

    def read(self, name: str, start: int, stop: int) -> np.ndarray:
        """Samples ``start:stop`` as float32 ``(stop - start, rows, cols)`` indexed ``[t, r, c]``."""
        ds = self.file[name]
        rows, cols = self.grid
        buf = np.empty((cols, rows, stop - start), dtype=np.float32)
        try:
            # One hyperslab read per segment and grid; HDF5 converts to float32
            # on the way, so no float64 copy of the segment is made.
            ds.read_direct(buf, np.s_[:, :, start:stop])
        except OSError as err:
            raise self._error(name, f"samples {start}:{stop} unreadable ({err})") from err
        # h5py [c, r, t] is MATLAB emg(t, r, c): electrode row r, column c at time t.
        return buf.transpose(2, 1, 0)


class _V5Source(_Source):
    """MATLAB v5 file through scipy.io.loadmat (variables are read whole)."""

    def __init__(self, path: Path, names: Iterable[str], grid: tuple[int, int]) -> None:
        self.path = path
        self.grid = grid
        try:
            present = {name for name, _, _ in scipy.io.whosmat(path)}
            wanted = [n for n in names if n in present]
            self.vars = scipy.io.loadmat(path, variable_names=wanted) if wanted else {}
        except Exception as err:  # loadmat raises many types on damaged files
            raise DatabaseError(
                f"{path}: not a readable MATLAB v5 file, truncated or corrupt: {err}"
            ) from err
        self._present = sorted(present)

    def names(self) -> list[str]:
        return self._present

    def _array(self, name: str) -> np.ndarray:
        if name not in self.vars:
            raise self._error(
                name, f"missing; expected a numeric array; the file holds {self._present}"
            )
        arr = self.vars[name]
        if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
            raise self._error(
                name,
                f"expected a real numeric array, found {type(arr).__name__} {getattr(arr, 'dtype', '')}",
            )
        return arr

    def emg_samples(self, name: str) -> int:
        shape = self._array(name).shape
        rows, cols = self.grid
        if len(shape) != 3 or shape[1:] != (rows, cols):
            raise self._error(name, f"expected MATLAB shape [n_samples, {rows}, {cols}], got {list(shape)}")
        return shape[0]

    def vector(self, name: str) -> np.ndarray:
        arr = self._array(name)
        if arr.ndim != 2 or 1 not in arr.shape:
            raise self._error(name, f"expected MATLAB shape [n_samples, 1], got {list(arr.shape)}")
        return arr.astype(np.float64).reshape(-1)  # (N, 1) -> (N,)

    def read(self, name: str, start: int, stop: int) -> np.ndarray:
        # MATLAB emg(t, r, c) arrives from loadmat as [t, r, c] already.
        return self.vars[name][start:stop].astype(np.float32)


def _open(
    path: Path, names: Iterable[str], geometry: ArrayGeometry = DATABASE_GEOMETRY
) -> _Source:
    if not path.exists():
        raise DatabaseError(f"{path}: file not found")
    if not path.is_file():
        raise DatabaseError(f"{path}: not a file")
    try:
        fmt = mat_format(path)
    except ValueError as err:
        raise DatabaseError(str(err)) from err
    if fmt == "hdf5":
        return _Hdf5Source(path, emg_variables(geometry), geometry.shape)
    return _V5Source(path, names, geometry.shape)


def _checked_labels(source: _Source, name: str, n_samples: int, max_label: int) -> np.ndarray:
    values = source.vector(name)
    if values.size != n_samples:
        raise source._error(
            name, f"expected {n_samples} samples (as many as the signals), got {values.size}"
        )
    if not np.isfinite(values).all():
        raise source._error(name, "expected finite labels, found NaN or Inf")
    if not np.array_equal(values, np.round(values)):
        raise source._error(name, "expected integer labels, found fractional values")
    lo, hi = values.min(initial=0), values.max(initial=0)
    if lo < 0 or hi > max_label:
        raise source._error(name, f"expected labels in 0..{max_label}, found {lo:g}..{hi:g}")
    return values.astype(np.int64)


def read_labels(
    path: str | Path, names: Iterable[str] | None = None, geometry: ArrayGeometry | None = None
) -> dict[str, np.ndarray]:
    """The per-sample label vectors of a subject file (for plots of the session timeline).

    Parameters
    ----------
    path : path-like
        A database file (MATLAB v7.3 or v5).
    names : iterable of str, optional
        Label variables to read; default every class and repetition vector of
        :data:`LABEL_VARIABLES`.
    geometry : ArrayGeometry, optional
        The file's array (default the database's).

    Returns
    -------
    dict of str -> ndarray of int64, shape (n_samples,)
        0 = rest. Checked like :func:`load_subject` checks them (finite integers in
        range, as many samples as the signals).
    """
    path = Path(path)
    wanted = list(names) if names is not None else [n for pair in LABEL_VARIABLES.values() for n in pair]
    geometry = geometry or DATABASE_GEOMETRY
    variables = emg_variables(geometry)
    with _open(path, [*variables, *wanted], geometry) as source:
        n_samples = source.emg_samples(variables[0])
        return {
            name: _checked_labels(
                source, name, n_samples, N_GESTURES if name.endswith("class") else N_REPETITIONS
            )
            for name in wanted
        }


def _file_fs(source: _Source, fs: float | None, default: float = DATABASE_FS) -> float:
    if _FS_VARIABLE not in source.names():
        return default if fs is None else float(fs)
    stored = source.vector(_FS_VARIABLE)
    if stored.size != 1 or not np.isfinite(stored[0]) or stored[0] <= 0:
        raise source._error(_FS_VARIABLE, f"expected one positive sampling rate, got {stored}")
    if fs is not None and not np.isclose(stored[0], fs):
        raise DatabaseError(
            f"{source.path}: fs={fs} was asked for but the file's '{_FS_VARIABLE}' is {stored[0]:g} Hz"
        )
    return float(stored[0])


def _select_runs(runs: LabelRuns, names: tuple[str, str]) -> tuple[np.ndarray, list[str]]:
    """Keep the first run of each (class, repetition); describe duplicates and missing pairs."""
    notes: list[str] = []
    pairs = list(zip(runs.label.tolist(), runs.repetition.tolist(), strict=True))
    first: dict[tuple[int, int], int] = {}
    for i, pair in enumerate(pairs):
        first.setdefault(pair, i)
    for pair, i in first.items():
        others = [j for j, p in enumerate(pairs) if p == pair and j != i]
        if others:
            where = ", ".join(f"{runs.start[j]}:{runs.stop[j]}" for j in [i, *others])
            notes.append(
                f"class {pair[0]} repetition {pair[1]}: {1 + len(others)} runs in "
                f"'{names[0]}' (samples {where}); kept the first"
            )
    # Expected pairs: every class up to the largest present times every
    # repetition up to the largest present (the database: 1..65 x 1..5).
    if pairs:
        n_cls, n_rep = max(runs.label), max(runs.repetition)
        for cls in range(1, n_cls + 1):
            for rep in range(1, n_rep + 1):
                if (cls, rep) not in first:
                    notes.append(
                        f"class {cls} repetition {rep}: missing from '{names[0]}'/'{names[1]}'"
                    )
    return np.array(sorted(first.values()), dtype=np.int64), notes


@dataclass(frozen=True)
class SegmentTable:
    """Where a subject file's labelled segments lie and what they are (no signal read).

    Attributes
    ----------
    gesture : ndarray of int64, shape (n_segments,)
        0-based gesture index (file label minus one), in file order.
    repetition : ndarray of int64, shape (n_segments,)
        1-based repetition number.
    first : ndarray of int64, shape (n_segments,)
        File sample of each segment's first sample, context included; negative
        where the context runs past the recording's start.
    n_samples : int
        Samples per segment, ``round(duration_s*fs) + 2*context_samples``.
    context_samples : int
        Samples of context on each side.
    fs : float
        Sampling rate in Hz.
    subject : str
        Identifier for :class:`Segments`.
    skipped : tuple of str
        The notes :func:`load_subject` warns about and stores in ``Segments.skipped``:
        duplicate runs, missing pairs, reflect-padded context.
    geometry : ArrayGeometry
        The file's array at ``fs`` (the database's unless the opener was told otherwise).
    """

    gesture: np.ndarray
    repetition: np.ndarray
    first: np.ndarray
    n_samples: int
    context_samples: int
    fs: float
    subject: str
    skipped: tuple[str, ...]
    geometry: ArrayGeometry = DATABASE_GEOMETRY

    @property
    def n_segments(self) -> int:
        return self.first.size


class SubjectReader:
    """An open subject file and its :class:`SegmentTable`; reads the EMG of any segments.

    Made by :func:`open_subject`. A context manager: leaving it closes the file.

    Attributes
    ----------
    path : Path
    table : SegmentTable
    n_file_samples : int
        Samples in the whole recording.
    """

    def __init__(self, source: _Source, table: SegmentTable, n_file_samples: int) -> None:
        self._source = source
        self.path = source.path
        self.table = table
        self.n_file_samples = n_file_samples

    def close(self) -> None:
        self._source.close()

    def __enter__(self) -> SubjectReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read(self, index: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
        """The EMG of segments ``table[index]``, context included, NaN/Inf checked.

        Each segment and grid is one sliced read; context past either end of
        the recording is filled by reflecting the segment about its edge
        (``numpy.pad(mode="reflect")``).

        Parameters
        ----------
        index : array-like of int, shape (n,)
            Positions in the table, in any order (file order reads compressed
            chunks once).
        out : ndarray of float32, shape (n, n_grids, n_samples, rows, cols), optional
            Where to write (e.g. a chunk buffer reused across calls).

        Returns
        -------
        ndarray of float32, shape (n, n_grids, n_samples, rows, cols)
            ``out`` if given.

        Raises
        ------
        DatabaseError
            If a returned segment holds NaN or Inf.
        ValueError
            If ``index`` is out of range or ``out`` has the wrong shape or dtype.
        """
        table = self.table
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        if index.size and not (0 <= index.min() and index.max() < table.n_segments):
            raise ValueError(
                f"index: expected positions in 0..{table.n_segments - 1}, got "
                f"{index.min()}..{index.max()}"
            )
        geometry = table.geometry
        shape = (index.size, geometry.n_grids, table.n_samples, *geometry.shape)
        if out is None:
            out = np.empty(shape, dtype=np.float32)
        elif out.shape != shape or out.dtype != np.float32:
            raise ValueError(f"out: expected float32 {shape}, got {out.dtype} {out.shape}")
        n_file = self.n_file_samples
        for k, i in enumerate(index.tolist()):
            lo = int(table.first[i])
            hi = lo + table.n_samples
            a, b = max(lo, 0), min(hi, n_file)
            for g, name in enumerate(emg_variables(geometry)):
                out[k, g, a - lo : b - lo] = self._source.read(name, a, b)
                if not np.isfinite(out[k, g, a - lo : b - lo]).all():
                    raise DatabaseError(
                        f"{self.path}: variable '{name}': NaN or Inf in the segment of class "
                        f"{table.gesture[i] + 1} repetition {table.repetition[i]} (samples "
                        f"{lo}:{hi}); expected finite samples"
                    )
            if lo < 0 or hi > n_file:
                pad = ((0, 0), (a - lo, hi - b), (0, 0), (0, 0))
                out[k] = np.pad(out[k, :, a - lo : b - lo], pad, mode="reflect")
        return out


def _check_load_arguments(labels: str, duration_s: float, context_s: float) -> None:
    if labels not in LABEL_VARIABLES:
        raise ValueError(f"labels={labels!r}: expected one of {sorted(LABEL_VARIABLES)}")
    if not duration_s > 0:
        raise ValueError(f"duration_s={duration_s}: expected a positive duration in seconds")
    if not context_s >= 0:
        raise ValueError(f"context_s={context_s}: expected a non-negative duration in seconds")


def _segment_table(
    source: _Source,
    *,
    duration_s: float,
    context_s: float,
    label_names: tuple[str, str],
    fs: float | None,
    subject: str,
    geometry: ArrayGeometry = DATABASE_GEOMETRY,
) -> tuple[SegmentTable, int]:
    """Check the file's variables, find its segments; the table and the recording's length."""
    path = source.path
    variables = emg_variables(geometry)
    lengths = [source.emg_samples(name) for name in variables]
    for name, length in zip(variables[1:], lengths[1:], strict=True):
        if length != lengths[0]:
            raise DatabaseError(
                f"{path}: '{variables[0]}' has {lengths[0]} samples but "
                f"'{name}' has {length}; expected equal lengths"
            )
    n_file = lengths[0]
    rate = _file_fs(source, fs, geometry.fs)
    cls = _checked_labels(source, label_names[0], n_file, N_GESTURES)
    rep = _checked_labels(source, label_names[1], n_file, N_REPETITIONS)
    unlabelled = (cls > 0) & (rep == 0)
    if unlabelled.any():
        first_bad = int(np.flatnonzero(unlabelled)[0])
        raise DatabaseError(
            f"{path}: variable '{label_names[1]}': expected a repetition 1..{N_REPETITIONS} "
            f"wherever '{label_names[0]}' > 0, found 0 at sample {first_bad}"
        )
    runs = label_runs(cls, rep)
    del cls, rep  # the label vectors are the largest temporaries; free them early
    if runs.start.size == 0:
        raise DatabaseError(f"{path}: variable '{label_names[0]}': no labelled movement (all zero)")
    keep, notes = _select_runs(runs, label_names)

    duration = seconds_to_samples(duration_s, rate)
    context = seconds_to_samples(context_s, rate)
    for i in keep:
        if runs.stop[i] - runs.start[i] < duration:
            raise DatabaseError(
                f"{path}: variable '{label_names[0]}': class {runs.label[i]} repetition "
                f"{runs.repetition[i]} runs {runs.stop[i] - runs.start[i]} samples "
                f"(samples {runs.start[i]}:{runs.stop[i]}); expected at least "
                f"duration_s={duration_s} s = {duration} samples at {rate:g} Hz"
            )
    first = runs.start[keep] - context
    n_samples = duration + 2 * context
    for i, lo in zip(keep, first.tolist(), strict=True):
        hi = lo + n_samples
        if lo < 0 or hi > n_file:
            side = "start" if lo < 0 else "end"
            notes.append(
                f"class {runs.label[i]} repetition {runs.repetition[i]}: context runs "
                f"{max(-lo, hi - n_file)} samples past the recording's {side}; reflect-padded"
            )
    table = SegmentTable(
        gesture=runs.label[keep] - 1,
        repetition=runs.repetition[keep],
        first=first,
        n_samples=n_samples,
        context_samples=context,
        fs=rate,
        subject=subject,
        skipped=tuple(notes),
        geometry=geometry.with_fs(rate),
    )
    return table, n_file


def open_subject(
    path: str | os.PathLike[str],
    *,
    duration_s: float = 1.2,
    context_s: float = 0.0,
    labels: Literal["adjusted", "cue"] = "adjusted",
    fs: float | None = None,
    subject: str | None = None,
    geometry: ArrayGeometry | None = None,
) -> SubjectReader:
    """Open a subject file and find its segments, reading no signal yet.

    The segment-finding half of :func:`load_subject` (same arguments, same
    checks and notes); :meth:`SubjectReader.read` then reads the EMG of any
    subset of segments, so a caller can process a subject a chunk at a time.
    The caller warns about ``table.skipped`` (as :func:`load_subject` does).

    Returns
    -------
    SubjectReader
        Open; use it in a ``with`` block.

    Raises
    ------
    DatabaseError, ValueError
        As :func:`load_subject`, except NaN/Inf, which :meth:`SubjectReader.read`
        finds in the segments it reads.
    """
    _check_load_arguments(labels, duration_s, context_s)
    path = Path(path)
    geometry = geometry or DATABASE_GEOMETRY
    label_names = LABEL_VARIABLES[labels]
    source = _open(path, [*emg_variables(geometry), *label_names, _FS_VARIABLE], geometry)
    try:
        table, n_file = _segment_table(
            source,
            duration_s=duration_s,
            context_s=context_s,
            label_names=label_names,
            fs=fs,
            subject=path.stem if subject is None else subject,
            geometry=geometry,
        )
    except BaseException:
        source.close()
        raise
    return SubjectReader(source, table, n_file)


def load_subject(
    path: str | os.PathLike[str],
    *,
    duration_s: float = 1.2,
    context_s: float = 0.0,
    labels: Literal["adjusted", "cue"] = "adjusted",
    fs: float | None = None,
    subject: str | None = None,
    geometry: ArrayGeometry | None = None,
) -> Segments:
    """Load one subject's labelled movement segments.

    Each segment starts at the first sample of a run of constant non-zero
    (class, repetition) labels and is ``round(duration_s * fs)`` samples long,
    plus ``round(context_s * fs)`` samples of context on each side for
    zero-phase filtering. Where the context would run past the start or end of
    the recording, the missing samples are filled by reflecting the segment
    about its edge (``numpy.pad(mode="reflect")``), noted in ``skipped`` and
    warned about. A (class, repetition) pair that occurs twice keeps its first
    run; pairs missing from the file are noted; both issue a
    :class:`DatabaseWarning`.

    Parameters
    ----------
    path : str or path-like
        ``sN.mat``, MATLAB v7.3 (HDF5) or v5; the format is read from the file.
    duration_s : float
        Labelled length of each segment (the paper's 1.2 s transient window).
    context_s : float
        Extra samples on each side, kept as ``Segments.context_samples``.
    labels : {"adjusted", "cue"}
        ``"adjusted"`` uses ``adjusted_class``/``adjusted_repetition`` (labels
        realigned to the EMG), ``"cue"`` uses ``class``/``repetition``.
    fs : float, optional
        Sampling rate in Hz. By default the file's ``fs`` variable if it has
        one, else the database's 2048 Hz; a value that contradicts the file's
        ``fs`` is an error.
    subject : str, optional
        Identifier stored in the result; defaults to the file name's stem.
    geometry : ArrayGeometry, optional
        The file's array (its grids' variables ``emg_<grid name>`` and their
        shape); default the database's, :data:`robustemg.data.geometry.DATABASE_GEOMETRY`.
        Its ``fs`` is the default where the file stores none.

    Returns
    -------
    Segments
        ``emg`` float32 ``(n_segments, n_grids, n_samples, rows, cols)`` (the
        database: ``(n_segments, 2, n_samples, 8, 8)``) in file order with
        ``n_samples = round(duration_s*fs) + 2*round(context_s*fs)``; grid 0
        extensors, element ``[r, c]`` is MATLAB ``emg(:, r, c)``; ``geometry``
        the file's array at the file's fs.

    Raises
    ------
    DatabaseError
        For a missing file, a file that is not MAT, a truncated or corrupt
        file, a missing variable, a wrong shape or length, labels that are not
        integers in range, NaN/Inf in a returned segment, a run shorter than
        ``duration_s`` or a file with no labelled run. Nothing is returned then.
    ValueError
        For a bad argument (``labels``, negative or zero durations).

    See Also
    --------
    open_subject : the same segments, read a subset at a time.
    """
    path = Path(path)
    with open_subject(
        path, duration_s=duration_s, context_s=context_s, labels=labels, fs=fs, subject=subject,
        geometry=geometry,
    ) as reader:
        emg = reader.read(np.arange(reader.table.n_segments))
    table = reader.table
    if table.skipped:
        warnings.warn(f"{path}: " + "; ".join(table.skipped), DatabaseWarning, stacklevel=2)
    return Segments(
        emg=emg,
        gesture=table.gesture,
        repetition=table.repetition,
        fs=table.fs,
        subject=table.subject,
        context_samples=table.context_samples,
        skipped=table.skipped,
        geometry=table.geometry,
    )


def subject_files(folder: str | Path) -> dict[int, Path]:
    """The ``sN.mat`` files in ``folder`` by subject number."""
    folder = Path(folder)
    found = {}
    for entry in folder.iterdir():
        match = _SUBJECT_FILE.match(entry.name)
        if match and entry.is_file():
            found[int(match.group(1))] = entry
    return dict(sorted(found.items()))


class _LoadKwargs(TypedDict, total=False):
    """The keyword arguments :func:`load_database` passes on to :func:`load_subject`."""

    duration_s: float
    context_s: float
    labels: Literal["adjusted", "cue"]
    fs: float | None
    geometry: ArrayGeometry | None


def load_database(
    folder: str | Path,
    *,
    subjects: Iterable[int] | None = None,
    exclude: Iterable[int] = (5,),
    **load_kwargs: Unpack[_LoadKwargs],
) -> dict[int, Segments]:
    """Load several subjects of the database.

    Parameters
    ----------
    folder : str or Path
        Folder holding ``s1.mat`` .. ``s20.mat``.
    subjects : iterable of int, optional
        Subject numbers to load; default every ``sN.mat`` in the folder.
    exclude : iterable of int
        Subjects left out even when listed in ``subjects`` (subject 5 of the
        database is corrupt); pass ``()`` to load them.
    **load_kwargs
        Passed to :func:`load_subject` (``duration_s``, ``context_s``, ``labels``, ``fs``).

    Returns
    -------
    dict of int to Segments
        In increasing subject order.

    Raises
    ------
    DatabaseError
        If the folder does not exist, holds no subject file, or a requested
        subject's file is missing (checked for every subject before any is loaded).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DatabaseError(f"{folder}: database folder not found")
    files = subject_files(folder)
    excluded = {int(s) for s in exclude}
    if subjects is None:
        wanted = [s for s in files if s not in excluded]
        if not wanted:
            raise DatabaseError(
                f"{folder}: no subject files s<N>.mat (excluding {sorted(excluded)})"
            )
    else:
        wanted = sorted({int(s) for s in subjects} - excluded)
        missing = [s for s in wanted if s not in files]
        if missing:
            expected = ", ".join(str(folder / f"s{s}.mat") for s in missing)
            raise DatabaseError(
                f"{expected}: file not found for requested subject(s) {missing}; "
                f"{folder} holds subjects {sorted(files)}"
            )
    return {s: load_subject(files[s], subject=f"s{s}", **load_kwargs) for s in wanted}


def _header_variables(path: Path) -> dict[str, tuple[int, ...]]:
    """Variable name -> shape, read from the file's header (h5py metadata or ``whosmat``)."""
    if mat_format(path) == "hdf5":
        with h5py.File(path, "r") as fh:
            return {name: tuple(obj.shape) for name, obj in fh.items() if isinstance(obj, h5py.Dataset)}
    return {name: tuple(shape) for name, shape, _ in scipy.io.whosmat(path)}


def check_subject_header(
    path: str | Path, labels: str = "adjusted", geometry: ArrayGeometry | None = None
) -> str | None:
    """Why a subject file cannot be read, or None if its header is sound.

    Checks that the file exists, is a MAT file (v5 or v7.3/HDF5) whose header
    opens, and holds every grid's EMG (``rows x cols x samples``, the
    database: 8 x 8 x samples) and the label vectors. No sample is read.

    Parameters
    ----------
    path : path-like
    labels : {"adjusted", "cue"}
    geometry : ArrayGeometry, optional
        The array the file should hold; default the database's.
    """
    geometry = geometry or DATABASE_GEOMETRY
    path = Path(path)
    if not path.exists():
        return "file not found"
    if not path.is_file():
        return "not a file"
    try:
        variables = _header_variables(path)
    except Exception as err:  # h5py, scipy and the format sniffer raise unrelated types
        return f"unreadable header ({str(err).removeprefix(f'{path}: ')})"
    grids = emg_variables(geometry)
    needed = [*grids, *LABEL_VARIABLES[labels]]
    absent = [name for name in needed if name not in variables]
    if absent:
        return f"missing variable(s) {absent}; the file holds {sorted(variables)}"
    want = sorted(geometry.shape)
    for name in grids:
        if sorted(variables[name])[:2] != want or len(variables[name]) != 3:
            return (
                f"variable '{name}' has shape {list(variables[name])}; expected "
                f"{geometry.rows} x {geometry.cols} x samples"
            )
    return None
