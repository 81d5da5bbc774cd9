"""Lazily augmented datasets: every item is index arithmetic into one prepared array.

The augmented input space of the paper (segments x windows x 9 shift patches x
mask copies) is never materialised. An item index is decoded into its
coordinates arithmetically (mixed radix, no per-item tables), and a batch is
gathered in one fancy-indexing operation from a strided, read-only view of the
prepared array whose axes are exactly those coordinates; masks are applied to
the gathered batch.

Item order
----------
``WindowDataset``: ``item = ((copy * n_segments + segment) * n_offsets + offset)
* n_windows + window``, i.e. copy slowest, window fastest. All items of one mask
copy form one contiguous block, so per-mask accuracies are block means.

``SegmentDataset``: ``item = (copy * n_segments + segment) * n_offsets + offset``.

``SpanDataset``: ``item = ((copy * n_segments + segment) * n_offsets + offset)
* n_spans + span``; with one window per span it is ``WindowDataset``'s order, with
every window in one span ``SegmentDataset``'s.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import NamedTuple, cast

import numpy as np
import torch
from numpy.lib.stride_tricks import as_strided
from torch.utils.data import Dataset

from ..augmentation.faults import FaultPool
from ..augmentation.masks import (
    PATCH_SIZE,
    OnlineMasks,
    Size,
    expand_masks,
    patch_shape,
    resolve_offsets,
)
from ..data.segments import Segments
from ..data.windows import n_windows

# OnlineMasks lives in augment (a pure function of seeds); re-exported for dataset users.
__all__ = [
    "ItemIndex",
    "WindowDataset",
    "SegmentDataset",
    "SpanDataset",
    "span_starts",
    "BatchLoader",
    "OnlineMasks",
]


class ItemIndex(NamedTuple):
    """Coordinates of dataset items, each an int64 array of shape (n_items,).

    ``window`` is all zeros for :class:`SegmentDataset` (an item is a whole segment)
    and the span number for :class:`SpanDataset`.
    """

    copy: np.ndarray
    segment: np.ndarray
    offset: np.ndarray
    window: np.ndarray


class _PatchDataset(Dataset):
    """Shared machinery: validation, masks, offsets, online masks, epochs, decoding.

    Subclasses define ``_radix`` (the mixed-radix shape of the item space),
    ``_gather`` and ``_labels``.
    """

    # Set by each subclass's __init__: the item space's mixed-radix shape, and the
    # strided view of the fault pool's segments (None without a pool).
    _radix: tuple[int, ...]
    _fault_view: np.ndarray | None

    def __init__(
        self,
        segments: Segments,
        window_samples: int,
        step_samples: int,
        *,
        masks: np.ndarray | None,
        offsets: str | Sequence[tuple[int, int]],
        online: OnlineMasks | None,
        patch_size: Size,
        faults: FaultPool | None = None,
    ) -> None:
        if not isinstance(segments, Segments):
            raise ValueError(
                f"segments: expected robustemg.data.Segments, got {type(segments).__name__}"
            )
        if segments.context_samples != 0:
            raise ValueError(
                f"segments.context_samples={segments.context_samples}: expected prepared "
                f"segments (context cropped, context_samples == 0)"
            )
        if segments.emg.dtype != np.float32:
            # Converting here would silently copy the whole subject.
            raise ValueError(f"segments.emg: expected float32, got {segments.emg.dtype}")
        self.segments = segments
        self.window_samples = int(window_samples)
        self.step_samples = int(step_samples)
        self.n_windows = n_windows(segments.n_samples, self.window_samples, self.step_samples)
        # The patch shape, (rows, cols): an int patch_size is square (the paper's 6).
        self.patch = patch_shape(patch_size, "patch_size")
        self.patch_size = self.patch[0] if self.patch[0] == self.patch[1] else self.patch
        grid = segments.emg.shape[-2:]
        self.offsets = resolve_offsets(offsets, grid, self.patch)
        offset_array = np.asarray(self.offsets, dtype=np.int64)  # (n_offsets, 2)
        self._offset_row, self._offset_col = offset_array[:, 0], offset_array[:, 1]
        # Patch positions per axis (rows, cols) of the strided view.
        self._span = (grid[0] - self.patch[0] + 1, grid[1] - self.patch[1] + 1)

        n_grids = segments.n_grids
        if masks is None:
            masks = np.zeros((1, n_grids, *self.patch), dtype=bool)
        masks = expand_masks(masks, n_grids)
        if masks.shape[0] < 1 or masks.shape[-2:] != self.patch:
            raise ValueError(
                f"masks: expected shape (n_copies >= 1, {n_grids}, {self.patch[0]}, "
                f"{self.patch[1]}) for the patch ('augment.patch'), got {masks.shape}"
            )
        if online is not None:
            if not isinstance(online, OnlineMasks):
                raise ValueError(
                    f"online: expected OnlineMasks or None, got {type(online).__name__}"
                )
            if masks.shape[0] != 1 or masks.any():
                raise ValueError(
                    f"online masks replace the copy masks: expected masks=None or one clean "
                    f"copy, got {masks.shape[0]} copies with {int(masks.sum())} dropped electrodes"
                )
            if online.shape != self.patch:
                raise ValueError(f"online.size={online.size} != patch_size={self.patch_size}")
        masks.setflags(write=False)
        self.masks = masks
        self.online = online
        if faults is not None:
            if not isinstance(faults, FaultPool):
                raise ValueError(f"faults: expected a FaultPool or None, got {type(faults).__name__}")
            if faults.n_segments != segments.n_segments or faults.emg.shape[1:] != segments.emg.shape[1:]:
                raise ValueError(
                    f"faults: a pool of {faults.n_segments} segments {faults.emg.shape[1:]} for "
                    f"{segments.n_segments} segments {segments.emg.shape[1:]}; build it from these segments"
                )
        self.faults = faults
        # The batch is only multiplied by a mask when one of its copies drops something.
        # cast: any(axis=1) of a 2-D array is an array (numpy's stubs allow a scalar).
        self._copy_dropped = cast(np.ndarray, masks.reshape(masks.shape[0], -1).any(
            axis=1
        ))  # (n_copies, G*s*s) -> (n_copies,)
        self.epoch = 0

    # ------------------------------------------------------------------ sizes

    @property
    def n_copies(self) -> int:
        return self.masks.shape[0]

    @property
    def n_segments(self) -> int:
        return self.segments.n_segments

    @property
    def n_offsets(self) -> int:
        return len(self.offsets)

    @property
    def n_grids(self) -> int:
        return self.segments.n_grids

    def __len__(self) -> int:
        return math.prod(self._radix)

    def set_epoch(self, epoch: int) -> None:
        """Epoch used by ``__getitem__`` and ``get_batch`` when none is passed (online masks)."""
        if not isinstance(epoch, int | np.integer) or epoch < 0:
            raise ValueError(f"epoch must be a non-negative int, got {epoch!r}")
        self.epoch = int(epoch)

    # ------------------------------------------------------------------ indices

    def _check_indices(self, indices) -> np.ndarray:
        idx = np.asarray(indices)
        if idx.ndim != 1 or not (idx.size == 0 or np.issubdtype(idx.dtype, np.integer)):
            raise ValueError(
                f"indices: expected a 1-D sequence of ints, got shape {idx.shape}, dtype {idx.dtype}"
            )
        idx = idx.astype(np.int64, copy=True)
        n = len(self)
        idx[idx < 0] += n  # Python-style negative indices
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            bad = idx[(idx < 0) | (idx >= n)][0]
            raise IndexError(f"item index {bad} out of range for a dataset of {n} items")
        return idx

    def decode(self, indices) -> ItemIndex:
        """Coordinates (copy, segment, offset, window) of item indices, see the module docstring."""
        idx = self._check_indices(indices)
        coords = []
        for base in reversed(self._radix[1:]):
            coords.append(idx % base)
            idx = idx // base
        coords.append(idx)
        coords.reverse()
        if len(coords) == 3:  # segment items have no window axis
            coords.append(np.zeros_like(coords[0]))
        return ItemIndex(*coords)

    def encode(self, copy, segment, offset, window=0) -> np.ndarray:
        """Item indices of coordinates (broadcast int arrays); inverse of :meth:`decode`."""
        parts = [copy, segment, offset, window][: len(self._radix)]
        arrays = np.broadcast_arrays(*(np.asarray(p, dtype=np.int64) for p in parts))
        for name, a, base in zip(ItemIndex._fields, arrays, self._radix, strict=False):
            if a.size and (a.min() < 0 or a.max() >= base):
                raise IndexError(f"{name} index out of range [0, {base}): got {a.min()}..{a.max()}")
        idx = np.zeros(arrays[0].shape, dtype=np.int64)
        for a, base in zip(arrays, self._radix, strict=True):
            idx = idx * base + a
        return idx

    # ------------------------------------------------------------------ batches

    def _gather(self, where: ItemIndex, view: np.ndarray | None = None) -> np.ndarray:
        """The patches of items ``where`` (from ``view``, default the segments' strided view)."""
        raise NotImplementedError  # pragma: no cover - each subclass has its own

    def _labels(self, where: ItemIndex) -> np.ndarray:
        """The gesture labels of items ``where``."""
        raise NotImplementedError  # pragma: no cover - each subclass has its own

    def _batch_masks(self, idx: np.ndarray, copy: np.ndarray, epoch: int) -> np.ndarray | None:
        """Masks of the batch, bool (B, n_grids, s, s), or None if nothing is dropped."""
        if self.online is not None:
            return self.online.masks(epoch, idx, self.n_grids)
        if not self._copy_dropped[copy].any():
            return None
        return self.masks[copy]

    def get_batch(self, indices, *, epoch: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Build a batch in one gather.

        Parameters
        ----------
        indices : sequence of int, shape (B,)
            Item indices (negative ones count from the end).
        epoch : int, optional
            Epoch for online masks; defaults to :attr:`epoch` (see :meth:`set_epoch`).

        Returns
        -------
        x : torch.Tensor, float32
            See the subclass for the shape; masked electrodes are zero.
        y : torch.Tensor, int64
            Gesture labels.
        """
        epoch = self.epoch if epoch is None else epoch
        idx = self._check_indices(indices)
        where = self.decode(idx)
        x = self._gather(where)  # a new C-contiguous array, safe to mask in place
        masks = self._batch_masks(idx, where.copy, epoch)
        if self.faults is not None:
            slot = self.faults.draw(epoch, idx)  # (B,), -1 = clean
            hit = np.flatnonzero(slot >= 0)
            if hit.size:
                # A faulted item reads its segment's faulted copy; its copy's zero mask does not
                # apply (each item carries one kind of failure).
                sub = ItemIndex(*(c[hit] for c in where))
                entry = self.faults.entry(slot[hit], sub.segment)
                x[hit] = self._gather(sub._replace(segment=entry), self._fault_view)
                if masks is not None:
                    masks = masks.copy()
                    masks[hit] = False
        if masks is not None:
            keep = ~masks[:, :, None]  # (B, G, s, s) -> (B, G, 1, s, s): the whole window
            np.multiply(x, keep, out=x)
        return torch.from_numpy(x), torch.from_numpy(self._labels(where))

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        if not isinstance(index, int | np.integer):
            raise TypeError(
                f"index must be an int, got {type(index).__name__}; use get_batch for many"
            )
        x, y = self.get_batch([int(index)])
        return x[0], y[0]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(subject={self.segments.subject!r}, n_items={len(self)}, "
            f"n_copies={self.n_copies}, n_segments={self.n_segments}, n_offsets={self.n_offsets}, "
            f"n_windows={self.n_windows}, window_samples={self.window_samples}, "
            f"step_samples={self.step_samples}, online={self.online is not None})"
        )


class WindowDataset(_PatchDataset):
    """Every (mask copy, segment, shift offset, window) of the augmented input space.

    Parameters
    ----------
    segments : Segments
        Prepared segments (``context_samples == 0``), emg float32
        (n_segments, n_grids, n_samples, rows, cols) (the database: 8 x 8).
    window_samples, step_samples : int
        Window length and step (410 and 20 at 2048 Hz, see
        :func:`robustemg.data.windows.window_params`).
    masks : None or bool array, shape (n_copies, n_grids, p, q) or (n_copies, p, q)
        One mask per copy (True = dropped); None = one clean copy. See
        :func:`robustemg.augmentation.masks.training_masks`.
    offsets : "all", "center" or list of (row, col)
        Shift patches (:func:`robustemg.augmentation.masks.resolve_offsets`).
    online : OnlineMasks, optional
        Draw a fresh mask per item and epoch instead of copy masks (then
        ``masks`` must be None or one clean copy).
    patch_size : int or (int, int)
        The patch ``(p, q)``: rows and columns (an int: square; the paper's 6).
    faults : FaultPool, optional
        Faulted prepared copies of ``segments``
        (:func:`robustemg.faults.augment.build_fault_pool`): each item of each
        epoch is read from one of them with the pool's probability (its copy's mask
        then does not apply); items drawn clean are the unfaulted ones bit for bit.

    Notes
    -----
    Items are ordered copy, segment, offset, window (window fastest); see the
    module docstring. ``get_batch`` returns ``x`` float32
    ``(B, n_grids, window_samples, p, q)`` and ``y`` int64 ``(B,)``; an item
    is ``x`` ``(n_grids, window_samples, s, s)`` and a scalar ``y``.
    """

    def __init__(
        self,
        segments: Segments,
        window_samples: int,
        step_samples: int,
        *,
        masks: np.ndarray | None = None,
        offsets: str | Sequence[tuple[int, int]] = "all",
        online: OnlineMasks | None = None,
        patch_size: Size = PATCH_SIZE,
        faults: FaultPool | None = None,
    ) -> None:
        super().__init__(
            segments,
            window_samples,
            step_samples,
            masks=masks,
            offsets=offsets,
            online=online,
            patch_size=patch_size,
            faults=faults,
        )
        self._radix = (self.n_copies, self.n_segments, self.n_offsets, self.n_windows)
        self._view = self._strided(segments.emg)
        self._fault_view = None if faults is None else self._strided(faults.emg)

    def _strided(self, emg: np.ndarray) -> np.ndarray:
        """The read-only strided view of ``emg`` (S', G, T, rows, cols) whose axes are item coordinates."""
        s_seg, s_grid, s_time, s_row, s_col = emg.strides
        p, q = self.patch
        # view[segment, window, row0, col0, grid, t, i, j]
        #   = emg[segment, grid, window * step + t, row0 + i, col0 + j]
        # Overlapping windows and patches share memory; read-only so that no
        # write can reach the prepared array through it.
        return as_strided(
            emg,
            shape=(
                emg.shape[0],
                self.n_windows,
                *self._span,
                self.n_grids,
                self.window_samples,
                p,
                q,
            ),
            strides=(s_seg, self.step_samples * s_time, s_row, s_col, s_grid, s_time, s_row, s_col),
            writeable=False,
        )

    def _gather(self, where: ItemIndex, view: np.ndarray | None = None) -> np.ndarray:
        row, col = self._offset_row[where.offset], self._offset_col[where.offset]
        view = self._view if view is None else view
        return view[where.segment, where.window, row, col]  # (B, G, W, s, s)

    def _labels(self, where: ItemIndex) -> np.ndarray:
        return self.segments.gesture[where.segment].astype(np.int64)  # (B,)


class SegmentDataset(_PatchDataset):
    """Every (mask copy, segment, shift offset): whole segments for sequence-mode models.

    Parameters are those of :class:`WindowDataset`; ``window_samples`` and
    ``step_samples`` only set how many window labels an item carries.

    Notes
    -----
    ``get_batch`` returns ``x`` float32 ``(B, n_grids, n_samples, s, s)`` and
    ``y`` int64 ``(B, n_windows)`` (the segment's gesture for each window, as
    :meth:`robustemg.models` ``forward_windows`` scores them).
    """

    def __init__(
        self,
        segments: Segments,
        *,
        window_samples: int,
        step_samples: int,
        masks: np.ndarray | None = None,
        offsets: str | Sequence[tuple[int, int]] = "all",
        online: OnlineMasks | None = None,
        patch_size: Size = PATCH_SIZE,
        faults: FaultPool | None = None,
    ) -> None:
        super().__init__(
            segments,
            window_samples,
            step_samples,
            masks=masks,
            offsets=offsets,
            online=online,
            patch_size=patch_size,
            faults=faults,
        )
        self._radix = (self.n_copies, self.n_segments, self.n_offsets)
        self._view = self._strided(segments.emg)
        self._fault_view = None if faults is None else self._strided(faults.emg)

    def _strided(self, emg: np.ndarray) -> np.ndarray:
        """The read-only strided view of ``emg`` (S', G, T, rows, cols) whose axes are item coordinates."""
        s_seg, s_grid, s_time, s_row, s_col = emg.strides
        p, q = self.patch
        # view[segment, row0, col0, grid, t, i, j] = emg[segment, grid, t, row0 + i, col0 + j]
        return as_strided(
            emg,
            shape=(emg.shape[0], *self._span, self.n_grids, emg.shape[2], p, q),
            strides=(s_seg, s_row, s_col, s_grid, s_time, s_row, s_col),
            writeable=False,
        )

    def _gather(self, where: ItemIndex, view: np.ndarray | None = None) -> np.ndarray:
        row, col = self._offset_row[where.offset], self._offset_col[where.offset]
        view = self._view if view is None else view
        return view[where.segment, row, col]  # (B, G, T, s, s)

    def _labels(self, where: ItemIndex) -> np.ndarray:
        gesture = self.segments.gesture[where.segment].astype(np.int64)  # (B,)
        return np.repeat(gesture[:, None], self.n_windows, axis=1)  # (B, n_windows)


def span_starts(n_windows: int, span_windows: int) -> np.ndarray:
    """First window of each span when ``n_windows`` windows are tiled by spans of ``span_windows``.

    Spans start every ``span_windows`` windows; the last one is moved back so that it
    ends at the last window (every span has the same length, every window is in a
    span, and the windows of the last, overlapping span are counted twice per epoch
    when ``span_windows`` does not divide ``n_windows``).

    Returns
    -------
    numpy.ndarray, int64, shape (ceil(n_windows / span_windows),)
    """
    if isinstance(span_windows, bool) or not isinstance(span_windows, int | np.integer):
        raise ValueError(f"span_windows must be an int, got {span_windows!r}")
    if not 1 <= span_windows <= n_windows:
        raise ValueError(
            f"span_windows={span_windows}: expected 1..{n_windows} (the windows of a segment)"
        )
    count = -(-n_windows // span_windows)
    return np.minimum(np.arange(count, dtype=np.int64) * span_windows, n_windows - span_windows)


class SpanDataset(_PatchDataset):
    """Every (mask copy, segment, shift offset, span): runs of consecutive windows.

    A span is ``span_windows`` consecutive windows of one segment under one patch and
    one mask, as one stretch of samples, so that a model's ``forward_windows`` scores
    all of them from one trunk pass while a batch holds many distinct (segment,
    patch, mask) items. ``span_windows=1`` gives :class:`WindowDataset`'s items and
    batches, ``span_windows=n_windows`` :class:`SegmentDataset`'s (the span is then
    the whole segment, trailing samples included).

    Parameters
    ----------
    segments : Segments
    window_samples, step_samples : int
    span_windows : int
        Windows per span, 1..n_windows; spans tile each segment as
        :func:`span_starts` says.
    masks, offsets, online, patch_size, faults
        As for :class:`WindowDataset`.

    Notes
    -----
    ``get_batch`` returns ``x`` float32 ``(B, n_grids, span_samples, s, s)`` with
    ``span_samples = (span_windows - 1) * step_samples + window_samples`` (or
    ``n_samples`` when a span is the whole segment) and ``y`` int64 ``(B,
    span_windows)``.
    """

    def __init__(
        self,
        segments: Segments,
        *,
        window_samples: int,
        step_samples: int,
        span_windows: int,
        masks: np.ndarray | None = None,
        offsets: str | Sequence[tuple[int, int]] = "all",
        online: OnlineMasks | None = None,
        patch_size: Size = PATCH_SIZE,
        faults: FaultPool | None = None,
    ) -> None:
        super().__init__(
            segments,
            window_samples,
            step_samples,
            masks=masks,
            offsets=offsets,
            online=online,
            patch_size=patch_size,
            faults=faults,
        )
        self.starts = span_starts(self.n_windows, span_windows)  # (n_spans,) first windows
        self.span_windows = int(span_windows)
        if self.span_windows == self.n_windows:
            self.span_samples = segments.n_samples  # the whole segment, as sequence mode sees it
        else:
            self.span_samples = (self.span_windows - 1) * self.step_samples + self.window_samples
        self._radix = (self.n_copies, self.n_segments, self.n_offsets, self.n_spans)
        self._view = self._strided(segments.emg)
        self._fault_view = None if faults is None else self._strided(faults.emg)

    def _strided(self, emg: np.ndarray) -> np.ndarray:
        """The read-only strided view of ``emg`` (S', G, T, rows, cols) whose axes are item coordinates."""
        s_seg, s_grid, s_time, s_row, s_col = emg.strides
        p, q = self.patch
        n_positions = self.n_windows - self.span_windows + 1  # possible first windows
        # view[segment, first, row0, col0, grid, t, i, j]
        #   = emg[segment, grid, first * step + t, row0 + i, col0 + j]
        return as_strided(
            emg,
            shape=(
                emg.shape[0],
                n_positions,
                *self._span,
                self.n_grids,
                self.span_samples,
                p,
                q,
            ),
            strides=(s_seg, self.step_samples * s_time, s_row, s_col, s_grid, s_time, s_row, s_col),
            writeable=False,
        )

    @property
    def n_spans(self) -> int:
        """Spans per (copy, segment, offset)."""
        return len(self.starts)

    def _gather(self, where: ItemIndex, view: np.ndarray | None = None) -> np.ndarray:
        row, col = self._offset_row[where.offset], self._offset_col[where.offset]
        first = self.starts[where.window]  # the span number's first window
        view = self._view if view is None else view
        return view[where.segment, first, row, col]  # (B, G, span_samples, s, s)

    def _labels(self, where: ItemIndex) -> np.ndarray:
        gesture = self.segments.gesture[where.segment].astype(np.int64)  # (B,)
        return np.repeat(gesture[:, None], self.span_windows, axis=1)  # (B, span_windows)

    def __repr__(self) -> str:
        return super().__repr__()[:-1] + f", span_windows={self.span_windows})"


class BatchLoader:
    """Batches of a dataset via its vectorised ``get_batch``, reproducible per (seed, epoch).

    Parameters
    ----------
    dataset : WindowDataset or SegmentDataset (anything with ``__len__`` and ``get_batch``)
    batch_size : int
    shuffle : bool
        Draw the epoch's items in a random order (without replacement) from
        ``np.random.default_rng([seed, epoch])``; otherwise in item order.
    seed : int
        Non-negative seed of the shuffle.
    drop_last : bool
        Drop a final batch smaller than ``batch_size``.
    max_batches : int, optional
        Cap on batches per epoch; the epoch then covers ``max_batches *
        batch_size`` items drawn without replacement (a different random subset
        each epoch when shuffling).

    Notes
    -----
    Call :meth:`set_epoch` before iterating each epoch (it also sets the
    dataset's epoch, which drives online masks); iterating does not advance it.
    So the batches of an epoch are a function of (seed, epoch) and a resumed
    run sees the same ones.
    """

    def __init__(
        self,
        dataset,
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = False,
        max_batches: int | None = None,
    ) -> None:
        if not isinstance(batch_size, int | np.integer) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        if not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        if max_batches is not None and (
            not isinstance(max_batches, int | np.integer) or max_batches < 1
        ):
            raise ValueError(f"max_batches must be None or a positive int, got {max_batches!r}")
        self.dataset = dataset
        self.batch_size = int(batch_size)
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.drop_last = bool(drop_last)
        self.max_batches = max_batches
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose order (and online masks) the next iteration uses."""
        if not isinstance(epoch, int | np.integer) or epoch < 0:
            raise ValueError(f"epoch must be a non-negative int, got {epoch!r}")
        self.epoch = int(epoch)
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(self.epoch)

    def __len__(self) -> int:
        n_items = len(self.dataset)
        full = n_items // self.batch_size if self.drop_last else -(-n_items // self.batch_size)
        return full if self.max_batches is None else min(full, self.max_batches)

    def indices(self) -> np.ndarray:
        """Item indices of this epoch in batch order, shape ``(n_used,)``.

        int64, or int32 when a whole shuffled epoch of fewer than 2**31 items is
        kept (half the memory; ``get_batch`` widens each batch).
        """
        n_items = len(self.dataset)
        n_used = min(n_items, len(self) * self.batch_size)
        if not self.shuffle:
            return np.arange(n_used, dtype=np.int64)
        rng = np.random.default_rng([self.seed, self.epoch])
        if n_used <= n_items // 50:
            # A small subset of a huge space: numpy's set-based sampler, O(n_used) memory.
            return rng.choice(n_items, size=n_used, replace=False, shuffle=True).astype(np.int64)
        # Shuffle compact indices in place: 4 bytes per item rather than
        # permutation()'s 8, half the memory of an epoch's order.
        dtype = np.int32 if n_items < 2**31 else np.int64
        order = np.arange(n_items, dtype=dtype)
        rng.shuffle(order)
        return order[:n_used]

    def __iter__(self) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        order = self.indices()
        for start in range(0, order.size, self.batch_size):
            yield self.dataset.get_batch(order[start : start + self.batch_size], epoch=self.epoch)

    def __repr__(self) -> str:
        return (
            f"BatchLoader(n_batches={len(self)}, batch_size={self.batch_size}, "
            f"shuffle={self.shuffle}, seed={self.seed}, epoch={self.epoch}, "
            f"drop_last={self.drop_last}, max_batches={self.max_batches})"
        )
