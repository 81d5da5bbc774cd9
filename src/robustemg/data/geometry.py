"""The electrode array's geometry: data a source declares, not constants every stage assumes.

An HD-sEMG recording is ``n_grids`` rectangular grids of ``rows x cols``
electrodes sampled at ``fs``; each signal is either a contact's own
(monopolar) potential or, on a single-differential array, the difference of
two contacts (see :mod:`robustemg.data.derivation`). Every array the suite
handles travels as ``(..., n_grids, n_samples, rows, cols)``; element
``[g, t, r, c]`` is grid ``g``'s electrode at row ``r``, column ``c``.

A data source (:mod:`robustemg.sources`) declares its :class:`ArrayGeometry`;
:class:`robustemg.data.Segments` carries it, and the stages below read the
shape from it instead of assuming the paper's two 8 x 8 grids.

The paper's database (Malesevic et al. 2021) is :data:`DATABASE_GEOMETRY`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .derivation import CHANNEL_ORDERS, channel_order_table, derivation_matrix

__all__ = [
    "RECORDINGS",
    "ArrayGeometry",
    "DATABASE_GEOMETRY",
    "DATABASE_GRID_NAMES",
]

#: Values of :attr:`ArrayGeometry.recording`.
RECORDINGS = ("monopolar", "differential")
#: The database's grids along the ``n_grids`` axis: grid 0 extensors, grid 1 flexors.
DATABASE_GRID_NAMES = ("extensors", "flexors")


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"ArrayGeometry.{name}={value!r}: expected a positive integer")
    return int(value)


@dataclass(frozen=True)
class ArrayGeometry:
    """The geometry of one recording's electrode array, validated on construction.

    Parameters
    ----------
    n_grids : int
        Grids (the ``n_grids`` axis of every array), e.g. 2 for the database.
    rows, cols : int
        Electrodes per grid along the row and column axes (the last two axes).
    fs : float
        Sampling rate in Hz.
    recording : {"monopolar", "differential"}
        ``"monopolar"``: each channel is one contact's potential.
        ``"differential"``: the database's single-differential derivation,
        channel k = contact k+1 - contact k along the channel index running
        through every grid (:func:`robustemg.data.derivation.derivation_matrix`).
    grid_names : tuple of str, optional
        A name per grid (e.g. ``("extensors", "flexors")``); empty: unnamed.
    channel_order : {"column-major", "row-major"} or (rows, cols) table of int, optional
        Differential recordings only: where channel index k sits on a grid
        (:func:`robustemg.data.derivation.channel_order_table`); default
        ``"column-major"``. Must be None for a monopolar recording (no index
        links its channels). A table is stored as a tuple of tuples, so the
        geometry stays hashable.

    Raises
    ------
    ValueError
        For a field out of range; the message names the field and what was expected.

    Examples
    --------
    >>> ArrayGeometry(1, 16, 4, 1000.0, "monopolar").shape
    (16, 4)
    >>> DATABASE_GEOMETRY.n_channels
    128
    """

    n_grids: int
    rows: int
    cols: int
    fs: float
    recording: str
    grid_names: tuple[str, ...] = ()
    channel_order: str | tuple[tuple[int, ...], ...] | None = None

    def __post_init__(self) -> None:
        for name in ("n_grids", "rows", "cols"):
            object.__setattr__(self, name, _positive_int(getattr(self, name), name))
        fs = self.fs
        if isinstance(fs, bool) or not isinstance(fs, int | float | np.number) or not np.isfinite(fs) or fs <= 0:
            raise ValueError(f"ArrayGeometry.fs={fs!r}: expected a positive, finite sampling rate in Hz")
        object.__setattr__(self, "fs", float(fs))
        if self.recording not in RECORDINGS:
            raise ValueError(f"ArrayGeometry.recording={self.recording!r}: expected one of {RECORDINGS}")
        names = tuple(self.grid_names)
        if names and (len(names) != self.n_grids or not all(isinstance(n, str) and n for n in names)):
            raise ValueError(
                f"ArrayGeometry.grid_names={self.grid_names!r}: expected {self.n_grids} non-empty "
                "names (one per grid) or none"
            )
        object.__setattr__(self, "grid_names", names)
        order = self.channel_order
        if self.recording == "monopolar":
            if order is not None:
                raise ValueError(
                    f"ArrayGeometry.channel_order={order!r}: a monopolar recording has no channel "
                    "order (each channel is one contact); expected None"
                )
            return
        if order is None:
            order = "column-major"
        if isinstance(order, str):
            if order not in CHANNEL_ORDERS:
                raise ValueError(
                    f"ArrayGeometry.channel_order={order!r}: expected one of {CHANNEL_ORDERS} or a "
                    f"({self.rows}, {self.cols}) table"
                )
        else:
            table = channel_order_table(np.asarray(order), self.shape)
            order = tuple(tuple(int(v) for v in row) for row in table)
        object.__setattr__(self, "channel_order", order)

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of one grid."""
        return (self.rows, self.cols)

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """``(n_grids, rows, cols)``: the shape of a per-electrode map (a mask, a mean)."""
        return (self.n_grids, self.rows, self.cols)

    @property
    def n_channels(self) -> int:
        """Channels of the whole array, ``n_grids * rows * cols``."""
        return self.n_grids * self.rows * self.cols

    @property
    def contacts_per_channel(self) -> int:
        """Contacts behind one channel: 1 monopolar, 2 differential (the contact rule)."""
        return 1 if self.recording == "monopolar" else 2

    def channel_table(self) -> np.ndarray | None:
        """The channel index at each grid position, int64 ``(rows, cols)``; None if monopolar."""
        if self.channel_order is None:
            return None
        order = self.channel_order
        return channel_order_table(order if isinstance(order, str) else np.asarray(order), self.shape)

    def derivation(self) -> np.ndarray | None:
        """The contact -> channel matrix ``(n_channels, n_channels)``, or None if monopolar.

        See :func:`robustemg.data.derivation.derivation_matrix`.
        """
        table = self.channel_table()
        if table is None:
            return None
        return derivation_matrix(self.n_grids, table)

    def with_fs(self, fs: float) -> ArrayGeometry:
        """The same array at another sampling rate."""
        return replace(self, fs=fs)

    def check_array(self, shape: tuple[int, ...], name: str, *, lead: str = "...") -> None:
        """Raise ValueError unless ``shape`` ends in ``(n_grids, n_samples, rows, cols)``.

        Parameters
        ----------
        shape : tuple of int
            The array's shape.
        name : str
            What to call the array in the message (e.g. ``"Segments.emg"``).
        lead : str
            How to write the leading axes in the message.
        """
        if len(shape) < 4 or shape[-4] != self.n_grids or tuple(shape[-2:]) != self.shape:
            raise ValueError(
                f"{name}: expected shape ({lead}, n_grids={self.n_grids}, n_samples, {self.rows}, "
                f"{self.cols}) for {self.describe()}, got {tuple(shape)}"
            )

    def describe(self) -> str:
        """One line, e.g. ``2 x 8x8 differential at 2048 Hz``."""
        return f"{self.n_grids} x {self.rows}x{self.cols} {self.recording} at {self.fs:g} Hz"

    def as_dict(self) -> dict[str, Any]:
        """Plain values (JSON-ready): the fields, a channel table as nested lists."""
        order = self.channel_order
        return {
            "n_grids": self.n_grids,
            "rows": self.rows,
            "cols": self.cols,
            "fs": self.fs,
            "recording": self.recording,
            "grid_names": list(self.grid_names),
            "channel_order": order if order is None or isinstance(order, str) else [list(r) for r in order],
        }

    @classmethod
    def infer(cls, emg_shape: tuple[int, ...], fs: float) -> ArrayGeometry:
        """The geometry of an array whose source did not say: the database's, or monopolar.

        Two 8 x 8 grids are read as the database's array (differential,
        column-major, extensors and flexors) at ``fs``; any other shape as a
        monopolar array of ``emg_shape[-4]`` grids of ``emg_shape[-2:]``.
        """
        if len(emg_shape) < 4:
            raise ValueError(f"emg: expected shape (..., n_grids, n_samples, rows, cols), got {tuple(emg_shape)}")
        n_grids, rows, cols = emg_shape[-4], emg_shape[-2], emg_shape[-1]
        if (n_grids, rows, cols) == DATABASE_GEOMETRY.grid_shape:
            return DATABASE_GEOMETRY.with_fs(fs)
        return cls(n_grids, rows, cols, fs, "monopolar")


#: The paper's database: two 8 x 8 single-differential grids at 2048 Hz,
#: extensors then flexors, channel index column-major on each grid (an
#: assumption, see :mod:`robustemg.data.derivation`).
DATABASE_GEOMETRY = ArrayGeometry(
    n_grids=2, rows=8, cols=8, fs=2048.0, recording="differential",
    grid_names=DATABASE_GRID_NAMES, channel_order="column-major",
)
