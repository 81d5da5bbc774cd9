"""The classic baseline: linear discriminant analysis on time-domain features per channel.

:class:`LDADecoder` is a :class:`~robustemg.models.decoder.Decoder` like the networks
(``forward`` on windows, ``forward_windows`` on whole segments, scores
``(..., n_outputs)``, ``masked_scorer`` for the dropout protocol), so that every
protocol scores it exactly as it scores them. It is fitted in closed form with
scikit-learn's conventions: ``fit(X, y, ...)`` returns the decoder, the learned
parameters end in ``_``. They are those of a fitted scikit-learn
``LinearDiscriminantAnalysis(solver="lsqr")``: scores are
``(features / feature_scale_) @ coef_.T + intercept_``, the LDA decision function.

The fit uses the exact statistics of the augmented training space without
materialising it. The augmented space is every (mask copy, segment, shift offset,
window) of :class:`robustemg.training.datasets.WindowDataset`. A dropped electrode is zero over
the whole segment, so its features are 0 (:mod:`robustemg.models.lda.features`): the
feature vector of an item is the clean item's vector times the copy's keep vector
``k`` (1 = kept, per feature). With ``J`` copies whose keep vectors are the rows of
``K`` (J, p), mean keep ``kbar``, clean class means ``m_c``, clean class counts ``n_c``
and clean within-class scatter ``W0``:

- class means of the augmented space: ``kbar * m_c``;
- within-class scatter: ``(K.T @ K) * W0 + (K.T @ K - J kbar kbar.T) * sum_c n_c m_c m_c.T``
  (elementwise products; the second term is the spread of the class means over copies);
- class priors: ``n_c / n``, as every copy holds every clean item once.

The covariance is the scatter over ``J n`` items, shrunk as scikit-learn shrinks it,
and coefficients come from scikit-learn's ``lsqr`` solver formulas, so the result is
``LinearDiscriminantAnalysis(solver="lsqr", shrinkage=a).fit(X, y)`` on the
materialised augmented features (tested). Clean features are computed once per
segment over the whole grids (8x8 in the database); each shift offset reads its patch
(``patch``, the paper's 6x6) from them.
The same trick scores the dropout protocol (:class:`LDAScorer`): a masked window's
scores are ``f @ (coef_ * k).T + intercept_``, one matrix product per (mask, offset).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, cast

import numpy as np
import pandas as pd
import scipy.linalg
import torch
from torch import nn

from ...augmentation.masks import patch_shape, resolve_offsets
from ...core.names import LDA
from ..base import PATCH_SIZE, check_int
from ..decoder import ClosedFormDecoder
from .features import (
    N_FEATURES,
    check_threshold,
    grid_features,
    keep_vectors,
    patch_features,
    sliding_features,
    window_features,
)

__all__ = ["LDADecoder", "LDAScorer", "check_shrinkage"]


def check_shrinkage(value: Any) -> float | None:
    """Return ``value`` if it is None or a number in [0, 1], else raise ValueError."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value <= 1.0:
        raise ValueError(
            f"shrinkage must be None (the empirical covariance) or a number in [0, 1], got {value!r}"
        )
    return float(value)


class LDADecoder(ClosedFormDecoder):
    """LDA on MAV, WL, ZC, SSC and RMS of every electrode of the ``patch`` (the paper's 6x6).

    The feature vector of a window has ``n_grids * p * q * 5`` entries in (grid, row,
    column, feature) order, features as :data:`robustemg.models.lda.features.FEATURE_NAMES`;
    a dropped electrode's five entries are 0. Before fitting every score is 0.

    Parameters
    ----------
    n_grids : int
        Electrode grids.
    n_times : int
        Window length in samples (>= 3).
    n_outputs : int
        Number of classes; a class absent from the training data scores ``-inf``.
    zc_threshold, ssc_threshold : float
        Noise thresholds of zero crossings and slope-sign changes, in the units of the
        prepared signal (z-scores); see :mod:`robustemg.models.lda.features`.
    shrinkage : float or None
        Covariance shrinkage of scikit-learn's LDA (``(1 - a) S + a tr(S) / p I``);
        None is the empirical pooled covariance.
    patch : int or (int, int)
        The electrode patch ``(p, q)`` of each grid (an int: square; the paper's 6),
        ``augment.patch`` of the run.

    Attributes
    ----------
    coef_ : nn.Parameter, float64, shape (n_outputs, n_features)
    intercept_ : nn.Parameter, float64, shape (n_outputs,)
        ``-inf`` for the classes absent from the training data.
    feature_scale_ : nn.Parameter, float64, shape (n_features,)
        Each feature is divided by it before the linear map (the root mean square of
        the clean training features, so that shrinkage treats features alike).
    history_ : pandas.DataFrame or None
        After :meth:`fit`: one row of training metrics in the networks' history
        layout (None before, and for a decoder loaded from a file).
    hparams : dict
        The keyword arguments; ``LDADecoder(**hparams)`` rebuilds an unfitted copy.

    None of the parameters needs gradients: they are fitted in closed form. Unlike a
    scikit-learn estimator the learned parameters exist before :meth:`fit` (zeros,
    unit scale) because a ``state_dict`` needs their shapes.
    """

    name: ClassVar[str] = LDA
    rectified_input: ClassVar[bool] = False  # zero crossings and slope-sign changes need the signed signal

    def __init__(
        self,
        *,
        n_grids: int,
        n_times: int,
        n_outputs: int,
        zc_threshold: float = 0.01,
        ssc_threshold: float = 0.01,
        shrinkage: float | None = 0.1,
        patch: int | tuple[int, int] = PATCH_SIZE,
    ) -> None:
        super().__init__()
        self.n_grids = check_int("n_grids", n_grids)
        self.n_times = check_int("n_times", n_times, minimum=3)
        self.n_outputs = check_int("n_outputs", n_outputs)
        self.patch = patch_shape(patch, "patch")  # (rows, cols) of each grid's patch
        self.zc_threshold = check_threshold("zc_threshold", zc_threshold)
        self.ssc_threshold = check_threshold("ssc_threshold", ssc_threshold)
        self.shrinkage = check_shrinkage(shrinkage)
        self.n_features = self.n_grids * self.patch[0] * self.patch[1] * N_FEATURES
        zeros = torch.zeros
        self.coef_ = nn.Parameter(zeros(self.n_outputs, self.n_features, dtype=torch.float64), False)
        self.intercept_ = nn.Parameter(zeros(self.n_outputs, dtype=torch.float64), False)
        self.feature_scale_ = nn.Parameter(torch.ones(self.n_features, dtype=torch.float64), False)
        self.history_: pd.DataFrame | None = None
        self.hparams = {
            "n_grids": self.n_grids,
            "n_times": self.n_times,
            "n_outputs": self.n_outputs,
            "zc_threshold": self.zc_threshold,
            "ssc_threshold": self.ssc_threshold,
            "shrinkage": self.shrinkage,
            "patch": list(self.patch),
        }

    @property
    def thresholds(self) -> dict[str, float]:
        return {"zc_threshold": self.zc_threshold, "ssc_threshold": self.ssc_threshold}

    # -- input checks ------------------------------------------------------------------

    def _check_input(self, x: torch.Tensor, name: str, windows: bool) -> None:
        want_t = f"n_times={self.n_times}" if windows else f"n_samples>={self.n_times}"
        want = f"(batch, n_grids={self.n_grids}, {want_t}, {self.patch[0]}, {self.patch[1]})"
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise ValueError(f"{name} must be a floating-point torch.Tensor of shape {want}")
        shape = tuple(x.shape)
        bad_t = shape[2] != self.n_times if windows else shape[2] < self.n_times
        if x.ndim != 5 or shape[1] != self.n_grids or shape[3:] != self.patch or bad_t:
            raise ValueError(f"{name} has shape {shape}; expected {want}")

    # -- features ----------------------------------------------------------------------

    def window_features(self, x: torch.Tensor) -> torch.Tensor:
        """Features of single windows (the reference path): (batch, G, n_times, p, q) -> (batch, n_features)."""
        self._check_input(x, "x", windows=True)
        channels_last = x.permute(0, 1, 3, 4, 2)  # (batch, G, p, q, n_times)
        features = window_features(channels_last, **self.thresholds)  # (batch, G, p, q, 5)
        return features.reshape(x.shape[0], self.n_features)

    def sequence_features(
        self, x_seq: torch.Tensor, window_samples: int, step_samples: int
    ) -> torch.Tensor:
        """Features of every sliding window: (batch, G, n_samples, p, q) -> (batch, n_windows, n_features)."""
        self.check_window_geometry(window_samples, step_samples)
        self._check_input(x_seq, "x_seq", windows=False)
        channels_last = x_seq.permute(0, 1, 3, 4, 2)  # (batch, G, p, q, n_samples)
        features = sliding_features(channels_last, window_samples, step_samples, **self.thresholds)
        # (batch, G, p, q, n_windows, 5) -> (batch, n_windows, G, p, q, 5)
        features = features.permute(0, 4, 1, 2, 3, 5)
        return features.reshape(x_seq.shape[0], features.shape[1], self.n_features)

    def check_window_geometry(self, window_samples: int, step_samples: int) -> None:
        """Raise ValueError unless the window is the model's ``n_times`` (any step fits)."""
        check_int("window_samples", window_samples)
        check_int("step_samples", step_samples)
        if window_samples != self.n_times:
            raise ValueError(
                f"window_samples={window_samples}; expected the model's n_times={self.n_times}"
            )

    # -- scores ------------------------------------------------------------------------

    def decision(self, features: torch.Tensor) -> torch.Tensor:
        """LDA decision function of feature vectors (..., n_features) -> (..., n_outputs), float64."""
        scaled = features.to(torch.float64) / self.feature_scale_
        return scaled @ self.coef_.T + self.intercept_

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Scores of single windows: (batch, n_grids, n_times, p, q) -> (batch, n_outputs)."""
        return self.decision(self.window_features(x))

    def forward_windows(
        self, x_seq: torch.Tensor, window_samples: int, step_samples: int
    ) -> torch.Tensor:
        """Scores of every sliding window of whole segments: -> (batch, n_windows, n_outputs).

        Equals :meth:`forward` on each window up to float rounding (running sums
        instead of per-window sums, see :func:`robustemg.models.lda.features.sliding_features`).
        """
        return self.decision(self.sequence_features(x_seq, window_samples, step_samples))

    @property
    def classes_(self) -> np.ndarray:
        """The classes seen in training (finite intercept), int64 (n_classes,)."""
        return np.flatnonzero(np.isfinite(self.intercept_.detach().cpu().numpy()))

    def masked_scorer(
        self, emg: np.ndarray, *, window_samples: int, step_samples: int, batch_size: int = 0
    ) -> LDAScorer:
        """The dropout protocol's inner loop from clean features (``batch_size`` is unused)."""
        self.check_window_geometry(window_samples, step_samples)
        return LDAScorer(self, emg, window_samples=window_samples, step_samples=step_samples)

    # -- fitting -----------------------------------------------------------------------

    def fit(
        self,
        X: np.ndarray,
        y: np.ndarray,
        *,
        masks: np.ndarray | None = None,
        offsets: str | Sequence[tuple[int, int]] = "center",
        window_samples: int | None = None,
        step_samples: int,
        progress: bool = False,
    ) -> LDADecoder:
        """Fit on every (copy, segment, offset, window) of the augmented space; returns self.

        Parameters
        ----------
        X : ndarray, shape (n_segments, n_grids, n_samples, rows, cols)
            Prepared (signed, no context) training segments (the database: 8 x 8 grids).
        y : ndarray of int, shape (n_segments,)
            Gesture index of each segment, in ``[0, n_outputs)``.
        masks : bool ndarray (n_copies, n_grids, p, q) or (n_copies, p, q), or None
            One mask per copy (True = dropped), :func:`robustemg.augmentation.masks.training_masks`;
            ``(p, q)`` must be the decoder's ``patch``. None = the clean copy only.
        offsets : "all", "center" or list of (row, col)
            Shift patches of the training space.
        window_samples : int, optional
            The model's ``n_times`` (the default).
        step_samples : int
            Hop between windows.
        progress : bool
            tqdm bar over the offsets of the three passes.

        Returns
        -------
        LDADecoder
            ``self``, with ``coef_``, ``intercept_``, ``feature_scale_`` set and
            ``history_`` one row in the networks' history layout
            (:class:`robustemg.training.trainer.EpochMetrics`): ``train_loss`` the mean negative
            log-likelihood of the LDA posterior (softmax of the scores) and
            ``train_acc`` the accuracy, both over the whole augmented space; ``lr``
            NaN; ``seconds`` the fit time (the two statistics passes and the solve;
            the training metrics are computed afterwards).
        """
        from tqdm.auto import tqdm

        window_samples = self.n_times if window_samples is None else window_samples
        self.check_window_geometry(window_samples, step_samples)
        X = np.asarray(X)
        y = np.asarray(y)
        if X.ndim != 5 or X.shape[1] != self.n_grids or X.shape[0] != y.shape[0] or y.ndim != 1:
            raise ValueError(
                f"X has shape {X.shape} and y {y.shape}; expected (n_segments, n_grids={self.n_grids}, "
                "n_samples, rows, cols) and (n_segments,)"
            )
        t0 = time.perf_counter()
        n_grids = self.n_grids
        patch = self.patch
        if masks is None:
            masks = np.zeros((1, n_grids, *patch), dtype=bool)
        if np.asarray(masks).shape[-2:] != patch:
            raise ValueError(
                f"masks of shape {np.asarray(masks).shape} for an LDADecoder of {patch[0]}x{patch[1]} "
                "patches: both must follow 'augment.patch'"
            )
        keep = keep_vectors(masks, n_grids)  # (J, p)
        n_copies = keep.shape[0]
        offsets = resolve_offsets(offsets, X.shape[-2:], patch)
        grid = grid_features(
            X, window_samples, step_samples, zc_threshold=self.zc_threshold, ssc_threshold=self.ssc_threshold
        )  # (S, W, G, rows, cols, 5)
        labels = np.repeat(y.astype(np.int64), grid.shape[1])  # (S * n_windows,)
        if labels.max() >= self.n_outputs or labels.min() < 0:
            raise ValueError(f"gesture {int(labels.max())} is outside the model's {self.n_outputs} outputs")
        classes = np.unique(labels)
        class_of = np.searchsorted(classes, labels)  # row -> index into classes
        n_features = self.n_features
        bar = tqdm(total=3 * len(offsets), desc="lda fit", unit="pass", disable=not progress)
        with bar:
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
            covariance = _shrunk(covariance, self.shrinkage)
            aug_means = means * mean_keep  # (C, p)
            priors = counts / n_clean
            coef_present = scipy.linalg.lstsq(covariance, aug_means.T)[0].T  # (C, p)
            intercept_present = -0.5 * np.einsum("cp,cp->c", aug_means, coef_present) + np.log(priors)
            coef = np.zeros((self.n_outputs, n_features))
            intercept = np.full(self.n_outputs, -np.inf)  # classes never seen in training
            coef[classes], intercept[classes] = coef_present, intercept_present
            self.set_fitted(coef, intercept, scale)
            seconds = time.perf_counter() - t0

            # Training metrics over the augmented space: copy j's scores use coef * k_j.
            correct, nll = 0, 0.0
            with torch.no_grad():
                for offset in offsets:
                    f_t = torch.from_numpy(patch_features(grid, offset, patch) / scale)  # (S*W, p), scaled
                    target = torch.from_numpy(class_of)
                    for k in torch.from_numpy(keep):
                        scores = f_t @ (torch.from_numpy(coef_present) * k).T + torch.from_numpy(
                            intercept_present
                        )
                        correct += int((scores.argmax(-1) == target).sum())
                        nll -= float(torch.log_softmax(scores, -1).gather(1, target[:, None]).sum())
                    bar.update()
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
        self.history_ = pd.DataFrame([row])
        return self

    # -- fitted parameters as plain arrays ----------------------------------------------

    @torch.no_grad()
    def set_fitted(self, coef: np.ndarray, intercept: np.ndarray, feature_scale: np.ndarray) -> None:
        """Install fitted parameters (shapes as the attributes; ``-inf`` intercepts allowed)."""
        for name, value in (("coef_", coef), ("intercept_", intercept), ("feature_scale_", feature_scale)):
            target = getattr(self, name)
            array = np.asarray(value, dtype=np.float64)
            if array.shape != tuple(target.shape):
                raise ValueError(f"{name} has shape {array.shape}; expected {tuple(target.shape)}")
            target.copy_(torch.from_numpy(array))

    def fitted_arrays(self) -> dict[str, np.ndarray]:
        """The fitted parameters and hyper-parameters as numpy arrays (what :meth:`save_npz` writes)."""
        arrays = {
            name: getattr(self, f"{name}_").detach().cpu().numpy()
            for name in ("coef", "intercept", "feature_scale")
        }
        for key, value in self.hparams.items():
            arrays[key] = np.asarray(np.nan if value is None else value, dtype=np.float64)
        return arrays

    def save_npz(self, path: str | Path) -> Path:
        """Write :meth:`fitted_arrays` with ``numpy.savez`` (no pickle: loads with ``allow_pickle=False``)."""
        path = Path(path)
        with path.open("wb") as fh:
            # numpy's stub types **kwds so that a key could be allow_pickle; ours are array names.
            np.savez(fh, **self.fitted_arrays())  # type: ignore[arg-type]
        return path

    @classmethod
    def load_npz(cls, path: str | Path) -> LDADecoder:
        """A decoder rebuilt from :meth:`save_npz`'s file."""
        with np.load(Path(path), allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
        shrinkage = float(arrays["shrinkage"])
        model = cls(
            n_grids=int(arrays["n_grids"]),
            n_times=int(arrays["n_times"]),
            n_outputs=int(arrays["n_outputs"]),
            zc_threshold=float(arrays["zc_threshold"]),
            ssc_threshold=float(arrays["ssc_threshold"]),
            shrinkage=None if np.isnan(shrinkage) else shrinkage,
            # Files written before the patch was a setting hold the paper's 6x6. cast: the
            # (rows, cols) pair save_npz wrote; __init__'s patch_shape checks it is one.
            patch=cast(tuple[int, int], tuple(int(n) for n in arrays["patch"]))
            if "patch" in arrays else PATCH_SIZE,
        )
        model.set_fitted(arrays["coef"], arrays["intercept"], arrays["feature_scale"])
        return model


def _shrunk(covariance: np.ndarray, shrinkage: float | None) -> np.ndarray:
    if shrinkage is None:
        return covariance
    from sklearn.covariance import shrunk_covariance

    return shrunk_covariance(covariance, shrinkage)


class LDAScorer:
    """The LDA's :class:`~robustemg.models.decoder.MaskedScorer`: clean features once, a product per mask.

    A dropped electrode's features are 0, so the features of a masked window are the
    clean ones times the mask's keep vector ``k``, and the scores are
    ``f @ (coef_ * k).T + intercept_``: the test features are computed once per
    segment over the whole grids (on 8x8 grids, 121 feature passes fewer than masking the
    signal), each (mask, offset) costs one matrix product. Equal to scoring the masked
    windows with :meth:`LDADecoder.forward_windows` (tested).

    Parameters
    ----------
    model : LDADecoder
        Fitted.
    emg : ndarray, shape (n_segments, n_grids, n_samples, rows, cols)
        Prepared test segments (the database: 8 x 8 grids).
    window_samples, step_samples : int
    """

    masks_per_call = 1
    device = torch.device("cpu")

    def __init__(self, model: LDADecoder, emg: np.ndarray, *, window_samples: int, step_samples: int):
        self.model = model
        self.grid = grid_features(
            emg, window_samples, step_samples, zc_threshold=model.zc_threshold,
            ssc_threshold=model.ssc_threshold,
        )  # (S, W, G, rows, cols, 5)
        self.n_segments, self.n_windows = self.grid.shape[:2]
        self.scale = model.feature_scale_.detach().cpu().numpy()
        self.coef = model.coef_.detach().cpu()
        self.intercept = model.intercept_.detach().cpu()
        self._scaled: dict[tuple[int, int], torch.Tensor] = {}

    def _features(self, offset: tuple[int, int]) -> torch.Tensor:
        """Scaled clean features of one patch, (S * W, p), computed once per offset."""
        if offset not in self._scaled:
            self._scaled[offset] = torch.from_numpy(
                patch_features(self.grid, offset, self.model.patch) / self.scale
            )
        return self._scaled[offset]

    def __call__(self, masks: np.ndarray, offset: tuple[int, int]) -> torch.Tensor:
        features = self._features((int(offset[0]), int(offset[1])))
        keep = torch.from_numpy(keep_vectors(masks, self.model.n_grids))  # (m, p)
        preds = []
        for k in keep:
            masked_coef = (self.coef * k).T  # (p, n_out): the mask's zeros moved onto the weights
            scores = features @ masked_coef + self.intercept  # (S * W, n_out)
            preds.append(self.model.predict(scores).reshape(self.n_segments, self.n_windows))
        return torch.stack(preds)  # (m, S, W)
