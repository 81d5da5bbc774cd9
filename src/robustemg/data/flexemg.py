"""Read the FlexEMG recordings (Moin et al., ISCAS 2018; repository a-moin/flexemg).

The upstream layout (the folder :func:`robustemg.data.fetch.fetch_flexemg` writes)::

    <root>/arraymap.mat                       arraymap: 16x4, the channel at each position
    <root>/data/001-Session1Train/001-001.mat one trial: raw (28000, 96) uint16, p (struct)
    ...

A trial (``scipy.io.loadmat``) holds ``raw``, 96 columns of ADC counts at 1 kHz of
which columns 1-64 are the electrodes (65-96 unused), and ``p``: ``lsbmV`` (mV per
count), ``labelnames`` (Fist, Raise, Lower, Open), ``sequence`` (the order of the
four gestures in this trial, indices into ``labelnames``), ``numlabels``, ``reps``,
``timegest`` and ``timerest`` (samples). A trial is ``timerest`` samples of rest,
then the gestures of ``sequence``, ``timegest`` samples each, then rest
(upstream ``genlabels.m``: gesture ``j`` of repetition ``i`` spans MATLAB samples
``timerest + (i-1)*(numlabels*timegest + timerest) + (j-1)*timegest + (1..timegest)``).

Segmentation (the paper's 1.2 s transient window does not fit 5 s held gestures):
every gesture span and the trial's leading rest, minus ``trim_s`` (0.5 s) at both
ends, so each trial gives one segment per gesture and one of rest, all
``timegest - 2 trim`` samples long (4 s). The trim keeps the transitions (the
subject moving between postures, upstream's ``twidth``) out of every class and
leaves room inside the trial for the filter's context (``context_s`` must not
exceed ``trim_s``, so no context is ever padded). docs/flexemg.md gives the
splits built on it.

Channels are placed on the grid by ``arraymap``: grid element ``[r, c]`` is raw
column ``arraymap[r, c]`` (1-based), so a segment is ``(n_samples, 16, 4)`` in mV.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.io

from .segments import DatabaseError
from .windows import seconds_to_samples

__all__ = [
    "ARRAYMAP_FILE",
    "FLEXEMG_COLS",
    "FLEXEMG_FS",
    "FLEXEMG_ROWS",
    "GESTURE_NAMES",
    "N_ELECTRODES",
    "REST_NAME",
    "SESSIONS",
    "SUBJECTS",
    "FlexSession",
    "FlexTrial",
    "class_names",
    "gesture_spans",
    "read_arraymap",
    "read_session",
    "read_trial",
    "session_folder",
    "trial_files",
]

#: Sampling rate of the recordings (Hz); upstream states 1 kHz, the files store none.
FLEXEMG_FS = 1000.0
#: The array: one flexible grid of 16 rows x 4 columns, monopolar (one reference).
FLEXEMG_ROWS, FLEXEMG_COLS = 16, 4
#: Electrode channels: raw columns 1..64 (65..96 are unused and zero).
N_ELECTRODES = FLEXEMG_ROWS * FLEXEMG_COLS
#: Subjects of the upstream dataset.
SUBJECTS = (1, 2, 3)
#: Each session's folders: sessions 1 and 3 have training and test trials, session 2 test only.
SESSIONS: dict[int, tuple[str, ...]] = {1: ("train", "test"), 2: ("test",), 3: ("train", "test")}
#: The gestures in ``p.labelnames`` order (checked against every trial).
GESTURE_NAMES = ("Fist", "Raise", "Lower", "Open")
#: The class of the trial's leading rest (class 0 when rest is a class).
REST_NAME = "Rest"
#: The array map beside ``data/``.
ARRAYMAP_FILE = "arraymap.mat"
_TRIAL_FILE = re.compile(r"^(\d{3})-(\d{3})\.mat$")


def class_names(include_rest: bool = True) -> tuple[str, ...]:
    """Names of the classes in index order: Rest (0, when included), Fist, Raise, Lower, Open."""
    return ((REST_NAME,) if include_rest else ()) + GESTURE_NAMES


def session_folder(root: str | Path, subject: int, session: int, split: str) -> Path:
    """``<root>/data/<SSS>-Session<K><Train|Test>``.

    Raises
    ------
    ValueError
        For a subject, session or split the dataset does not have.
    """
    if subject not in SUBJECTS:
        raise ValueError(f"subject={subject}: FlexEMG has subjects {list(SUBJECTS)}")
    if session not in SESSIONS:
        raise ValueError(f"session={session}: FlexEMG has sessions {list(SESSIONS)}")
    if split not in SESSIONS[session]:
        raise ValueError(
            f"session {session} split {split!r}: FlexEMG session {session} has {list(SESSIONS[session])}"
        )
    return Path(root) / "data" / f"{subject:03d}-Session{session}{split.capitalize()}"


def trial_files(folder: str | Path) -> dict[int, Path]:
    """The trial files ``SSS-NNN.mat`` of a session folder by trial number NNN.

    Raises
    ------
    DatabaseError
        If the folder is missing or holds no trial file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DatabaseError(
            f"{folder}: FlexEMG session folder not found (fetch it: python -m robustemg data fetch flexemg)"
        )
    found = {}
    for entry in folder.iterdir():
        match = _TRIAL_FILE.match(entry.name)
        if match and entry.is_file():
            found[int(match.group(2))] = entry
    if not found:
        raise DatabaseError(f"{folder}: no trial files SSS-NNN.mat")
    return dict(sorted(found.items()))


def read_arraymap(path: str | Path) -> np.ndarray:
    """The channel (1-based raw column) at each position of the array.

    Returns
    -------
    ndarray of int64, shape (16, 4)
        A permutation of 1..64.

    Raises
    ------
    DatabaseError
        If the file is missing or unreadable, or ``arraymap`` is not a 16x4 permutation of 1..64.
    """
    path = Path(path)
    if not path.is_file():
        raise DatabaseError(f"{path}: FlexEMG array map not found")
    try:
        arraymap = scipy.io.loadmat(path, variable_names=["arraymap"]).get("arraymap")
    except Exception as err:  # loadmat raises many types on damaged files
        raise DatabaseError(f"{path}: not a readable MATLAB file: {err}") from err
    if arraymap is None:
        raise DatabaseError(f"{path}: variable 'arraymap': missing")
    arraymap = np.asarray(arraymap)
    if arraymap.shape != (FLEXEMG_ROWS, FLEXEMG_COLS) or sorted(arraymap.ravel().tolist()) != list(
        range(1, N_ELECTRODES + 1)
    ):
        raise DatabaseError(
            f"{path}: variable 'arraymap': expected a {FLEXEMG_ROWS}x{FLEXEMG_COLS} permutation of "
            f"1..{N_ELECTRODES}, got shape {arraymap.shape}"
        )
    return arraymap.astype(np.int64)


@dataclass(frozen=True)
class FlexTrial:
    """One trial file, its channels placed on the array, in mV.

    Attributes
    ----------
    emg : ndarray of float32, shape (n_samples, 16, 4)
        ``raw[:, arraymap[r, c] - 1] * p.lsbmV`` at ``[t, r, c]``.
    sequence : tuple of int
        ``p.sequence``: the 1-based ``labelnames`` index of each gesture in trial order.
    spans : ndarray of int64, shape (n_spans, 3)
        ``(gesture, start, stop)`` per gesture span, 0-based samples ``start:stop``,
        ``gesture`` the 1-based ``labelnames`` index (upstream ``genlabels.m``).
    timerest, timegest : int
        Samples of the leading rest and of each gesture.
    lsb_mv : float
        ``p.lsbmV``.
    path : Path
    """

    emg: np.ndarray
    sequence: tuple[int, ...]
    spans: np.ndarray
    timerest: int
    timegest: int
    lsb_mv: float
    path: Path


def _field(p: object, name: str, path: Path) -> np.ndarray:
    try:
        value = p[name][0, 0]  # type: ignore[index]
    except (ValueError, KeyError, IndexError, TypeError):
        raise DatabaseError(f"{path}: variable 'p': field '{name}' missing") from None
    return np.asarray(value)


def _scalar(p: object, name: str, path: Path) -> float:
    value = _field(p, name, path)
    if value.size != 1 or value.dtype.kind not in "fiu":
        raise DatabaseError(f"{path}: variable 'p.{name}': expected one number, got {value!r}")
    return float(value.ravel()[0])


def gesture_spans(
    sequence: Iterable[int], *, timerest: int, timegest: int, reps: int = 1
) -> np.ndarray:
    """The gesture spans of a trial, as upstream ``genlabels.m`` labels them.

    Repetition ``i`` (1-based) starts at ``timerest + (i-1)*(n*timegest + timerest)``
    (``n`` gestures); its gesture ``j`` covers the ``timegest`` samples after
    ``start + (j-1)*timegest`` (MATLAB ``(1:timegest) + (j-1)*timegest + start``,
    0-based ``start + (j-1)*timegest + (0..timegest-1)``).

    Returns
    -------
    ndarray of int64, shape (reps * n, 3)
        ``(gesture, start, stop)``: 1-based gesture, 0-based ``start:stop``.
    """
    sequence = [int(g) for g in sequence]
    rows = []
    for i in range(reps):
        start = timerest + i * (len(sequence) * timegest + timerest)
        for j, gesture in enumerate(sequence):
            lo = start + j * timegest
            rows.append((gesture, lo, lo + timegest))
    return np.array(rows, dtype=np.int64).reshape(-1, 3)


def read_trial(path: str | Path, arraymap: np.ndarray) -> FlexTrial:
    """Read one trial file: channels placed by ``arraymap``, scaled to mV, spans from ``p``.

    Parameters
    ----------
    path : path-like
        ``SSS-NNN.mat``.
    arraymap : ndarray of int, shape (16, 4)
        From :func:`read_arraymap`.

    Raises
    ------
    DatabaseError
        Naming the file and the variable: a missing or unreadable file, ``raw``
        not (n, >=64) numeric, ``p`` without its fields, gesture names other than
        :data:`GESTURE_NAMES`, a ``sequence`` that is not a permutation of 1..4,
        or spans that run past the recording.
    """
    path = Path(path)
    if not path.is_file():
        raise DatabaseError(f"{path}: FlexEMG trial file not found")
    try:
        mat = scipy.io.loadmat(path, variable_names=["raw", "p"])
    except Exception as err:  # loadmat raises many types on damaged files
        raise DatabaseError(f"{path}: not a readable MATLAB v5 file, truncated or corrupt: {err}") from err
    for name in ("raw", "p"):
        if name not in mat:
            raise DatabaseError(f"{path}: variable '{name}': missing; the file holds {sorted(k for k in mat if not k.startswith('__'))}")
    raw, p = mat["raw"], mat["p"]
    if raw.ndim != 2 or raw.shape[1] < N_ELECTRODES or raw.dtype.kind not in "fiu":
        raise DatabaseError(
            f"{path}: variable 'raw': expected numeric (n_samples, >= {N_ELECTRODES}), got {raw.dtype} {raw.shape}"
        )
    names = tuple(str(np.asarray(n).ravel()[0]) for n in _field(p, "labelnames", path).ravel())
    if names != GESTURE_NAMES:
        raise DatabaseError(f"{path}: variable 'p.labelnames': expected {list(GESTURE_NAMES)}, got {list(names)}")
    sequence = tuple(int(g) for g in _field(p, "sequence", path).ravel())
    if sorted(sequence) != list(range(1, len(GESTURE_NAMES) + 1)):
        raise DatabaseError(f"{path}: variable 'p.sequence': expected a permutation of 1..4, got {list(sequence)}")
    timerest, timegest = int(_scalar(p, "timerest", path)), int(_scalar(p, "timegest", path))
    reps = int(_scalar(p, "reps", path))
    lsb = _scalar(p, "lsbmV", path)
    spans = gesture_spans(sequence, timerest=timerest, timegest=timegest, reps=reps)
    if spans[:, 2].max() > raw.shape[0]:
        raise DatabaseError(
            f"{path}: variable 'raw': {raw.shape[0]} samples, but p.timerest={timerest}, "
            f"p.timegest={timegest}, p.reps={reps} put gestures up to sample {spans[:, 2].max()}"
        )
    # Grid element [r, c] is raw column arraymap[r, c] (1-based): one gather, then mV.
    emg = raw[:, np.asarray(arraymap) - 1].astype(np.float32)
    emg *= np.float32(lsb)
    return FlexTrial(emg=emg, sequence=sequence, spans=spans, timerest=timerest,
                     timegest=timegest, lsb_mv=lsb, path=path)


@dataclass(frozen=True)
class FlexSession:
    """The segments of one session folder (e.g. subject 1, session 3, test trials).

    Attributes
    ----------
    emg : ndarray of float32, shape (n_segments, n_samples, 16, 4)
        mV; ``n_samples`` includes ``context_samples`` on each side.
    gesture : ndarray of int64, shape (n_segments,)
        Class index in :func:`class_names` order (0 = Rest when rest is a class).
    trial : ndarray of int64, shape (n_segments,)
        Trial number NNN of the file (1..10).
    start : ndarray of int64, shape (n_segments,)
        Trial sample of each segment's first labelled sample (context excluded).
    fs : float
    context_samples : int
    subject, session : int
    split : str
        ``"train"`` or ``"test"``.
    include_rest : bool
    files : tuple of Path
        The trial files read, in trial order.
    """

    emg: np.ndarray
    gesture: np.ndarray
    trial: np.ndarray
    start: np.ndarray
    fs: float
    context_samples: int
    subject: int
    session: int
    split: str
    include_rest: bool
    files: tuple[Path, ...]

    @property
    def n_segments(self) -> int:
        return self.emg.shape[0]


def read_session(
    root: str | Path,
    subject: int,
    session: int,
    split: str,
    *,
    trim_s: float = 0.5,
    context_s: float = 0.25,
    include_rest: bool = True,
    trials: Iterable[int] | None = None,
) -> FlexSession:
    """Segment every trial of a session folder: gesture spans and the leading rest, trimmed.

    Parameters
    ----------
    root : path-like
        The FlexEMG folder (``arraymap.mat`` and ``data/``).
    subject, session : int
    split : {"train", "test"}
    trim_s : float
        Seconds cut from both ends of every span (gesture and rest).
    context_s : float
        Seconds of signal kept on each side for zero-phase filtering; at most ``trim_s``.
    include_rest : bool
        Add the trial's leading rest (samples ``0:timerest``, trimmed likewise) as class 0.
    trials : iterable of int, optional
        Trial numbers to read (default: every trial file of the folder).

    Returns
    -------
    FlexSession
        Segments in trial order, within a trial rest first, then the gestures in time order.

    Raises
    ------
    DatabaseError
        As :func:`read_trial`; for a missing folder or trial; for trials whose spans differ in length.
    ValueError
        For a bad ``trim_s``/``context_s``.
    """
    if not trim_s >= 0:
        raise ValueError(f"trim_s={trim_s}: expected a non-negative duration in seconds")
    if not 0 <= context_s <= trim_s:
        raise ValueError(
            f"context_s={context_s}: expected 0 <= context_s <= trim_s={trim_s} (the context is "
            "read from the trimmed margin, never from the neighbouring span)"
        )
    root = Path(root)
    folder = session_folder(root, subject, session, split)
    files = trial_files(folder)
    if trials is not None:
        wanted = [int(t) for t in trials]
        missing = [t for t in wanted if t not in files]
        if missing:
            raise DatabaseError(f"{folder}: trial(s) {missing} not found; the folder holds {list(files)}")
        files = {t: files[t] for t in wanted}
    arraymap = read_arraymap(root / ARRAYMAP_FILE)
    trim = seconds_to_samples(trim_s, FLEXEMG_FS)
    context = seconds_to_samples(context_s, FLEXEMG_FS)
    offset = 0 if include_rest else 1  # class index of p.labelnames entry 1
    emg, gesture, trial_of, starts = [], [], [], []
    length = None
    for number, path in files.items():
        trial = read_trial(path, arraymap)
        spans = [(g - offset, lo, hi) for g, lo, hi in trial.spans.tolist()]
        if include_rest:
            spans.insert(0, (0, 0, trial.timerest))
        for cls, lo, hi in spans:
            a, b = lo + trim, hi - trim
            if b - a <= 0:
                raise DatabaseError(f"{path}: a span of {hi - lo} samples leaves nothing after trim_s={trim_s}")
            if length is None:
                length = b - a
            if b - a != length:
                raise DatabaseError(
                    f"{path}: span {lo}:{hi} gives {b - a} samples after trimming, the session's "
                    f"first gave {length}; expected equal spans (p.timerest = p.timegest)"
                )
            emg.append(trial.emg[a - context : b + context])
            gesture.append(cls)
            trial_of.append(number)
            starts.append(a)
    return FlexSession(
        emg=np.stack(emg),
        gesture=np.asarray(gesture, dtype=np.int64),
        trial=np.asarray(trial_of, dtype=np.int64),
        start=np.asarray(starts, dtype=np.int64),
        fs=FLEXEMG_FS,
        context_samples=context,
        subject=int(subject),
        session=int(session),
        split=split,
        include_rest=include_rest,
        files=tuple(files.values()),
    )
