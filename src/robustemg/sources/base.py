"""What a data source declares, and the registry that holds one entry per dataset.

A *source* is one dataset (the paper's database, the synthetic subject, a
new recording): everything the pipeline needs to know about it that is not
a setting of the grid file's other sections. The stages above ask the
registry (:func:`get_source` with ``data.source``) instead of testing for a
dataset's name, so adding a dataset is one new module under
:mod:`robustemg.sources` with one :func:`register_source` call (see
``docs/adding-a-dataset.md``).

Every method takes ``data``, the run's resolved ``data`` section of the
grid file (a mapping with ``source``, ``folder``, ``duration_s``,
``context_s``, ``labels`` and the source's own options under
``data.<options_key>``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..data.geometry import ArrayGeometry

__all__ = ["Source", "register_source", "get_source", "source_names", "UnknownSourceError"]

Data = Mapping[str, Any]


class UnknownSourceError(ValueError):
    """``data.source`` names no registered source; the message lists the registered ones."""


class Source:
    """One dataset: its array's geometry, its subjects and files, how to read them.

    Subclass it, set the class attributes, override what differs from the
    defaults, and register an instance with :func:`register_source`. The
    defaults read files in the database's format (:mod:`robustemg.data.loader`)
    from ``data.folder`` (else ``$<folder_env>``), one ``s<N>.mat`` per subject.

    Attributes
    ----------
    name : str
        The value of ``data.source`` that selects it.
    description : str
        One line for the grid file's help and error messages.
    options_key : str or None
        The key under ``data`` holding the source's own keyword settings (a
        dict, checked by :meth:`check_options`), e.g. ``"synthetic"``; None: none.
    folder_env : str or None
        Environment variable naming the data folder when ``data.folder`` is null.
    recorded : bool
        True for recordings on disk (``run --data DIR`` may select it); False
        for data the source makes itself (the simulator).
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    options_key: ClassVar[str | None] = None
    folder_env: ClassVar[str | None] = None
    recorded: ClassVar[bool] = True

    # -- the array and the subjects ------------------------------------------------

    def geometry(self, data: Data, subject: int | None = None) -> ArrayGeometry:
        """The electrode array of the run's recordings (grids, rows, cols, fs, recording).

        ``subject`` is for datasets whose subjects differ; the built-in sources
        ignore it.
        """
        raise NotImplementedError(f"source {self.name!r} declares no geometry")

    def subjects(self, data: Data) -> tuple[int, ...] | None:
        """The subject numbers the dataset holds, or None where any positive number works."""
        return None

    def sessions(self, data: Data, subject: int) -> tuple[str, ...]:
        """The subject's recording sessions, or ``()`` for one recording per subject.

        A dataset recorded in several sessions (e.g. separate train and test
        folders) names them here; :meth:`subject_file` then takes ``session``.
        """
        return ()

    def train_sessions(self, data: Data, subject: int) -> tuple[int, ...]:
        """The subject's sessions a run may train on (the grid's ``session`` axis), or ``()``.

        A source that returns sessions here needs ``grid.session``; one that
        returns ``()`` (the default) refuses it. The run's session reaches
        :meth:`opener`, :meth:`load_segments` and :meth:`primary_group` as
        ``train_session`` (None for a source without sessions).
        """
        return ()

    def n_classes(self, data: Data, gestures: np.ndarray) -> int:
        """Classes a model of this dataset predicts, given the loaded 0-based gestures.

        Default: the largest gesture present plus one.
        """
        return int(np.max(gestures, initial=0)) + 1

    # -- the grid file -------------------------------------------------------------

    def check_options(self, options: Any) -> str | None:
        """Why ``data.<options_key>`` is not valid (what was expected), or None."""
        return None

    def check_settings(self, data: Data) -> str | None:
        """Why the resolved ``data`` section cannot work (naming the key), or None.

        Config's cross-key check (cheap: no file is opened).
        """
        return None

    def check_run(self, data: Data) -> str | None:
        """Grid-file cross-field rule of this source (e.g. a segment longer than a movement), or None."""
        return None

    # -- files -----------------------------------------------------------------------

    def folder(self, data: Data) -> Path:
        """The data folder: ``data.folder``, else ``$<folder_env>``."""
        value = data.get("folder") or (os.environ.get(self.folder_env) if self.folder_env else None)
        if not value:
            where = f" nor ${self.folder_env}" if self.folder_env else ""
            raise ValueError(f"'data.source' is {self.name!r} but neither 'data.folder'{where} names its folder")
        return Path(value).expanduser()

    def subject_file(self, data: Data, subject: int, session: str | None = None) -> Path:
        """Where the subject's file is (or will be written); no side effect."""
        return self.folder(data) / f"s{int(subject)}.mat"

    def ensure_subject_file(self, data: Data, subject: int, session: str | None = None) -> Path:
        """The subject's file, made first where the source makes its files (the simulator)."""
        return self.subject_file(data, subject, session)

    def opener(self, data: Data, subject: int | None = None, *,
               train_session: int | None = None) -> Callable[..., Any]:
        """A function like :func:`robustemg.data.open_subject` for this source's files.

        Called as ``opener(path, duration_s=, context_s=, labels=, fs=, subject=)``;
        returns an open :class:`robustemg.data.SubjectReader` (or an object with
        its ``table``, ``read(index, out=)``, ``close()`` and context-manager
        protocol) whose segments have :meth:`geometry`'s shape.
        """
        from functools import partial

        from ..data.loader import open_subject

        return partial(open_subject, geometry=self.geometry(data, subject))

    def load_segments(self, path: str | os.PathLike, data: Data, subject: int | None = None, *,
                      train_session: int | None = None) -> Any:
        """The subject's raw labelled segments (with context), a :class:`robustemg.data.Segments`."""
        from ..data.loader import load_subject

        return load_subject(
            path, duration_s=data["duration_s"], context_s=data["context_s"], labels=data["labels"],
            geometry=self.geometry(data, subject),
        )

    # -- splits ------------------------------------------------------------------------

    def splits(self, data: Data, subject: int, preprocess: Data) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The repetitions a run trains and tests on; default ``preprocess.train/test_repetitions``."""
        return tuple(preprocess["train_repetitions"]), tuple(preprocess["test_repetitions"])

    def test_groups(self, data: Data, subject: int, test: Any) -> dict[int, np.ndarray] | None:
        """Parts of the prepared test segments scored apart (e.g. test sessions), or None: one part.

        ``{name: positions in test}``; the per-mask table gets a ``test_session`` column.
        """
        return None

    def primary_group(self, data: Data, subject: int, *, train_session: int | None = None) -> int | None:
        """The test group whose scores are the run's ``acc_<rate>`` (None: no groups)."""
        return None

    def centre_twin_augmentations(self, data: Data) -> tuple[str, ...]:
        """Augmentations whose runs also train a twin at the centre patch (see
        :func:`robustemg.experiment.run.score_centre_trained_twin`); default none."""
        return ()

    # -- pre-flight --------------------------------------------------------------------

    def preflight_files(self, data: Data, subject: int) -> list[Path]:
        """Files a grid checks (headers only) before its first run; default the subject's file."""
        return [self.subject_file(data, subject, session) for session in (self.sessions(data, subject) or (None,))]

    def check_file(self, path: Path, data: Data) -> str | None:
        """Why ``path`` cannot be read (from its header only), or None if it looks sound."""
        from ..data.loader import check_subject_header

        return check_subject_header(path, data.get("labels", "adjusted"), self.geometry(data))

    def blocked_target(self, data: Data, subject: int) -> Path | None:
        """A file the source would write but must not overwrite (a recording), or None."""
        return None

    # -- faults ------------------------------------------------------------------------

    def raw_contacts(self, data: Data, path: str | os.PathLike, raw_test: Any) -> np.ndarray | None:
        """The monopolar contacts behind a differential recording's test segments, or None.

        Only a source that knows them (the simulator) returns them; a recorded
        differential array has lost them. Shape that of ``raw_test.emg``.
        """
        return None

    def __repr__(self) -> str:
        return f"<source {self.name!r}: {self.description}>"


_REGISTRY: dict[str, Source] = {}


def register_source(source: Source) -> Source:
    """Add ``source`` to the registry under ``source.name`` and return it.

    Raises
    ------
    ValueError
        If the name is empty, not a string, or already taken by another source.
    """
    name = getattr(source, "name", None)
    if not isinstance(source, Source) or not isinstance(name, str) or not name:
        raise ValueError(f"register_source({source!r}): expected a Source instance with a non-empty name")
    if name in _REGISTRY and type(_REGISTRY[name]) is not type(source):
        raise ValueError(f"register_source: source {name!r} is already registered ({_REGISTRY[name]!r})")
    _REGISTRY[name] = source
    return source


def get_source(name: str) -> Source:
    """The registered source called ``name`` (``data.source``).

    Raises
    ------
    UnknownSourceError
        Naming the registered sources.
    """
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise UnknownSourceError(
            f"data source {name!r}: expected one of {list(source_names())}"
        ) from None


def source_names() -> tuple[str, ...]:
    """The registered sources' names, in registration order."""
    return tuple(_REGISTRY)
