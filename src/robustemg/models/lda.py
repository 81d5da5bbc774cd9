"""The classic baseline: linear discriminant analysis on time-domain features per channel.

:class:`LDADecoder` has the networks' interface (``forward`` on windows,
``forward_windows`` on whole segments, scores ``(..., n_outputs)``), so that the
dropout protocol of :mod:`robustemg.evaluate` scores it exactly as it scores them.
Its parameters are those of a fitted scikit-learn
``LinearDiscriminantAnalysis(solver="lsqr")``: scores are
``(features / feature_scale) @ coef.T + intercept``, the LDA decision function.
Fitting is :func:`robustemg.lda_training.fit_lda` (exact statistics of the augmented
training space without materialising it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..augment import patch_shape
from .base import PATCH_SIZE, check_int
from .features import N_FEATURES, check_threshold, sliding_features, window_features

__all__ = ["LDADecoder", "check_shrinkage"]


def check_shrinkage(value: Any) -> float | None:
    """Return ``value`` if it is None or a number in [0, 1], else raise ValueError."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value <= 1.0:
        raise ValueError(
            f"shrinkage must be None (the empirical covariance) or a number in [0, 1], got {value!r}"
        )
    return float(value)


class LDADecoder(nn.Module):
    """LDA on MAV, WL, ZC, SSC and RMS of every electrode of the 6x6 patches.

    The feature vector of a window has ``n_grids * 6 * 6 * 5`` entries in (grid, row,
    column, feature) order, features as :data:`robustemg.models.features.FEATURE_NAMES`;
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
        prepared signal (z-scores); see :mod:`robustemg.models.features`.
    shrinkage : float or None
        Covariance shrinkage of scikit-learn's LDA (``(1 - a) S + a tr(S) / p I``);
        None is the empirical pooled covariance.

    Attributes
    ----------
    coef : nn.Parameter, float64, shape (n_outputs, n_features)
    intercept : nn.Parameter, float64, shape (n_outputs,)
    feature_scale : nn.Parameter, float64, shape (n_features,)
        Each feature is divided by it before the linear map (the root mean square of
        the clean training features, so that shrinkage treats features alike).
    hparams : dict
        The keyword arguments; ``LDADecoder(**hparams)`` rebuilds an unfitted copy.

    None of the parameters needs gradients: they are fitted in closed form.
    """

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
        self.coef = nn.Parameter(zeros(self.n_outputs, self.n_features, dtype=torch.float64), False)
        self.intercept = nn.Parameter(zeros(self.n_outputs, dtype=torch.float64), False)
        self.feature_scale = nn.Parameter(torch.ones(self.n_features, dtype=torch.float64), False)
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
        self._check_window(window_samples, step_samples)
        self._check_input(x_seq, "x_seq", windows=False)
        channels_last = x_seq.permute(0, 1, 3, 4, 2)  # (batch, G, p, q, n_samples)
        features = sliding_features(channels_last, window_samples, step_samples, **self.thresholds)
        # (batch, G, p, q, n_windows, 5) -> (batch, n_windows, G, p, q, 5)
        features = features.permute(0, 4, 1, 2, 3, 5)
        return features.reshape(x_seq.shape[0], features.shape[1], self.n_features)

    def _check_window(self, window_samples: int, step_samples: int) -> None:
        check_int("window_samples", window_samples)
        check_int("step_samples", step_samples)
        if window_samples != self.n_times:
            raise ValueError(
                f"window_samples={window_samples}; expected the model's n_times={self.n_times}"
            )

    # -- scores ------------------------------------------------------------------------

    def decision(self, features: torch.Tensor) -> torch.Tensor:
        """LDA decision function of feature vectors (..., n_features) -> (..., n_outputs), float64."""
        scaled = features.to(torch.float64) / self.feature_scale
        return scaled @ self.coef.T + self.intercept

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Scores of single windows: (batch, n_grids, n_times, p, q) -> (batch, n_outputs)."""
        return self.decision(self.window_features(x))

    def forward_windows(
        self, x_seq: torch.Tensor, window_samples: int, step_samples: int
    ) -> torch.Tensor:
        """Scores of every sliding window of whole segments: -> (batch, n_windows, n_outputs).

        Equals :meth:`forward` on each window up to float rounding (running sums
        instead of per-window sums, see :func:`robustemg.models.features.sliding_features`).
        """
        return self.decision(self.sequence_features(x_seq, window_samples, step_samples))

    @staticmethod
    def predict(scores: torch.Tensor) -> torch.Tensor:
        """Predicted class: argmax over the last axis."""
        return scores.argmax(dim=-1)

    # -- fitted parameters as plain arrays ----------------------------------------------

    @torch.no_grad()
    def set_fitted(self, coef: np.ndarray, intercept: np.ndarray, feature_scale: np.ndarray) -> None:
        """Install fitted parameters (shapes as the attributes; ``-inf`` intercepts allowed)."""
        for name, value in (("coef", coef), ("intercept", intercept), ("feature_scale", feature_scale)):
            target = getattr(self, name)
            array = np.asarray(value, dtype=np.float64)
            if array.shape != tuple(target.shape):
                raise ValueError(f"{name} has shape {array.shape}; expected {tuple(target.shape)}")
            target.copy_(torch.from_numpy(array))

    def fitted_arrays(self) -> dict[str, np.ndarray]:
        """The fitted parameters and hyper-parameters as numpy arrays (what :meth:`save_npz` writes)."""
        arrays = {
            name: getattr(self, name).detach().cpu().numpy()
            for name in ("coef", "intercept", "feature_scale")
        }
        for key, value in self.hparams.items():
            arrays[key] = np.asarray(np.nan if value is None else value, dtype=np.float64)
        return arrays

    def save_npz(self, path: str | Path) -> Path:
        """Write :meth:`fitted_arrays` with ``numpy.savez`` (no pickle: loads with ``allow_pickle=False``)."""
        path = Path(path)
        with path.open("wb") as fh:
            np.savez(fh, **self.fitted_arrays())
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
            # Files written before the patch was a setting hold the paper's 6x6.
            patch=tuple(int(n) for n in arrays["patch"]) if "patch" in arrays else PATCH_SIZE,
        )
        model.set_fitted(arrays["coef"], arrays["intercept"], arrays["feature_scale"])
        return model
