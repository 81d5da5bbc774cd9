"""The paper's proposed model: the 3D Dilated Efficient CapsNet."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import torch
from torch import nn

from .base import (
    Dropout,
    WindowModel,
    scale_count,
    scale_time,
    spatial_kernels,
)
from .capsules import FCCaps, capsule_lengths, margin_loss, squash

__all__ = ["CapsNet3D"]


class CapsNet3D(WindowModel):
    """3D Dilated Efficient CapsNet of the paper's section III-B, fully convolutional in time.

    Convolutional block: four valid ``Conv3d`` layers with 128, 128, 256, 256 filters,
    kernel (3, 2, 2) and temporal dilation 1, 4, 16, 64, each followed, in the paper's
    order, by the activation, dropout (0.5) and batch normalisation. Capsule block: a
    primary-capsule ``Conv3d`` (kernel (3, 1, 1), stride (2, 1, 1), no activation) whose
    ``4 * 8`` output channels are 4 capsule channels of dimension 8 at each
    (time, row, column), squashed; a fully connected capsule layer ``final_layer``
    (:class:`~robustemg.models.capsules.FCCaps`, self-attention routing) to ``n_outputs``
    capsules of dimension 8; the scores are the capsule lengths.

    The activation is ReLU by default: the paper does not name one, and ReLU is what
    Efficient-CapsNet (and so the Dilated Eff-Caps lineage) uses in its conv stem.

    With the defaults (2 grids, 410 samples, 65 gestures) the trunk outputs 119 time
    steps on a 2x2 patch, i.e. 4 * 119 * 2 * 2 = 1,904 primary capsules, and the model has
    9,450,640 parameters: convolutions 3,200 + 196,736 + 393,472 + 786,688, batch norm
    1,536, primary capsules 24,608, ``final_layer`` 7,920,640 (W) + 123,760 (b).

    Parameters
    ----------
    n_grids : int
        Input channels (electrode grids).
    n_times : int
        Window length in samples, at least ``min_times`` (173 by default).
    n_outputs : int
        Number of gestures (output capsules).
    patch : int or (int, int)
        The electrode patch ``(rows, cols)`` of each grid (an int: square); 6 is the paper.
    width : float
        Multiplies the conv filter counts and the number of primary capsule channels
        (rounded, at least 1; the capsule dimension stays 8); 1 is the paper.
    time_scale : float
        Multiplies the dilations 1, 4, 16, 64 (rounded half up, at least 1) so that a
        recording at another sampling rate keeps about the receptive field in seconds;
        see :func:`robustemg.models.time_scale_for`. Kernel lengths (3) and the
        primary stride (2) are unchanged.
    drop_prob : float
        Dropout rate after each conv activation; 0.5 in the paper.
    activation : type of nn.Module or str
        A class (or the name of one in ``torch.nn``) built with no arguments after each conv layer.
    seed : int or None
        Seeds a local ``torch.Generator`` for the initial weights; None uses torch's
        default generator.

    Attributes
    ----------
    hparams : dict
        The keyword arguments, JSON-friendly (the activation by name):
        ``build_model(name, **model.hparams)`` rebuilds the same model.
    min_times : int
        Receptive field in samples, ``2 * sum(dilations) + 1 + 2`` (173 by default).
    trunk_stride : int
        2: the primary capsules' stride; ``forward_windows`` needs an even step.
    feature_times : int
        Primary-capsule time steps per window.

    Input ``(batch, n_grids, n_times, rows, cols)`` (the paper: 6x6; the spatial kernel
    follows :func:`robustemg.models.base.spatial_kernels`, so 6x6 ends at 2x2 primary
    capsule positions and 14x4 at 10x1); output scores ``(batch, n_outputs)``, the
    output capsule lengths in [0, 1); trained with the margin loss (:meth:`loss`).

    References
    ----------
    .. [1] E. Tyacke, K. Gupta, J. Patel, R. Katoch, S. F. Atashzar, "From Unstable
       Contacts to Stable Control: A Deep Learning Paradigm for HD-sEMG in
       Neurorobotics", section III-B.
    .. [2] V. Mazzia, F. Salvetti, M. Chiaberge, "Efficient-CapsNet: capsule network
       with self-attention routing", Scientific Reports 11, 14634 (2021).
    """

    #: Paper filter counts of the four conv layers.
    FILTERS = (128, 128, 256, 256)
    #: Paper temporal dilations (at 2048 Hz).
    DILATIONS = (1, 4, 16, 64)
    #: Kernel of every conv layer (time, row, column).
    KERNEL = (3, 2, 2)
    #: Primary capsules: channels, capsule dimension, temporal kernel, temporal stride.
    PRIMARY_CHANNELS = 4
    CAPSULE_DIM = 8
    PRIMARY_KERNEL_TIME = 3
    PRIMARY_STRIDE = 2

    name = "capsnet3d"

    def __init__(
        self,
        *,
        n_grids: int = 2,
        n_times: int = 410,
        n_outputs: int = 65,
        patch: int | tuple[int, int] = 6,
        width: float = 1.0,
        time_scale: float = 1.0,
        drop_prob: float = 0.5,
        activation: Callable[[], nn.Module] = nn.ReLU,
        seed: int | None = None,
    ):
        super().__init__(n_grids=n_grids, n_times=n_times, n_outputs=n_outputs, patch=patch)
        self._set_scaling(
            width=width, time_scale=time_scale, drop_prob=drop_prob, activation=activation
        )
        self.filters = tuple(scale_count(n, self.width) for n in self.FILTERS)
        self.dilations = tuple(scale_time(d, self.time_scale) for d in self.DILATIONS)
        self.primary_channels = scale_count(self.PRIMARY_CHANNELS, self.width)
        self._record_hparams(seed, drop_prob=self.drop_prob, activation=self._activation_name())
        self._construct(seed)

    def _build_trunk(self) -> nn.Sequential:
        blocks: OrderedDict[str, nn.Module] = OrderedDict()
        in_channels = self.n_grids
        spaces = spatial_kernels(self.patch, len(self.filters), self.KERNEL[1])
        for index, (channels, dilation, space) in enumerate(
            zip(self.filters, self.dilations, spaces, strict=True), start=1
        ):
            blocks[f"block{index}"] = nn.Sequential(
                nn.Conv3d(in_channels, channels, (self.KERNEL[0], *space), dilation=(dilation, 1, 1)),
                self.activation(),
                Dropout(self.drop_prob) if self.drop_prob > 0 else nn.Identity(),
                nn.BatchNorm3d(channels),
            )
            in_channels = channels
        # Linear, as Efficient-CapsNet's primary capsules: the squash is the non-linearity.
        blocks["primary_caps"] = nn.Conv3d(
            in_channels,
            self.primary_channels * self.CAPSULE_DIM,
            (self.PRIMARY_KERNEL_TIME, 1, 1),
            stride=(self.PRIMARY_STRIDE, 1, 1),
        )
        return nn.Sequential(blocks)

    def _build_head(self, feature_shape: tuple[int, int, int, int]) -> None:
        _, times, height, width = feature_shape
        self.n_primary_capsules = self.primary_channels * times * height * width
        self.final_layer = FCCaps(
            self.n_primary_capsules, self.CAPSULE_DIM, self.n_outputs, self.CAPSULE_DIM
        )

    def primary_capsules(self, features: torch.Tensor) -> torch.Tensor:
        """Squashed primary capsules from trunk outputs.

        Channel ``c * 8 + d`` of the primary conv is component ``d`` of capsule channel
        ``c`` (Keras' channels-last reshape in Efficient-CapsNet groups them the same way).

        Parameters
        ----------
        features : torch.Tensor, shape (n, primary_channels * 8, feature_times, h, w)

        Returns
        -------
        torch.Tensor, shape (n, n_primary_capsules, 8)
            Capsule index ``((c * feature_times + t) * h + y) * w + x``.
        """
        n, _, times, height, width = features.shape
        caps = features.reshape(n, self.primary_channels, self.CAPSULE_DIM, times, height, width)
        caps = caps.permute(0, 1, 3, 4, 5, 2)  # (n, caps channel, T, h, w, capsule dim)
        caps = caps.reshape(n, -1, self.CAPSULE_DIM)  # (n, n_primary_capsules, capsule dim)
        return squash(caps)

    def output_capsules(self, features: torch.Tensor) -> torch.Tensor:
        """Gesture capsules ``(n, n_outputs, 8)`` from trunk outputs (see :meth:`head`)."""
        return self.final_layer(self.primary_capsules(features))

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """Capsule block: (n, 8 * primary_channels, feature_times, h, w) (2x2 at 6x6) -> lengths (n, n_outputs)."""
        return capsule_lengths(self.output_capsules(features))

    def loss(self, scores: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Margin loss of capsule lengths (..., n_outputs) against class indices (...)."""
        self._check_loss_args(scores, target)
        return margin_loss(scores, target)
