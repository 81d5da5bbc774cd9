"""The paper's conventional baseline: a 3D CNN over (time, rows, cols) with grids as channels."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from .base import (
    Dropout,
    WindowModel,
    scale_count,
    scale_time,
    spatial_kernels,
)

__all__ = ["CNN3D"]


class CNN3D(WindowModel):
    """3D CNN of the paper's section III-A, fully convolutional in time.

    Five valid ``Conv3d`` layers over (time, row, column), the grids being the input
    channels: four with kernel (100, 2, 2) and 8, 16, 32, 64 filters, then kernel
    (4, 2, 2) with 128 filters, each followed by ``activation`` (and dropout when
    ``drop_prob > 0``). The 6x6 patch shrinks to 1x1; the trunk output
    (128, n_times - 399, 1, 1) is flattened in (C, T, H, W) order into dense layers of
    128 and 96 units (``activation``, dropout) and the output layer ``final_layer``.
    On another patch the spatial kernel is 2 along an axis while it is longer than
    one electrode, 1 after (:func:`robustemg.models.base.spatial_kernels`): a
    14x4 patch ends at 9x1, flattened the same way.

    With the defaults (2 grids, 410 samples, 65 gestures) the model has 1,411,961
    parameters: convolutions 6,408 + 51,216 + 204,832 + 819,264 + 131,200, dense
    180,352 + 12,384, ``final_layer`` 6,305.

    Parameters
    ----------
    n_grids : int
        Input channels (electrode grids).
    n_times : int
        Window length in samples, at least ``min_times`` (400 by default).
    n_outputs : int
        Number of gestures.
    patch : int or (int, int)
        The electrode patch ``(rows, cols)`` of each grid (an int: square); 6 is the paper.
    width : float
        Multiplies every filter count and dense size (rounded, at least 1) for small
        CPU presets; 1 is the paper.
    time_scale : float
        Multiplies the temporal kernel lengths 100 and 4 (rounded, at least 1) so that
        a recording at another sampling rate keeps the receptive field in seconds; see
        :func:`robustemg.models.time_scale_for`. 1 is the paper at 2048 Hz.
    activation : type of nn.Module or str
        A class (or the name of one in ``torch.nn``) built with no arguments after every conv and hidden dense layer; ReLU as in
        the reference CNN.
    drop_prob : float
        Dropout after each activation; 0 (the paper names none) leaves it out.
    batch_norm : bool
        Batch normalisation between each conv and its activation. Off in the paper's
        model; a training aid for narrow CPU presets, whose plain ReLU stack over
        rectified (all-positive) input starts with near-constant outputs and can sit at
        chance for hundreds of steps. In eval mode it is an affine map, so
        ``forward_windows`` still equals ``forward`` per window.
    seed : int or None
        Seeds a local ``torch.Generator`` for the initial weights; None uses torch's
        default generator.

    Attributes
    ----------
    hparams : dict
        The keyword arguments, JSON-friendly (the activation by name):
        ``build_model(name, **model.hparams)`` rebuilds the same model.
    min_times : int
        Receptive field in samples, ``4 * (k - 1) + (k5 - 1) + 1`` for temporal kernels
        ``k`` and ``k5`` (400 by default).
    feature_times : int
        Trunk output length for one window, ``n_times - min_times + 1``.

    Input ``(batch, n_grids, n_times, rows, cols)`` (the paper: 6x6); output scores
    ``(batch, n_outputs)`` (logits); trained with cross-entropy (:meth:`loss`).

    References
    ----------
    .. [1] E. Tyacke, K. Gupta, J. Patel, R. Katoch, S. F. Atashzar, "From Unstable
       Contacts to Stable Control: A Deep Learning Paradigm for HD-sEMG in
       Neurorobotics", section III-A (which follows the 3D CNN of the authors' earlier
       electrode-shift work).
    """

    #: Paper filter counts of the five conv layers.
    FILTERS = (8, 16, 32, 64, 128)
    #: Paper temporal kernel lengths of the five conv layers (at 2048 Hz).
    KERNEL_TIMES = (100, 100, 100, 100, 4)
    #: Spatial kernel of every conv layer (on a 6x6 patch; see spatial_kernels).
    KERNEL_SPACE = (2, 2)
    #: Paper hidden dense sizes.
    DENSE = (128, 96)

    name = "cnn3d"

    def __init__(
        self,
        *,
        n_grids: int = 2,
        n_times: int = 410,
        n_outputs: int = 65,
        patch: int | tuple[int, int] = 6,
        width: float = 1.0,
        time_scale: float = 1.0,
        activation: Callable[[], nn.Module] = nn.ReLU,
        drop_prob: float = 0.0,
        batch_norm: bool = False,
        seed: int | None = None,
    ):
        super().__init__(n_grids=n_grids, n_times=n_times, n_outputs=n_outputs, patch=patch)
        self._set_scaling(
            width=width, time_scale=time_scale, drop_prob=drop_prob, activation=activation
        )
        if not isinstance(batch_norm, bool):
            raise ValueError(f"batch_norm must be True or False, got {batch_norm!r}")
        self.batch_norm = batch_norm
        self.filters = tuple(scale_count(n, self.width) for n in self.FILTERS)
        self.kernel_times = tuple(scale_time(k, self.time_scale) for k in self.KERNEL_TIMES)
        self.dense = tuple(scale_count(n, self.width) for n in self.DENSE)
        self._record_hparams(
            seed,
            activation=self._activation_name(),
            drop_prob=self.drop_prob,
            batch_norm=self.batch_norm,
        )
        self._construct(seed)

    def _dropout(self) -> nn.Module:
        return Dropout(self.drop_prob) if self.drop_prob > 0 else nn.Identity()

    def _build_trunk(self) -> nn.Sequential:
        blocks: OrderedDict[str, nn.Module] = OrderedDict()
        in_channels = self.n_grids
        spaces = spatial_kernels(self.patch, len(self.filters), self.KERNEL_SPACE[0])
        for index, (channels, kernel_time, space) in enumerate(
            zip(self.filters, self.kernel_times, spaces, strict=True), start=1
        ):
            layers: list[nn.Module] = [nn.Conv3d(in_channels, channels, (kernel_time, *space))]
            if self.batch_norm:
                layers.append(nn.BatchNorm3d(channels))
            blocks[f"block{index}"] = nn.Sequential(*layers, self.activation(), self._dropout())
            in_channels = channels
        return nn.Sequential(blocks)

    def _build_head(self, feature_shape: tuple[int, int, int, int]) -> None:
        n_features = feature_shape[0] * feature_shape[1] * feature_shape[2] * feature_shape[3]
        self.classifier = nn.Sequential(
            nn.Flatten(
                start_dim=1
            ),  # (n, C, T, h, w) -> (n, C * T * h * w), C-major like the paper's Flatten (h = w = 1 at 6x6)
            nn.Linear(n_features, self.dense[0]),
            self.activation(),
            self._dropout(),
            nn.Linear(self.dense[0], self.dense[1]),
            self.activation(),
            self._dropout(),
        )
        self.final_layer = nn.Linear(self.dense[1], self.n_outputs)

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """Dense head: (n, C, feature_times, h, w) trunk slices (1x1 at 6x6) -> logits (n, n_outputs)."""
        return self.final_layer(self.classifier(features))

    def loss(self, scores: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Mean cross-entropy of logits (..., n_outputs) against class indices (...)."""
        self._check_loss_args(scores, target)
        return F.cross_entropy(scores.reshape(-1, self.n_outputs), target.reshape(-1))
