"""Fit the LDA baseline on the augmented training space, exactly, without materialising it.

The fit itself is :meth:`robustemg.models.lda.model.LDADecoder.fit` (scikit-learn style, on
arrays; its docstring has the statistics); this module keeps the functions on
:class:`~robustemg.data.Segments` that the benchmarks and tests call.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from ...data import Segments
from .features import CHUNK_SEGMENTS, grid_features, keep_vectors, patch_features
from .model import LDADecoder

__all__ = ["clean_grid_features", "patch_features", "keep_vectors", "fit_lda"]


def clean_grid_features(
    segments: Segments,
    window_samples: int,
    step_samples: int,
    *,
    zc_threshold: float,
    ssc_threshold: float,
    chunk_segments: int = CHUNK_SEGMENTS,
) -> np.ndarray:
    """Features of every window of every electrode of the whole grids, clean.

    :func:`robustemg.models.lda.features.grid_features` of ``segments.emg``: float64
    ``(n_segments, n_windows, n_grids, rows, cols, 5)`` (the database: 8 x 8 grids).
    """
    return grid_features(
        segments.emg, window_samples, step_samples, zc_threshold=zc_threshold,
        ssc_threshold=ssc_threshold, chunk_segments=chunk_segments,
    )


def fit_lda(
    model: LDADecoder,
    segments: Segments,
    *,
    masks: np.ndarray | None,
    offsets: str | Sequence[tuple[int, int]],
    window_samples: int,
    step_samples: int,
    progress: bool = False,
) -> pd.DataFrame:
    """Fit ``model`` in place on prepared ``segments``; returns its ``history_``.

    :meth:`LDADecoder.fit` on ``segments.emg`` and ``segments.gesture``, after checking
    that the segments are prepared (no context) and have the model's grids.
    """
    if segments.context_samples != 0:
        raise ValueError(
            f"segments.context_samples={segments.context_samples}: fit on prepared segments"
        )
    if segments.n_grids != model.n_grids:
        raise ValueError(f"segments have {segments.n_grids} grids; the model expects {model.n_grids}")
    model.fit(
        segments.emg, segments.gesture, masks=masks, offsets=offsets,
        window_samples=window_samples, step_samples=step_samples, progress=progress,
    )
    assert model.history_ is not None  # set by fit
    return model.history_
