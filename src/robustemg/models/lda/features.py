"""Hudgins' time-domain features and RMS per channel: the classic myoelectric feature set.

Per channel and window of samples ``x[0..W-1]``:

- ``mav``: mean absolute value, ``mean(|x_t|)``;
- ``wl``: waveform length, ``sum_t |x_{t+1} - x_t|`` (W - 1 differences);
- ``zc``: zero crossings, the ``t`` in ``0..W-2`` with ``x_t * x_{t+1} < 0`` and
  ``|x_t - x_{t+1}| >= zc_threshold``;
- ``ssc``: slope-sign changes, the ``t`` in ``1..W-2`` where ``x_t`` is a strict local
  extremum (``x_t > x_{t-1}`` and ``x_t > x_{t+1}``, or both ``<``) and
  ``|x_t - x_{t-1}| >= ssc_threshold`` or ``|x_t - x_{t+1}| >= ssc_threshold``;
- ``rms``: root mean square, ``sqrt(mean(x_t ** 2))``.

These are Hudgins et al.'s definitions (IEEE TBME 1993): the sign tests are strict and
the noise thresholds bound amplitude differences. With strict sign tests an all-zero
channel (a dropped electrode) has every feature exactly 0 whatever the thresholds, so
the features of a masked window are those of the clean window times the mask. (The
``(x_t - x_{t-1})(x_t - x_{t+1}) >= threshold`` form of SSC some libraries use counts
every sample of an all-zero channel when the threshold is 0.)

Two implementations: :func:`window_features` computes one window at a time (the
reference), :func:`sliding_features` every window of a sequence from running sums of
per-sample terms, O(n_samples) per channel instead of O(n_windows x window).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ...augmentation.masks import PATCH_SIZE, Size, expand_masks, patch_shape
from ...data.windows import n_windows

__all__ = [
    "FEATURE_NAMES",
    "N_FEATURES",
    "check_threshold",
    "window_features",
    "sliding_features",
    "grid_features",
    "patch_features",
    "keep_vectors",
]

#: Segments whose grid features are computed in one call (bounds the float64 temporaries).
CHUNK_SEGMENTS = 8

#: Feature order along the last axis of every feature array.
FEATURE_NAMES = ("mav", "wl", "zc", "ssc", "rms")
N_FEATURES = len(FEATURE_NAMES)


def check_threshold(name: str, value: object) -> float:
    """Return ``value`` as a float if it is a finite number >= 0, else raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
        math.isfinite(value) and value >= 0
    ):
        raise ValueError(f"{name} must be a finite number >= 0 (signal units), got {value!r}")
    return float(value)


def _per_sample_terms(
    x: torch.Tensor, zc_threshold: float, ssc_threshold: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The terms each feature sums over time, for a signal ``x`` of shape (..., T).

    Returns ``|x|`` and ``x**2`` (..., T), ``|diff|`` and the zero-crossing indicator
    (..., T-1) (term ``t`` is the pair ``t, t+1``), and the slope-sign-change indicator
    (..., T-2) (term ``t`` is the sample ``t+1`` with its two neighbours).
    """
    step = x[..., 1:] - x[..., :-1]  # (..., T-1): x_{t+1} - x_t
    big_step = step.abs()
    crossing = ((x[..., :-1] * x[..., 1:]) < 0) & (big_step >= zc_threshold)
    before, after = step[..., :-1], step[..., 1:]  # x_t - x_{t-1} and x_{t+1} - x_t at t = 1..T-2
    extremum = ((before > 0) & (after < 0)) | ((before < 0) & (after > 0))
    large = (big_step[..., :-1] >= ssc_threshold) | (big_step[..., 1:] >= ssc_threshold)
    return x.abs(), x * x, big_step, crossing, extremum & large


def window_features(
    x: torch.Tensor, *, zc_threshold: float = 0.0, ssc_threshold: float = 0.0
) -> torch.Tensor:
    """The features of whole windows, one window per row: the reference implementation.

    Parameters
    ----------
    x : torch.Tensor, shape (..., window_samples)
        Samples along the last axis; window_samples >= 3. Computed in float64.
    zc_threshold, ssc_threshold : float
        Noise thresholds (>= 0, in the signal's units).

    Returns
    -------
    torch.Tensor of float64, shape (..., 5)
        :data:`FEATURE_NAMES` in order.
    """
    if x.shape[-1] < 3:
        raise ValueError(f"windows need at least 3 samples for slope-sign changes, got {x.shape[-1]}")
    x = x.to(torch.float64)
    absolute, square, big_step, crossing, sign_change = _per_sample_terms(
        x, check_threshold("zc_threshold", zc_threshold), check_threshold("ssc_threshold", ssc_threshold)
    )
    return torch.stack(
        [
            absolute.mean(-1),
            big_step.sum(-1),
            crossing.sum(-1).to(torch.float64),
            sign_change.sum(-1).to(torch.float64),
            square.mean(-1).sqrt(),
        ],
        dim=-1,
    )


def _window_sums(terms: torch.Tensor, length: int, step: int, count: int) -> torch.Tensor:
    """Sums of ``terms`` (..., L) over ``[w * step, w * step + length)`` for w < count: (..., count)."""
    running = torch.cumsum(terms, dim=-1)
    running = torch.cat([torch.zeros_like(running[..., :1]), running], dim=-1)  # (..., L + 1)
    starts = torch.arange(count, device=terms.device) * step
    return running[..., starts + length] - running[..., starts]


def sliding_features(
    x: torch.Tensor,
    window_samples: int,
    step_samples: int,
    *,
    zc_threshold: float = 0.0,
    ssc_threshold: float = 0.0,
) -> torch.Tensor:
    """The features of every sliding window of sequences, from running sums.

    Window ``w`` covers samples ``[w * step_samples, w * step_samples + window_samples)``
    (:func:`robustemg.data.windows.window_starts`). Float sums are differences of float64
    cumulative sums, so they equal :func:`window_features` to rounding (about 1e-13
    relative for a 1.2 s segment); counts are exact (int64 sums). A channel that is zero
    over a window gives exactly 0 for every feature.

    Parameters
    ----------
    x : torch.Tensor, shape (..., n_samples)
        Computed in float64.
    window_samples, step_samples : int
        Window geometry; window_samples >= 3.
    zc_threshold, ssc_threshold : float
        As :func:`window_features`.

    Returns
    -------
    torch.Tensor of float64, shape (..., n_windows, 5)
    """
    if window_samples < 3:
        raise ValueError(f"window_samples must be >= 3 for slope-sign changes, got {window_samples}")
    count = n_windows(x.shape[-1], window_samples, step_samples)
    x = x.to(torch.float64)
    absolute, square, big_step, crossing, sign_change = _per_sample_terms(
        x, check_threshold("zc_threshold", zc_threshold), check_threshold("ssc_threshold", ssc_threshold)
    )
    w = window_samples
    mav = _window_sums(absolute, w, step_samples, count) / w
    wl = _window_sums(big_step, w - 1, step_samples, count)
    zc = _window_sums(crossing.to(torch.int64), w - 1, step_samples, count).to(torch.float64)
    ssc = _window_sums(sign_change.to(torch.int64), w - 2, step_samples, count).to(torch.float64)
    # Cancellation in the running sum can leave -1e-17 where the window is all zeros.
    rms = (_window_sums(square, w, step_samples, count) / w).clamp_min(0.0).sqrt()
    return torch.stack([mav, wl, zc, ssc, rms], dim=-1)  # (..., n_windows, 5)


def grid_features(
    emg: np.ndarray,
    window_samples: int,
    step_samples: int,
    *,
    zc_threshold: float,
    ssc_threshold: float,
    chunk_segments: int = CHUNK_SEGMENTS,
) -> np.ndarray:
    """Features of every window of every electrode of the whole grids.

    Parameters
    ----------
    emg : ndarray, shape (n_segments, n_grids, n_samples, rows, cols)
        Prepared (signed) segments (the database: 8 x 8 grids).
    window_samples, step_samples : int
    zc_threshold, ssc_threshold : float
    chunk_segments : int
        Segments per feature call.

    Returns
    -------
    ndarray of float64, shape (n_segments, n_windows, n_grids, rows, cols, 5)
    """
    n_segments, n_grids, n_samples = emg.shape[0], emg.shape[1], emg.shape[2]
    rows, cols = emg.shape[-2:]
    count = n_windows(n_samples, window_samples, step_samples)
    out = np.empty((n_segments, count, n_grids, rows, cols, N_FEATURES))
    for s0 in range(0, n_segments, chunk_segments):
        chunk = torch.from_numpy(np.ascontiguousarray(emg[s0 : s0 + chunk_segments]))  # (s, G, T, rows, cols)
        features = sliding_features(
            chunk.permute(0, 1, 3, 4, 2),  # (s, G, rows, cols, T)
            window_samples,
            step_samples,
            zc_threshold=zc_threshold,
            ssc_threshold=ssc_threshold,
        )  # (s, G, rows, cols, n_windows, 5)
        out[s0 : s0 + chunk_segments] = features.permute(0, 4, 1, 2, 3, 5).numpy()
    return out


def patch_features(grid: np.ndarray, offset: tuple[int, int], patch: Size = PATCH_SIZE) -> np.ndarray:
    """The feature vectors of one shift patch, (n_segments * n_windows, n_grids * p * q * 5).

    ``grid`` is :func:`grid_features`' array and ``patch`` the ``(p, q)`` patch (an
    int: square; the paper's 6). Rows in (segment, window) order; columns in the
    LDA's (grid, row, column, feature) order.
    """
    r, c = offset
    p, q = patch_shape(patch, "patch")
    block = grid[:, :, :, r : r + p, c : c + q]  # (S, W, G, p, q, 5)
    return block.reshape(block.shape[0] * block.shape[1], -1)


def keep_vectors(masks: np.ndarray, n_grids: int) -> np.ndarray:
    """Per-feature keep vectors of masks: (n_copies, n_grids, p, q) bool -> (n_copies, n_features) float64."""
    masks = expand_masks(np.asarray(masks, dtype=bool), n_grids)  # (J, G, p, q)
    keep = np.repeat((~masks).reshape(masks.shape[0], -1), N_FEATURES, axis=1)  # (J, G*p*q*5)
    return keep.astype(np.float64)
