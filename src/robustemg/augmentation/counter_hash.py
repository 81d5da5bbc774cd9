"""Counter-based random draws: a hash of (seed, epoch, item), so a draw does not depend on batch order.

The online masks (:class:`robustemg.augmentation.masks.OnlineMasks`) and the fault pool's
per-item draw (:class:`robustemg.augmentation.faults.FaultPool`) both decide each training
item's augmentation from a hash of the run's seed, the epoch and the item's index instead
of a stateful generator: any batch composition, any order and a resumed run see the same
draws. They differ only by a ``salt``, so their streams are never the same.
"""

from __future__ import annotations

import numpy as np

__all__ = ["GOLDEN", "mix64", "unit_uniform", "item_keys"]

#: The 64-bit golden-ratio increment of splitmix64 (also spreads lanes of one key apart).
GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def mix64(z: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser: a bijective avalanche hash of uint64 values (any shape)."""
    z = z + GOLDEN
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def unit_uniform(bits: np.ndarray) -> np.ndarray:
    """The top 53 bits of uint64 hashes as float64 in [0, 1), same shape."""
    return (bits >> np.uint64(11)).astype(np.float64) * (1.0 / 2**53)


def item_keys(seed: int, epoch: int, items: np.ndarray, *, salt: int = 0) -> np.ndarray:
    """One uint64 hash per item: ``mix64(mix64(mix64(seed ^ salt) ^ epoch) ^ item)``.

    Parameters
    ----------
    seed, epoch : int
        Non-negative (checked by the callers, which name their own parameter).
    items : ndarray of int64, shape (n_items,)
        Non-negative item indices.
    salt : int
        Separates one use's stream from another's (0: the online masks').

    Returns
    -------
    ndarray of uint64, shape (n_items,)
    """
    key = mix64(np.full(1, seed, dtype=np.uint64) ^ np.uint64(salt))
    key = mix64(key ^ np.uint64(epoch))
    return mix64(key ^ np.asarray(items).astype(np.uint64))
