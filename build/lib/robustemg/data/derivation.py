"""The database's single-differential derivation of the grids' contacts.

The database's channels are not the contacts' (monopolar) potentials but
differences of two contacts along the increasing channel index: channel k is
``contact[k + 1] - contact[k]`` (ch1 = contact 2 - contact 1, ch8 = contact 9
- contact 8, ...). The index runs through both grids: the extensor grid's
last channel (ch64) is the flexor grid's first contact minus the extensor
grid's last contact. The last grid's last channel has no next contact in its
own recording; here it wraps to the first grid's first contact
(``contact[0] - contact[-1]``), a difference of two real contacts like every
other channel. That choice is ours (the database's description does not say),
and it makes the derivation circular: every contact enters exactly two
channels, once with +1 and once with -1, and the common mode (the reference)
cancels from every channel.

Channel order
-------------
Where channel k sits on the 8 x 8 grid is ``channel_order``: an (8, 8) integer
array whose entry ``[r, c]`` is the channel index (0..63) at grid row r,
column c, or a name:

* ``"column-major"`` (the default): MATLAB's column-major reshape of the 64
  channel indices onto the grid, channel k at row ``k % 8``, column ``k // 8``,
  so the index runs down each column and wraps from the bottom of column c to
  the top of column c + 1. This is how ``emg_extensors(:, r, c)`` is most
  likely laid out, but it is an **assumption**: the database documents the
  derivation, not the reshape.
* ``"row-major"``: channel k at row ``k // 8``, column ``k % 8``.

A user with the real files can check it: the differential channels' neighbour
correlations are anisotropic in the direction of the derivation. Two
neighbours along the index direction share a contact with opposite signs in
consecutive channels, their correlation drops (or turns negative), while
neighbours across it (two parallel differences) stay correlated. With the
column-major order, channels ``[r, c]`` and ``[r + 1, c]`` (same column) are
consecutive; if the real files instead show the lower correlation between
``[r, c]`` and ``[r, c + 1]``, the order is row-major.

Arrays here use the loader's layout ``(..., n_grids, n_samples, 8, 8)``
indexed ``[grid, t, r, c]``; a flat channel position is
``grid * 64 + r * 8 + c`` (C order of ``(n_grids, 8, 8)``).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CHANNEL_ORDERS",
    "channel_order_table",
    "channels_of_contact",
    "derivation_matrix",
    "differentiate",
]

#: Names accepted for ``channel_order``.
CHANNEL_ORDERS = ("column-major", "row-major")


def channel_order_table(order: str | np.ndarray = "column-major") -> np.ndarray:
    """The channel index at each grid position, validated.

    Parameters
    ----------
    order : {"column-major", "row-major"} or array_like of int, shape (8, 8)
        A name (see the module docstring) or the table itself: ``order[r, c]``
        is the channel index 0..63 at row r, column c; every index once.

    Returns
    -------
    ndarray of int64, shape (8, 8)
        ``order[r, c]`` = channel index; ``"column-major"`` gives
        ``r + 8 * c``.

    Raises
    ------
    ValueError
        For an unknown name, or a table that is not an (8, 8) permutation of
        0..63.
    """
    if isinstance(order, str):
        rows, cols = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
        if order == "column-major":
            return rows + 8 * cols
        if order == "row-major":
            return 8 * rows + cols
        raise ValueError(
            f"channel_order={order!r}: expected one of {CHANNEL_ORDERS} or an (8, 8) table"
        )
    table = np.asarray(order)
    if table.shape != (8, 8) or not np.issubdtype(table.dtype, np.integer):
        raise ValueError(
            f"channel_order: expected an (8, 8) integer table of channel indices, "
            f"got shape {table.shape} dtype {table.dtype}"
        )
    if not np.array_equal(np.sort(table.reshape(-1)), np.arange(64)):
        raise ValueError("channel_order: expected every channel index 0..63 exactly once")
    return table.astype(np.int64)


def _positions(order: np.ndarray) -> np.ndarray:
    """Flat grid position ``r * 8 + c`` of each channel index 0..63, shape (64,)."""
    pos = np.empty(64, dtype=np.int64)
    pos[order.reshape(-1)] = np.arange(64)
    return pos


def derivation_matrix(
    n_grids: int = 2, channel_order: str | np.ndarray = "column-major"
) -> np.ndarray:
    """The derivation as a linear map from contacts to channels.

    Parameters
    ----------
    n_grids : int
        Grids of 64 contacts chained along the channel index (the database: 2).
    channel_order : see :func:`channel_order_table`

    Returns
    -------
    ndarray of float64, shape (n_grids * 64, n_grids * 64)
        ``D`` with ``channels_flat = D @ contacts_flat``, flat positions
        ``grid * 64 + r * 8 + c``; each row holds one +1 (the next contact)
        and one -1 (its own contact), each column one +1 and one -1.
    """
    if isinstance(n_grids, bool) or not isinstance(n_grids, int | np.integer) or n_grids < 1:
        raise ValueError(f"n_grids={n_grids!r}: expected a positive integer")
    pos = _positions(channel_order_table(channel_order))
    n = n_grids * 64
    flat = (np.arange(n) // 64) * 64 + pos[np.arange(n) % 64]  # flat position of global index i
    d = np.zeros((n, n))
    d[flat, flat[(np.arange(n) + 1) % n]] += 1.0
    d[flat, flat] -= 1.0
    return d


def differentiate(
    contacts: np.ndarray, channel_order: str | np.ndarray = "column-major"
) -> np.ndarray:
    """The database's channels from the contacts' monopolar potentials.

    Parameters
    ----------
    contacts : ndarray, shape (..., n_grids, n_samples, 8, 8)
        Monopolar potentials in the loader's layout ``[grid, t, r, c]``;
        grids in channel-index order (extensors first).
    channel_order : see :func:`channel_order_table`

    Returns
    -------
    ndarray, shape and dtype of ``contacts``
        Channel k (global index over the grids) = contact k+1 - contact k,
        the last grid's last channel = first grid's first contact - its own
        last contact; each channel at the grid position of its index.

    Raises
    ------
    ValueError
        For an array not shaped (..., n_grids, n_samples, 8, 8).
    """
    x = np.asarray(contacts)
    if x.ndim < 4 or x.shape[-2:] != (8, 8):
        raise ValueError(f"contacts: expected shape (..., n_grids, n_samples, 8, 8), got {x.shape}")
    pos = _positions(channel_order_table(channel_order))
    lead, (n_grids, n_samples) = x.shape[:-4], x.shape[-4:-2]
    # (..., g, t, 8, 8) -> (..., t, g, 64) with the 64 in channel-index order,
    # so the global index is the flattened (g, 64) axis.
    by_index = np.moveaxis(x.reshape(*lead, n_grids, n_samples, 64), -3, -2)[..., pos]
    by_index = by_index.reshape(*lead, n_samples, n_grids * 64)
    diff = np.roll(by_index, -1, axis=-1) - by_index
    out = np.empty_like(x).reshape(*lead, n_grids, n_samples, 64)
    out[..., pos] = np.moveaxis(diff.reshape(*lead, n_samples, n_grids, 64), -2, -3)
    return out.reshape(x.shape)


def channels_of_contact(
    grid: int, r: int, c: int, n_grids: int = 2, channel_order: str | np.ndarray = "column-major"
) -> list[tuple[int, int, int, int]]:
    """The channels that share one contact, and the sign it enters them with.

    A fault at contact ``(grid, r, c)`` (added to its potential before the
    derivation) appears on exactly these channels, times ``sign``.

    Parameters
    ----------
    grid, r, c : int
        The contact: grid index (0 = extensors), row and column 0..7.
    n_grids : int
        Grids chained along the channel index.
    channel_order : see :func:`channel_order_table`

    Returns
    -------
    list of (grid, r, c, sign)
        Two channels: the contact's own channel (``sign`` -1) and the
        previous channel along the index (``sign`` +1); for the first grid's
        first contact the previous channel is the last grid's last one.
    """
    order = channel_order_table(channel_order)
    if not (0 <= grid < n_grids and 0 <= r < 8 and 0 <= c < 8):
        raise ValueError(
            f"contact ({grid}, {r}, {c}): expected grid in 0..{n_grids - 1}, row and column in 0..7"
        )
    pos = _positions(order)
    n = n_grids * 64
    own = grid * 64 + int(order[r, c])
    prev = (own - 1) % n
    out = []
    for index, sign in ((own, -1), (prev, +1)):
        g, p = divmod(index, 64)
        out.append((g, int(pos[p] // 8), int(pos[p] % 8), sign))
    return out
