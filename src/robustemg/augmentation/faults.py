"""The pool of faulted training copies and the per-item draw that reads it (pure index arithmetic).

The ``faults`` and ``faults+combined`` augmentations (:mod:`robustemg.faults.augment`
builds the pool: why a pool, which faults) let each training item of each epoch
read, with a probability, a faulted prepared copy of its segment instead of the
clean one. :class:`FaultPool` holds those copies and draws, per (seed, epoch,
item), whether an item is faulted and which copy it reads: a counter hash like the
online masks', so a batch's draw does not depend on batch composition or order and
a resumed run sees the same. The datasets of :mod:`robustemg.training.datasets`
gather from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .counter_hash import item_keys, mix64, unit_uniform

__all__ = ["FaultPool"]


@dataclass(frozen=True, eq=False)
class FaultPool:
    """Faulted, prepared copies of the training segments and the per-item draw that reads them.

    Attributes
    ----------
    emg : ndarray of float32, shape (pool * n_segments, n_grids, n_samples, rows, cols)
        Entry ``slot * n_segments + segment``: the segment with its slot's fault,
        prepared like the clean array (read-only).
    fault : ndarray of object (str), shape (pool, n_segments)
        Each entry's fault type.
    rate : ndarray of float64, shape (pool, n_segments)
        Each entry's contact rate.
    contacts : ndarray of bool, shape (pool, n_segments, n_grids, rows, cols)
        The faulty contacts (the drawn mask, plus bridge partners).
    affected : ndarray of bool, shape (pool, n_segments, n_grids, rows, cols)
        The channels the fault reaches (where ``emg`` differs from the clean segment).
    params : list of list of dict
        ``params[slot][segment]``: the drawn parameters (:attr:`FaultedSignal.params`).
    seeds : ndarray of uint64, shape (pool, n_segments)
        The seed each entry was faulted with.
    probability : float
        Chance an item is faulted.
    seed : int
        Seed of the per-item draws.
    """

    emg: np.ndarray
    fault: np.ndarray
    rate: np.ndarray
    contacts: np.ndarray
    affected: np.ndarray
    params: list
    seeds: np.ndarray
    probability: float
    seed: int

    @property
    def n_slots(self) -> int:
        return self.fault.shape[0]

    @property
    def n_segments(self) -> int:
        return self.fault.shape[1]

    def draw(self, epoch: int, items: np.ndarray) -> np.ndarray:
        """The pool slot each item reads at ``epoch``, or -1 for a clean item.

        Parameters
        ----------
        epoch : int
        items : array_like of int, shape (n_items,)
            Dataset item indices.

        Returns
        -------
        ndarray of int64, shape (n_items,)
            -1 (clean, with probability ``1 - probability``) or a slot in ``0..pool-1``.
        """
        items = np.asarray(items, dtype=np.int64)
        # Salted apart from the online masks' stream, so the two are never the same draw.
        keys = item_keys(self.seed, epoch, items, salt=0xFA017A06)  # (n_items,)
        hit = unit_uniform(keys) < self.probability
        slot = np.minimum((unit_uniform(mix64(keys ^ np.uint64(1))) * self.n_slots).astype(np.int64),
                          self.n_slots - 1)
        return np.where(hit, slot, -1)

    def entry(self, slot: np.ndarray, segment: np.ndarray) -> np.ndarray:
        """Rows of :attr:`emg` of (slot, segment) pairs, int64 of their broadcast shape."""
        return np.asarray(slot, dtype=np.int64) * self.n_segments + np.asarray(segment, dtype=np.int64)

    def fixed_selection(self) -> np.ndarray:
        """Entries kept by one draw per entry with ``probability``: the fixed space a closed-form fit uses.

        Returns
        -------
        ndarray of int64, shape (n_kept,)
            Rows of :attr:`emg`, ascending.
        """
        rng = np.random.default_rng([self.seed, 0xC105ED])
        return np.flatnonzero(rng.random(self.emg.shape[0]) < self.probability)

    @property
    def nbytes(self) -> int:
        """Bytes of the faulted arrays (what the pool adds to a run's memory)."""
        return int(self.emg.nbytes)
