"""The data model every stage shares: labelled segments of two-grid HD-sEMG."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["DatabaseError", "Segments", "N_GESTURES", "GRID_NAMES"]

#: Gestures in the Malesevic et al. 2021 database (labels 1..65 in the files).
N_GESTURES = 65
#: Grid order along the ``n_grids`` axis: grid 0 extensors, grid 1 flexors.
GRID_NAMES = ("extensors", "flexors")


class DatabaseError(ValueError):
    """A database file is missing, unreadable or not in the expected format.

    The message names the file, the variable and what was expected.
    """


@dataclass(frozen=True, eq=False)
class Segments:
    """Labelled, equally long segments of HD-sEMG from one subject.

    Parameters
    ----------
    emg : ndarray of float32, shape (n_segments, n_grids, n_samples, 8, 8)
        Signal; grid 0 extensors, grid 1 flexors; element ``[..., r, c]`` is
        electrode row ``r``, column ``c`` of the grid (MATLAB ``emg(:, r, c)``).
        ``n_samples`` includes ``context_samples`` on each side.
    gesture : ndarray of int64, shape (n_segments,)
        0-based gesture index (file label minus one), 0..64.
    repetition : ndarray of int64, shape (n_segments,)
        1-based repetition number, 1..5.
    fs : float
        Sampling rate in Hz.
    subject : str
        Subject identifier, e.g. ``"s1"`` or ``"synthetic-0"``.
    context_samples : int
        Samples of context on each side of every segment (for zero-phase
        filtering); the labelled part is ``emg[:, :, context_samples:n_samples -
        context_samples]``.
    skipped : tuple of str
        Human-readable notes of what the loader left out (missing or duplicate
        (gesture, repetition) pairs).
    """

    emg: np.ndarray
    gesture: np.ndarray
    repetition: np.ndarray
    fs: float
    subject: str
    context_samples: int = 0
    skipped: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.emg.ndim != 5 or self.emg.shape[-2:] != (8, 8):
            raise ValueError(
                f"Segments.emg: expected shape (n_segments, n_grids, n_samples, 8, 8), "
                f"got {self.emg.shape}"
            )
        n = self.emg.shape[0]
        for name in ("gesture", "repetition"):
            arr = getattr(self, name)
            if arr.shape != (n,):
                raise ValueError(f"Segments.{name}: expected shape ({n},), got {arr.shape}")
        if not 0 <= 2 * self.context_samples < self.emg.shape[2]:
            raise ValueError(
                f"Segments.context_samples={self.context_samples} leaves no samples "
                f"of the {self.emg.shape[2]} per segment"
            )
        if self.fs <= 0:
            raise ValueError(f"Segments.fs: expected a positive sampling rate, got {self.fs}")

    @property
    def n_segments(self) -> int:
        return self.emg.shape[0]

    @property
    def n_grids(self) -> int:
        return self.emg.shape[1]

    @property
    def n_samples(self) -> int:
        """Samples per segment, context included."""
        return self.emg.shape[2]

    @property
    def labelled_samples(self) -> int:
        """Samples per segment without the context on either side."""
        return self.n_samples - 2 * self.context_samples

    def select(self, index: np.ndarray) -> Segments:
        """Segments at ``index`` (integer positions or a boolean mask)."""
        index = np.asarray(index)
        return replace(
            self,
            emg=self.emg[index],
            gesture=self.gesture[index],
            repetition=self.repetition[index],
        )

    def select_repetitions(self, repetitions: Iterable[int]) -> Segments:
        """Segments whose repetition is in ``repetitions``, in their original order."""
        return self.select(np.isin(self.repetition, np.asarray(list(repetitions))))

    def with_emg(self, emg: np.ndarray, *, context_samples: int | None = None) -> Segments:
        """A copy with new signal (same labels), e.g. after filtering or cropping."""
        return replace(
            self,
            emg=emg,
            context_samples=self.context_samples if context_samples is None else context_samples,
        )

    def __repr__(self) -> str:
        return (
            f"Segments(subject={self.subject!r}, n_segments={self.n_segments}, "
            f"n_grids={self.n_grids}, n_samples={self.n_samples}, fs={self.fs:g}, "
            f"context_samples={self.context_samples}, "
            f"gestures={len(np.unique(self.gesture))}, "
            f"repetitions={sorted(set(self.repetition.tolist()))})"
        )
