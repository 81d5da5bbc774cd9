"""Fit the LDA baseline on the augmented training space, exactly, without materialising it.

The augmented space is every (mask copy, segment, shift offset, window) of
:class:`robustemg.datasets.WindowDataset`. A dropped electrode is zero over the whole
segment, so its features are 0 (:mod:`robustemg.models.features`): the feature vector
of an item is the clean item's vector times the copy's keep vector ``k`` (1 = kept, per
feature). So the statistics LDA needs follow from clean features alone. With ``J``
copies whose keep vectors are the rows of ``K`` (J, p), mean keep ``kbar``, clean class
means ``m_c``, clean class counts ``n_c`` and clean within-class scatter ``W0``:

- class means of the augmented space: ``kbar * m_c``;
- within-class scatter: ``(K.T @ K) * W0 + (K.T @ K - J kbar kbar.T) * sum_c n_c m_c m_c.T``
  (elementwise products; the second term is the spread of the class means over copies);
- class priors: ``n_c / n``, as every copy holds every clean item once.

The covariance is the scatter over ``J n`` items, shrunk as scikit-learn shrinks it,
and coefficients come from scikit-learn's ``lsqr`` solver formulas, so the result is
``LinearDiscriminantAnalysis(solver="lsqr", shrinkage=a).fit(X, y)`` on the
materialised augmented features (tested). Clean features are computed once per
segment over the whole 8x8 grids; each shift offset reads its 6x6 patch from them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import pandas as pd
import scipy.linalg
import torch

from .augment import PATCH_SIZE, Size, expand_masks, patch_shape, resolve_offsets
from .data import Segments
from .models.features import N_FEATURES, sliding_features
from .models.lda import LDADecoder
from .windows import n_windows

__all__ = ["clean_grid_features", "patch_features", "keep_vectors", "fit_lda"]

#: Segments whose grid features are computed in one call (bounds the float64 temporaries).
CHUNK_SEGMENTS = 8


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

    Parameters
    ----------
    segments : Segments
        Prepared segments, emg (n_segments, n_grids, n_samples, rows, cols).
    window_samples, step_samples : int
    zc_threshold, ssc_threshold : float
    chunk_segments : int
        Segments per feature call.

    Returns
    -------
    ndarray of float64, shape (n_segments, n_windows, n_grids, rows, cols, 5)
    """
    count = n_windows(segments.n_samples, window_samples, step_samples)
    rows, cols = segments.emg.shape[-2:]
    out = np.empty((segments.n_segments, count, segments.n_grids, rows, cols, N_FEATURES))
    for s0 in range(0, segments.n_segments, chunk_segments):
        emg = torch.from_numpy(segments.emg[s0 : s0 + chunk_segments])  # (s, G, T, rows, cols)
        features = sliding_features(
            emg.permute(0, 1, 3, 4, 2),  # (s, G, rows, cols, T)
            window_samples,
            step_samples,
            zc_threshold=zc_threshold,
            ssc_threshold=ssc_threshold,
        )  # (s, G, rows, cols, n_windows, 5)
        out[s0 : s0 + chunk_segments] = features.permute(0, 4, 1, 2, 3, 5).numpy()
    return out


def patch_features(
    grid_features: np.ndarray, offset: tuple[int, int], patch: Size = PATCH_SIZE
) -> np.ndarray:
    """The feature vectors of one shift patch, (n_segments * n_windows, n_grids * p * q * 5).

    Rows in (segment, window) order; columns in the decoder's (grid, row, column,
    feature) order. ``patch`` is ``(p, q)`` (an int: square; the paper's 6).
    """
    r, c = offset
    p, q = patch_shape(patch, "patch")
    patch_block = grid_features[:, :, :, r : r + p, c : c + q]  # (S, W, G, p, q, 5)
    return patch_block.reshape(patch_block.shape[0] * patch_block.shape[1], -1)


def keep_vectors(masks: np.ndarray, n_grids: int) -> np.ndarray:
    """Per-feature keep vectors of masks: (n_copies, n_grids, p, q) bool -> (n_copies, n_features) float64."""
    masks = expand_masks(np.asarray(masks, dtype=bool), n_grids)  # (J, G, p, q)
    keep = np.repeat((~masks).reshape(masks.shape[0], -1), N_FEATURES, axis=1)  # (J, G*p*q*5)
    return keep.astype(np.float64)


def _shrunk(covariance: np.ndarray, shrinkage: float | None) -> np.ndarray:
    if shrinkage is None:
        return covariance
    from sklearn.covariance import shrunk_covariance

    return shrunk_covariance(covariance, shrinkage)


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
    """Fit ``model`` in place on every (copy, segment, offset, window) of the augmented space.

    Parameters
    ----------
    model : LDADecoder
        Its thresholds set the features and its ``shrinkage`` the covariance.
    segments : Segments
        Prepared training segments (``context_samples == 0``).
    masks : bool ndarray (n_copies, n_grids, p, q) or (n_copies, p, q), or None
        One mask per copy (True = dropped), :func:`robustemg.augment.training_masks`;
        None = the clean copy only.
    offsets : "all", "center" or list of (row, col)
        Shift patches of the training space.
    window_samples, step_samples : int
    progress : bool
        tqdm bar over the offsets of the two passes.

    Returns
    -------
    pandas.DataFrame
        One row in the networks' history layout (:class:`robustemg.train.EpochMetrics`):
        ``train_loss`` the mean negative log-likelihood of the LDA posterior
        (softmax of the scores) and ``train_acc`` the accuracy, both over the whole
        augmented space; ``lr`` NaN; ``seconds`` the fit time (the two statistics
        passes and the solve; the training metrics are computed afterwards).
    """
    from tqdm.auto import tqdm

    if segments.context_samples != 0:
        raise ValueError(
            f"segments.context_samples={segments.context_samples}: fit on prepared segments"
        )
    if segments.n_grids != model.n_grids:
        raise ValueError(f"segments have {segments.n_grids} grids; the model expects {model.n_grids}")
    t0 = time.perf_counter()
    n_grids = segments.n_grids
    patch = model.patch
    if masks is None:
        masks = np.zeros((1, n_grids, *patch), dtype=bool)
    if np.asarray(masks).shape[-2:] != patch:
        raise ValueError(
            f"masks of shape {np.asarray(masks).shape} for an LDADecoder of {patch[0]}x{patch[1]} "
            "patches: both must follow 'augment.patch'"
        )
    keep = keep_vectors(masks, n_grids)  # (J, n_features)
    n_copies = keep.shape[0]
    offsets = resolve_offsets(offsets, segments.emg.shape[-2:], patch)
    grid = clean_grid_features(
        segments, window_samples, step_samples,
        zc_threshold=model.zc_threshold, ssc_threshold=model.ssc_threshold,
    )  # (S, n_windows, G, rows, cols, 5)
    labels = np.repeat(segments.gesture.astype(np.int64), grid.shape[1])  # (S * n_windows,)
    if labels.max() >= model.n_outputs:
        raise ValueError(f"gesture {int(labels.max())} is outside the model's {model.n_outputs} outputs")
    classes = np.unique(labels)
    class_of = np.searchsorted(classes, labels)  # row -> index into classes
    n_features = model.n_features
    bar = tqdm(total=3 * len(offsets), desc="lda fit", unit="pass", disable=not progress)

    # Pass 1: scale (root mean square per feature) and class sums, over clean items.
    sum_squares = np.zeros(n_features)
    class_sums = np.zeros((classes.size, n_features))
    for offset in offsets:
        f = patch_features(grid, offset, patch)  # (S*W, p)
        sum_squares += np.einsum("ij,ij->j", f, f)
        for i in range(classes.size):
            class_sums[i] += f[class_of == i].sum(axis=0)
        bar.update()
    counts = np.bincount(class_of, minlength=classes.size) * len(offsets)  # clean items per class
    n_clean = int(counts.sum())
    scale = np.sqrt(sum_squares / n_clean)
    scale[scale == 0] = 1.0  # a feature that is always 0 stays 0
    means = class_sums / counts[:, None] / scale  # (C, p) clean class means, scaled

    # Pass 2: clean within-class scatter, each item centred on its class mean.
    scatter = np.zeros((n_features, n_features))
    for offset in offsets:
        centred = patch_features(grid, offset, patch) / scale - means[class_of]  # (S*W, p)
        scatter += centred.T @ centred
        bar.update()

    # The augmented space's statistics from the clean ones and the keep vectors.
    gram = keep.T @ keep  # (p, p): copies keeping both features
    mean_keep = keep.mean(axis=0)  # (p,)
    spread = gram - n_copies * np.outer(mean_keep, mean_keep)
    between = means.T @ (counts[:, None] * means)  # sum_c n_c m_c m_c^T, (p, p)
    covariance = (gram * scatter + spread * between) / (n_copies * n_clean)
    covariance = _shrunk(covariance, model.shrinkage)
    aug_means = means * mean_keep  # (C, p)
    priors = counts / n_clean
    coef_present = scipy.linalg.lstsq(covariance, aug_means.T)[0].T  # (C, p)
    intercept_present = -0.5 * np.einsum("cp,cp->c", aug_means, coef_present) + np.log(priors)
    coef = np.zeros((model.n_outputs, n_features))
    intercept = np.full(model.n_outputs, -np.inf)  # classes never seen in training
    coef[classes], intercept[classes] = coef_present, intercept_present
    model.set_fitted(coef, intercept, scale)
    seconds = time.perf_counter() - t0

    # Training metrics over the augmented space: copy j's scores use coef * k_j.
    correct, nll = 0, 0.0
    with torch.no_grad():
        for offset in offsets:
            f = torch.from_numpy(patch_features(grid, offset, patch) / scale)  # (S*W, p), scaled
            y = torch.from_numpy(class_of)
            for k in torch.from_numpy(keep):
                scores = f @ (torch.from_numpy(coef_present) * k).T + torch.from_numpy(intercept_present)
                correct += int((scores.argmax(-1) == y).sum())
                nll -= float(torch.log_softmax(scores, -1).gather(1, y[:, None]).sum())
            bar.update()
    bar.close()
    n_items = n_copies * n_clean
    row = {
        "epoch": 0,
        "train_loss": nll / n_items,
        "train_acc": correct / n_items,
        "val_acc": None,
        "lr": float("nan"),
        "seconds": seconds,
        "n_batches": 1,
        "n_windows": n_items,
    }
    return pd.DataFrame([row])
