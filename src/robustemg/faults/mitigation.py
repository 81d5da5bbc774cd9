"""What runs between a quality monitor and the decoder: drop or interpolate flagged channels.

Both act on the z-scored, not yet rectified signal (after the band-pass and
the training z-score), so an interpolated channel is the mean of its live
neighbours' signed signal, rectified afterwards like every other channel;
zeroing commutes with the rectification, so ``zero`` is exactly the
paper's dropout of the flagged channels.
"""

from __future__ import annotations

import numpy as np

from .quality import live_neighbour_mean

__all__ = ["HANDLINGS", "MITIGATIONS", "mitigate"]

#: Mitigations: leave the signal as it is, zero the flagged channels, or interpolate them.
MITIGATIONS = ("none", "zero", "interpolate")
#: Handlings of the fault protocol: a mitigation with the oracle mask (the true
#: faulty channels) or the detector's mask.
HANDLINGS = ("none", "oracle-zero", "detect-zero", "oracle-interpolate", "detect-interpolate")


def mitigate(z: np.ndarray, bad: np.ndarray, how: str) -> np.ndarray:
    """Apply one mitigation to flagged channels.

    Parameters
    ----------
    z : ndarray, shape (..., n_grids, n_samples, R, C)
        Z-scored signal (signed).
    bad : ndarray of bool, shape (n_grids, R, C) or broadcastable to ``z``
        Flagged channels; a static mask or per sample (e.g. a monitor's
        :meth:`robustemg.faults.quality.QualityReport.sample_mask`).
    how : {"none", "zero", "interpolate"}
        ``interpolate`` replaces a flagged channel by the mean of its live
        (unflagged) 4-neighbours on the same grid, or 0 where it has none.

    Returns
    -------
    ndarray of float32, shape of ``z`` (a new array)
    """
    if how not in MITIGATIONS:
        raise ValueError(f"how={how!r}: expected one of {list(MITIGATIONS)}")
    z = np.asarray(z, dtype=np.float32)
    bad = np.asarray(bad, dtype=bool)
    if bad.ndim == 3:
        bad = bad[:, None]  # (G, R, C) -> (G, 1, R, C): the same at every sample
    try:
        np.broadcast_shapes(bad.shape, z.shape)
    except ValueError:
        raise ValueError(f"bad: shape {bad.shape} does not broadcast to the signal's {z.shape}") from None
    if how == "none":
        return z.copy()
    if how == "zero":
        return np.where(bad, np.float32(0), z)
    interp, _ = live_neighbour_mean(z, ~bad)
    return np.where(bad, interp, z).astype(np.float32)
