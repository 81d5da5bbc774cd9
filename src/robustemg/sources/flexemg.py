"""The FlexEMG recordings (Moin et al. 2018): one 16x4 monopolar array at 1 kHz, 3 subjects.

``data.source: flexemg`` reads the upstream folder (``python -m robustemg data fetch
flexemg``; where it is: ``data.folder``, else ``$ROBUSTEMG_FLEXEMG``, else
``<repo>/data/flexemg``) with :mod:`robustemg.data.flexemg`.

A run is one (model, augmentation, subject, **training session**): the grid's
``subject`` axis names the subject (1-3) and its ``session`` axis the training
session (1 or 3: sessions 1 and 3 have training trials, session 2 only test
trials); run names read e.g. ``cnn3d-aug0-s1-train3``. Each run

- fits the z-score and trains on the training session's ``Train`` trials (all 10);
- is tested on the ``Test`` trials of every session in ``data.flexemg.test_sessions``
  (default 1, 2, 3), each scored apart (``test_session`` in the per-mask table), with
  the z-score of the training trials (no statistics of any test session are used).

In the prepared segments the ``repetition`` is the trial number (1..10) for training
trials and ``100 * session + trial`` for test trials, so the one-file splits of the
pipeline (``train_repetitions`` / ``test_repetitions``) carry the sessions.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any, overload

import numpy as np

from ..core.names import AUGMENTATIONS
from ..data import flexemg as fx
from ..data.geometry import ArrayGeometry
from ..data.loader import SegmentTable
from ..data.segments import DatabaseError, Segments
from .base import Data, Source, register_source

__all__ = [
    "FLEXEMG_GEOMETRY",
    "FlexEMGReader",
    "FlexEMGSource",
    "TRAIN_SESSIONS",
    "open_flexemg",
    "test_repetition",
]

#: The array: one 16x4 monopolar grid at 1 kHz.
FLEXEMG_GEOMETRY = ArrayGeometry(
    n_grids=1, rows=fx.FLEXEMG_ROWS, cols=fx.FLEXEMG_COLS, fs=fx.FLEXEMG_FS,
    recording="monopolar", grid_names=("flexemg",),
)
#: Sessions with training trials.
TRAIN_SESSIONS = tuple(s for s, splits in fx.SESSIONS.items() if "train" in splits)
#: ``data.flexemg`` keys and their defaults.
OPTIONS: dict[str, Any] = {"trim_s": 0.5, "include_rest": True, "test_sessions": [1, 2, 3],
                           "centre_trained_twin": []}


def check_run_subject(subject: Any, train_session: Any) -> tuple[int, int]:
    """``(subject, training session)`` as ints, checked against the dataset.

    Raises
    ------
    ValueError
        For a subject FlexEMG does not hold or a session without training trials
        (None included: a flexemg run needs ``grid.session``).
    """
    if subject is None or int(subject) not in fx.SUBJECTS:
        raise ValueError(f"subject {subject!r}: FlexEMG holds subjects {list(fx.SUBJECTS)}")
    if train_session is None or int(train_session) not in TRAIN_SESSIONS:
        raise ValueError(
            f"training session {train_session!r}: a flexemg run trains on one of the sessions with "
            f"training trials, {list(TRAIN_SESSIONS)} ('grid.session')"
        )
    return int(subject), int(train_session)


@overload
def test_repetition(session: int, trial: int) -> int: ...
@overload
def test_repetition(session: int, trial: np.ndarray) -> np.ndarray: ...
def test_repetition(session: int, trial: np.ndarray | int) -> np.ndarray | int:
    """The ``repetition`` of a test trial in the prepared segments: ``100 * session + trial``."""
    return 100 * session + trial


def _options(data: Data) -> dict[str, Any]:
    return {**OPTIONS, **dict(data.get("flexemg") or {})}


class FlexEMGReader:
    """The segments of one run's trials (training session's Train, each test session's Test).

    The interface of :class:`robustemg.data.SubjectReader` (``table``, ``read``,
    ``close``, a context manager), for :func:`robustemg.preprocessing.prepare.load_prepared_subject`.
    The trials are small (28 s at 1 kHz, 64 channels), so they are read when the
    reader opens; ``read`` copies rows.
    """

    def __init__(self, root: Path, subject: int, train_session: int, *, context_s: float, trim_s: float,
                 include_rest: bool, test_sessions: tuple[int, ...], subject_name: str | None) -> None:
        subject, train_session = check_run_subject(subject, train_session)
        self.path = Path(root)
        # (a session's trials, its test session number; None for the training session)
        parts: list[tuple[fx.FlexSession, int | None]] = [
            (fx.read_session(root, subject, train_session, "train", trim_s=trim_s,
                             context_s=context_s, include_rest=include_rest), None)
        ]
        for session in test_sessions:
            parts.append((fx.read_session(root, subject, session, "test", trim_s=trim_s,
                                          context_s=context_s, include_rest=include_rest), session))
        self.sessions = [p for p, _ in parts]
        emg = np.concatenate([p.emg for p, _ in parts])[:, None]  # (n, 1 grid, n_samples, 16, 4)
        self._emg: np.ndarray | None = emg  # None once closed
        repetition = np.concatenate(
            [p.trial if s is None else test_repetition(s, p.trial) for p, s in parts]
        )
        n_samples = emg.shape[2]
        context = parts[0][0].context_samples
        self.table = SegmentTable(
            gesture=np.concatenate([p.gesture for p, _ in parts]),
            repetition=repetition.astype(np.int64),
            first=np.concatenate([p.start for p, _ in parts]) - context,
            n_samples=n_samples,
            context_samples=context,
            fs=fx.FLEXEMG_FS,
            subject=subject_name or f"flexemg-{subject}-train{train_session}",
            skipped=(),
            geometry=FLEXEMG_GEOMETRY,
        )

    def close(self) -> None:
        self._emg = None

    def __enter__(self) -> FlexEMGReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read(self, index: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
        """The emg of segments ``table[index]``, float32 ``(n, 1, n_samples, 16, 4)`` in mV."""
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        if index.size and not (0 <= index.min() and index.max() < self.table.n_segments):
            raise ValueError(f"index: expected positions in 0..{self.table.n_segments - 1}")
        if self._emg is None:
            raise ValueError(f"{self.path}: read after close(); expected an open reader")
        if out is None:
            return self._emg[index].copy()
        out[...] = self._emg[index]
        return out


def open_flexemg(path: str | os.PathLike, *, run_subject: int, train_session: int, options: dict[str, Any],
                 duration_s: float | None = None, context_s: float = 0.25, labels: str | None = None,
                 fs: float | None = None, subject: str | None = None) -> FlexEMGReader:
    """An opener (as :func:`robustemg.data.open_subject` is called) of a run's FlexEMG trials.

    ``duration_s`` and ``labels`` have no meaning here (segments are the trimmed spans,
    labels come from ``p.sequence``); ``fs`` must be None or 1000.
    """
    if fs is not None and float(fs) != fx.FLEXEMG_FS:
        raise DatabaseError(f"{path}: fs={fs} was asked for; FlexEMG is recorded at {fx.FLEXEMG_FS:g} Hz")
    return FlexEMGReader(
        Path(path), run_subject, train_session, context_s=context_s, trim_s=float(options["trim_s"]),
        include_rest=bool(options["include_rest"]),
        test_sessions=tuple(int(s) for s in options["test_sessions"]), subject_name=subject,
    )


class FlexEMGSource(Source):
    """``data.source: flexemg``: see the module docstring for the runs' subjects and splits."""

    name = "flexemg"
    description = ("FlexEMG (Moin et al. 2018, GPL-3.0): one 16x4 monopolar array at 1 kHz, "
                   "subjects 1-3, training sessions 1 and 3 (grid.session)")
    options_key = "flexemg"
    folder_env = "ROBUSTEMG_FLEXEMG"
    recorded = True

    def geometry(self, data: Data, subject: int | None = None) -> ArrayGeometry:
        return FLEXEMG_GEOMETRY

    def subjects(self, data: Data) -> tuple[int, ...]:
        return fx.SUBJECTS

    def train_sessions(self, data: Data, subject: int) -> tuple[int, ...]:
        """Sessions 1 and 3 (session 2 has test trials only)."""
        return TRAIN_SESSIONS

    def sessions(self, data: Data, subject: int) -> tuple[str, ...]:
        """The subject's folders: ``train<s>`` for each training session, ``test<s>`` for each test session."""
        return (*(f"train{s}" for s in TRAIN_SESSIONS), *(f"test{s}" for s in _options(data)["test_sessions"]))

    def n_classes(self, data: Data, gestures: np.ndarray) -> int:
        return len(fx.class_names(bool(_options(data)["include_rest"])))

    def class_names(self, data: Data) -> tuple[str, ...]:
        """Names of the classes in index order (Rest first when it is a class)."""
        return fx.class_names(bool(_options(data)["include_rest"]))

    def check_options(self, options: Any) -> str | None:
        if not isinstance(options, dict):
            return "a mapping of trim_s, include_rest, test_sessions, centre_trained_twin"
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            return f"keys from {sorted(OPTIONS)}, not {unknown}"
        opts = {**OPTIONS, **options}
        trim = opts["trim_s"]
        if isinstance(trim, bool) or not isinstance(trim, int | float) or not 0 <= trim < 2.5:
            return f"trim_s in [0, 2.5) seconds (a span is 5 s), got {trim!r}"
        if not isinstance(opts["include_rest"], bool):
            return f"include_rest true or false, got {opts['include_rest']!r}"
        sessions = opts["test_sessions"]
        if (not isinstance(sessions, list) or not sessions or len(set(sessions)) != len(sessions)
                or not all(isinstance(s, int) and not isinstance(s, bool) and s in fx.SESSIONS for s in sessions)):
            return f"test_sessions: a non-empty list of distinct sessions from {list(fx.SESSIONS)}, got {sessions!r}"
        twin = opts["centre_trained_twin"]
        if not isinstance(twin, list) or not all(isinstance(a, str) and a in AUGMENTATIONS for a in twin):
            return f"centre_trained_twin: a list of augmentation names (quoted) from {list(AUGMENTATIONS)}, got {twin!r}"
        return None

    def centre_twin_augmentations(self, data: Data) -> tuple[str, ...]:
        """``data.flexemg.centre_trained_twin``: runs of these augmentations also train at the centre patch only."""
        return tuple(_options(data)["centre_trained_twin"])

    def check_settings(self, data: Data) -> str | None:
        trim = float(_options(data)["trim_s"])
        if data.get("context_s", 0) > trim:
            return (f"'data.context_s' = {data['context_s']} is longer than 'data.flexemg.trim_s' = {trim:g}: "
                    "the filter's context is read from the trimmed margin of each span")
        return None

    def folder(self, data: Data) -> Path:
        from ..data.fetch import flexemg_folder

        return flexemg_folder(data.get("folder"))

    def subject_file(self, data: Data, subject: int, session: str | None = None) -> Path:
        """The FlexEMG root (all of a run's trials are read from it); with ``session`` (``train3``, ``test2``), that folder."""
        root = self.folder(data)
        if session is None:
            return root
        split, number = ("train", int(session[5:])) if session.startswith("train") else ("test", int(session[4:]))
        return fx.session_folder(root, int(subject), number, split)

    def splits(self, data: Data, subject: int, preprocess: Data) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Training trials 1..10 of the training session; test trials ``100 * session + trial``."""
        trials = tuple(range(1, 11))
        tests = tuple(test_repetition(s, t) for s in _options(data)["test_sessions"] for t in trials)
        return trials, tests

    def test_groups(self, data: Data, subject: int, test: Segments) -> dict[int, np.ndarray]:
        """The test segments of each test session (``repetition // 100``), scored apart."""
        session = np.asarray(test.repetition) // 100
        return {int(s): np.flatnonzero(session == s) for s in _options(data)["test_sessions"]}

    def primary_group(self, data: Data, subject: int, *, train_session: int | None = None) -> int:
        """The test session whose scores are the run's ``acc_<rate>``: the training session."""
        return check_run_subject(subject, train_session)[1]

    def opener(self, data: Data, subject: int | None = None, *,
               train_session: int | None = None) -> Callable[..., Any]:
        subject, train_session = check_run_subject(subject, train_session)
        return partial(open_flexemg, run_subject=subject, train_session=train_session, options=_options(data))

    def load_segments(self, path: str | os.PathLike, data: Data, subject: int | None = None, *,
                      train_session: int | None = None) -> Segments:
        with self.opener(data, subject, train_session=train_session)(path, context_s=data["context_s"]) as reader:
            emg = reader.read(np.arange(reader.table.n_segments))
            table = reader.table
        return Segments(emg=emg, gesture=table.gesture, repetition=table.repetition, fs=table.fs,
                        subject=table.subject, context_samples=table.context_samples,
                        geometry=FLEXEMG_GEOMETRY)

    def preflight_files(self, data: Data, subject: int) -> list[Path]:
        return [self.subject_file(data, subject)]

    def check_file(self, path: Path, data: Data) -> str | None:
        """Why the FlexEMG root cannot serve (missing folder, map or session folders), or None."""
        if not Path(path).is_dir():
            return "FlexEMG folder not found (fetch it: python -m robustemg data fetch flexemg)"
        if not (Path(path) / fx.ARRAYMAP_FILE).is_file():
            return f"no {fx.ARRAYMAP_FILE} in it (fetch it: python -m robustemg data fetch flexemg)"
        return None


register_source(FlexEMGSource())
