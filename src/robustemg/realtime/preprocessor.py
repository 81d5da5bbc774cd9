"""Causal preprocessing of a raw stream: band-pass with carried filter state, z-score, rectify, crop.

The offline pipeline (:func:`robustemg.preprocessing.prepare.load_prepared_subject`) filters
each segment with a zero-phase Butterworth band-pass (``sosfiltfilt``), which needs
the future of the signal. A stream cannot do that, so :class:`CausalPreprocessor`
runs the causal filter of the same design (:func:`robustemg.preprocessing.prepare.bandpass_sos`)
through ``scipy.signal.sosfilt`` with a state per channel carried from chunk to
chunk. Its magnitude response is the square root of the offline one's and its phase
is not zero: a model trained offline sees slightly different filtering when
streamed. Then the z-score with the training statistics, the absolute value, and the
6x6 patch at the decoder's offset; only the patch's channels are filtered.

Bad samples. A NaN or infinite sample, or one that drives a channel's preprocessed
value beyond ``max_abs_z`` training standard deviations (a saturated or corrupt
reading, e.g. 1e300), would poison the recursive filter state for every later
output. Such a channel's chunk is withheld from the filter (its state moves on as if
the channel had held its last good raw sample) and its preprocessed output is zeroed
for the chunk: the electrode is treated as dropped, which is what the dropout
augmentation trained the models for. It is back as soon as a chunk of it is good.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

from ..augmentation.masks import GRID_SIZE, PATCH_SIZE, patch_shape
from ..preprocessing.prepare import bandpass_sos

__all__ = ["DEFAULT_MAX_ABS_Z", "CausalPreprocessor", "check_chunk"]

#: Preprocessed values beyond this many training standard deviations mark their
#: channel's chunk as out of range. Real EMG stays within tens of standard
#: deviations; this only catches readings no electrode can produce, while keeping
#: everything the model sees far from float32 overflow.
DEFAULT_MAX_ABS_Z = 1e6


def check_chunk(
    chunk, n_grids: int, what: str = "chunk", grid: tuple[int, int] = (GRID_SIZE, GRID_SIZE)
) -> np.ndarray:
    """``chunk`` as an array of real numbers ``(n_grids, n_samples, rows, cols)``, or a clear error.

    ``grid`` is ``(rows, cols)`` of the stream's grids (the database: 8 x 8).

    Raises
    ------
    TypeError
        For complex, boolean, object, string or other non-numeric samples.
    ValueError
        For another shape.
    """
    chunk = np.asarray(chunk)
    if chunk.dtype.kind not in "fiu":
        raise TypeError(
            f"{what} has dtype {chunk.dtype}; expected real samples (a float or integer array)"
        )
    if chunk.ndim != 4 or chunk.shape[0] != n_grids or chunk.shape[2:] != tuple(grid):
        raise ValueError(
            f"{what} has shape {chunk.shape}; expected (n_grids={n_grids}, n_samples, "
            f"{grid[0]}, {grid[1]})"
        )
    return chunk


class CausalPreprocessor:
    """Causal band-pass, z-score and rectification of one patch's channels, chunk by chunk.

    Parameters
    ----------
    n_grids : int
        Electrode grids of the stream.
    fs : float
        Sampling rate in Hz.
    mean, std : array_like, shape (n_grids, rows, cols)
        Z-score statistics of the prepared training data (finite, ``std > 0``);
        their shape is the stream's grids (the database: 8 x 8).
    offset : (int, int)
        Row and column of the patch in the grids (resolved).
    low_hz, high_hz : float
        Band-pass edges in Hz.
    order : int
        Butterworth order of each edge.
    max_abs_z : float
        Preprocessed values beyond this mark the channel's chunk as out of range.
    patch : int or (int, int)
        The patch ``(p, q)`` (an int: square; the paper's 6x6).
    rectified : bool
        Take the absolute value (the networks' input); False keeps the signed z-score
        (the LDA's: zero crossings need the sign).

    Attributes
    ----------
    dropped : ndarray of bool, shape (n_grids, p, q)
        The patch electrodes zeroed in the last chunk (bad samples).
    dropped_chunks : ndarray of int64, shape (n_grids, p, q)
        Chunks each patch electrode was zeroed in since the last :meth:`reset`.
    """

    def __init__(
        self,
        *,
        n_grids: int,
        fs: float,
        mean,
        std,
        offset: tuple[int, int],
        low_hz: float,
        high_hz: float,
        order: int,
        max_abs_z: float = DEFAULT_MAX_ABS_Z,
        patch: int | tuple[int, int] = PATCH_SIZE,
        rectified: bool = True,
    ):
        mean, std = np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)
        if mean.ndim != 3 or mean.shape[0] != n_grids:
            want = (n_grids, *mean.shape[-2:]) if mean.ndim >= 2 else "(n_grids, rows, cols)"
            raise ValueError(f"mean has shape {mean.shape}; expected {want} (n_grids, rows, cols)")
        expected = mean.shape
        for name, value in (("mean", mean), ("std", std)):
            if value.shape != expected:
                raise ValueError(f"{name} has shape {value.shape}; expected {expected}")
            if not np.isfinite(value).all():
                raise ValueError(f"{name} has non-finite values; expected finite statistics")
        if (std <= 0).any():
            raise ValueError(f"std has {(std <= 0).sum()} value(s) <= 0; expected positive stds")
        if isinstance(max_abs_z, bool) or not isinstance(max_abs_z, int | float) or not (
            max_abs_z > 0 and not math.isnan(max_abs_z)
        ):
            raise ValueError(f"max_abs_z={max_abs_z!r}: expected a positive number")
        self.n_grids = n_grids
        self.grid = (int(expected[1]), int(expected[2]))
        self.patch = patch_shape(patch, "patch")
        r, c = offset
        if not (0 <= r <= self.grid[0] - self.patch[0] and 0 <= c <= self.grid[1] - self.patch[1]):
            raise ValueError(
                f"offset {tuple(offset)}: the {self.patch[0]}x{self.patch[1]} patch leaves the "
                f"{self.grid[0]}x{self.grid[1]} grid"
            )
        self.offset = offset
        self.max_abs_z = float(max_abs_z)
        self.rectified = bool(rectified)
        self.sos = bandpass_sos(fs, low_hz, high_hz, order)
        p, q = self.patch
        sl = (slice(None), slice(r, r + p), slice(c, c + q))
        # Channel order (grid, row, col) of the patch, as the chunks are flattened.
        self.mean = mean[sl].reshape(-1)
        self.std = std[sl].reshape(-1)
        self.reset()

    def reset(self) -> None:
        """Forget the stream: filter state, held samples and the dropped-electrode counts."""
        n_channels = self.mean.size
        self._zi: np.ndarray | None = None  # (sections, 2, channels) once a chunk arrived
        self._started = np.zeros(n_channels, dtype=bool)  # channel has a filter state
        self._held = np.zeros(n_channels)  # last raw sample of each channel's last good chunk
        shape = (self.n_grids, *self.patch)
        self.dropped = np.zeros(shape, dtype=bool)
        self.dropped_chunks = np.zeros(shape, dtype=np.int64)

    def __call__(self, chunk, *, signed: bool = False) -> np.ndarray:
        """Causally filter, z-score, rectify and crop one raw chunk, advancing the filter state.

        Parameters
        ----------
        chunk : array_like, shape (n_grids, n_samples, rows, cols)
            Raw signal of all electrodes, real numbers.
        signed : bool
            Return the signed z-score even where ``rectified`` (an interpolation of
            flagged channels is made on the signed signal, then rectified).

        Returns
        -------
        ndarray of float32, shape (n_grids, n_samples, p, q)
            The patch, preprocessed; finite, with the electrodes of :attr:`dropped` zero.

        Raises
        ------
        TypeError, ValueError
            As :func:`check_chunk`.
        """
        chunk = check_chunk(chunk, self.n_grids, grid=self.grid)
        n = chunk.shape[1]
        r, c = self.offset
        p, q = self.patch
        patch = chunk[:, :, r : r + p, c : c + q].astype(np.float64)  # (G, n, p, q)
        flat = patch.transpose(1, 0, 2, 3).reshape(n, -1)  # (n, G*p*q): time first for sosfilt
        if n == 0:
            self.dropped[:] = False
            return np.zeros((self.n_grids, 0, p, q), dtype=np.float32)
        if self._zi is None:
            self._zi = np.zeros((self.sos.shape[0], 2, flat.shape[1]))
        zi, fresh = self._zi, ~self._started
        if fresh.any():
            # Steady state for a channel's first sample: a DC offset does not ring.
            zi[:, :, fresh] = scipy.signal.sosfilt_zi(self.sos)[:, :, None] * flat[0, fresh]
        # Channels are filtered independently: a bad one cannot spoil the others.
        filtered, zf = scipy.signal.sosfilt(self.sos, flat, axis=0, zi=zi)
        with np.errstate(over="ignore", invalid="ignore"):
            z_signed = (filtered - self.mean) / self.std  # (n, G*p*q) float64
            magnitude = np.abs(z_signed)
            z = magnitude if self.rectified and not signed else z_signed
            good = np.isfinite(flat).all(axis=0) & (magnitude <= self.max_abs_z).all(axis=0)
        if not good.all():
            bad = ~good
            z[:, bad] = 0.0
            held = bad & self._started  # channels with a state to carry on
            if held.any():
                # Withhold the chunk: the state moves on as if the last good sample held.
                constant = np.broadcast_to(self._held[held], (n, int(held.sum())))
                _, zf[:, :, held] = scipy.signal.sosfilt(
                    self.sos, constant, axis=0, zi=zi[:, :, held]
                )
        self._zi = zf
        self._started |= good
        self._held[good] = flat[-1, good]
        self.dropped = ~good.reshape(self.n_grids, p, q)
        self.dropped_chunks += self.dropped
        out = z.astype(np.float32).reshape(n, self.n_grids, p, q)
        return np.ascontiguousarray(out.transpose(1, 0, 2, 3))
