"""Compile a model's trunk for streaming: batch-norm folding, ring layouts, partial inverse FFTs.

Each trunk block (a ``Conv3d`` and its element-wise tail) becomes a :class:`Stage`:
the geometry of one window at that layer, the convolution's weights in the layout
the decoder computes with (per-tap GEMM matrices for short kernels, tap spectra for
long ones, with the first rows of an inverse real FFT as a real matrix), the
per-channel affine maps of eval-mode batch norms folded into the weights, and the
input ring the layer reads: laid out ``(time, h, w, channels)``, spatially unfolded
for the GEMM layers and then holding only what a step's new outputs read.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import scipy.fft
import torch
from torch import nn

from ..augmentation.masks import PATCH_SIZE
from ..models import WindowModel
from ..models.fastconv import FFT_MIN_KERNEL
from .ring import Ring

__all__ = [
    "ELEMENTWISE_MODULES",
    "Affine",
    "Stage",
    "block_modules",
    "compile_trunk",
    "fold_affines",
    "partial_irfft_matrix",
    "post_op",
]

#: Modules a trunk block may contain after its Conv3d: per-element (or per-channel, for
#: batch norm in eval mode) maps, which commute with computing time steps separately.
#: Dropout is the identity at inference.
ELEMENTWISE_MODULES: tuple[type[nn.Module], ...] = (
    nn.ReLU,
    nn.ReLU6,
    nn.ELU,
    nn.LeakyReLU,
    nn.GELU,
    nn.SiLU,
    nn.Tanh,
    nn.Sigmoid,
    nn.Softplus,
    nn.Identity,
    nn.Dropout,
    nn.BatchNorm3d,
)


@dataclass
class Stage:
    """One trunk conv layer and its element-wise tail, with the geometry of a window."""

    name: str
    kernel: int  # temporal taps
    dilation: int
    stride: int
    kh: int
    kw: int
    c_in: int
    c_out: int
    h_out: int
    w_out: int
    t_out: int  # output positions a window needs
    advance: int  # positions the window moves by per step at this layer
    new: int  # output positions one step adds: min(advance, t_out)
    bias: torch.Tensor  # (c_out,)
    post: list[Callable[[torch.Tensor], torch.Tensor]]  # in place on (n, c_out)
    taps: torch.Tensor | None = None  # (kernel, kh*kw*c_in, c_out) for the GEMM path
    spectrum: torch.Tensor | None = None  # (bins, kh*kw*c_in, c_out) for the FFT path
    inverse: torch.Tensor | None = None  # (hop, 2*bins) real: the first outputs of an irfft
    n_fft: int = 0
    source: Ring | None = None  # the input over the window; unfolded for the GEMM path
    done: int = 0  # positions computed so far are [.., done)

    @property
    def span(self) -> int:
        """Input positions one output reads: ``dilation * (kernel - 1) + 1``."""
        return self.dilation * (self.kernel - 1) + 1


def partial_irfft_matrix(n_fft: int, n: int) -> torch.Tensor:
    """The first ``n`` samples of ``irfft(X, n_fft)`` as a matrix over X's real and imaginary parts.

    ``x[t] = (1/N) sum_b w_b (Re X_b cos(2 pi b t / N) - Im X_b sin(2 pi b t / N))``
    with ``w_b = 2`` except for the DC bin and (``N`` even) the Nyquist bin, whose
    imaginary parts ``irfft`` ignores, as here (their sines are 0).

    Returns
    -------
    torch.Tensor, float64, shape (n, 2 * (n_fft // 2 + 1))
        Column ``2 * b`` multiplies ``Re X_b``, ``2 * b + 1`` multiplies ``Im X_b``.
    """
    bins = n_fft // 2 + 1
    b = torch.arange(bins, dtype=torch.float64)
    weight = torch.full((bins,), 2.0, dtype=torch.float64)
    weight[0] = 1.0
    if n_fft % 2 == 0:
        weight[-1] = 1.0
    angle = 2 * math.pi * torch.outer(torch.arange(n, dtype=torch.float64), b) / n_fft
    matrix = torch.stack([torch.cos(angle), -torch.sin(angle)], dim=-1) * weight[:, None] / n_fft
    if n_fft % 2 == 0:
        matrix[:, -1, 1] = 0.0  # sin(pi t) is 0 in exact arithmetic
    matrix[:, 0, 1] = 0.0
    return matrix.reshape(n, 2 * bins)


@dataclass
class Affine:
    """A per-channel affine map ``y * scale + shift`` (eval-mode batch norm), float64.

    Kept apart from the other element-wise maps so that the trunk compiler can fold it
    into a neighbouring convolution instead of applying it to every step's outputs.
    """

    scale: torch.Tensor  # (channels,)
    shift: torch.Tensor  # (channels,)

    def __post_init__(self) -> None:
        # float32 copies for the rows it is applied to, made once rather than per step
        self._scale32, self._shift32 = self.scale.float(), self.shift.float()

    def __call__(self, rows: torch.Tensor) -> torch.Tensor:
        """Apply in place to (n, channels) float32 rows."""
        return rows.mul_(self._scale32).add_(self._shift32)


def fold_affines(
    weight: torch.Tensor, bias: torch.Tensor, before: Affine | None, post: list
) -> tuple[torch.Tensor, torch.Tensor, list, Affine | None]:
    """Fold affine maps next to a convolution into its weights; exact up to rounding.

    ``before`` acts on the conv's input channels (a trailing affine of the layer
    below): ``conv(x * a + b) = conv'(x)`` with the weights scaled per input channel
    and ``bias + sum(weight * b)``. Leading affines of ``post`` act on its output
    channels: ``conv(x) * a + b`` scales the weights per output channel. A trailing
    affine of ``post`` (after the non-linearity) is returned to be folded into the
    next layer in turn.

    Parameters
    ----------
    weight : torch.Tensor, float64, shape (c_out, c_in, k, kh, kw)
    bias : torch.Tensor, float64, shape (c_out,)
    before : Affine or None
        Over ``c_in`` channels.
    post : list
        The block's maps after the conv, in order.

    Returns
    -------
    weight, bias, post, after
        The folded conv, the maps still to apply, and the trailing affine (or None).
    """
    if before is not None:
        bias = bias + (weight * before.shift.view(1, -1, 1, 1, 1)).sum(dim=(1, 2, 3, 4))
        weight = weight * before.scale.view(1, -1, 1, 1, 1)
    post = list(post)
    while post and isinstance(post[0], Affine):
        affine = post.pop(0)
        weight = weight * affine.scale.view(-1, 1, 1, 1, 1)
        bias = bias * affine.scale + affine.shift
    after = post.pop() if len(post) > 1 and isinstance(post[-1], Affine) else None
    return weight, bias, post, after


def post_op(module: nn.Module) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """The in-place map on (n, channels) rows that ``module`` is at inference; None for identity."""
    if isinstance(module, nn.Identity | nn.Dropout):
        return None
    if isinstance(module, nn.ReLU):
        return torch.relu_
    if isinstance(module, nn.BatchNorm3d):
        if module.running_mean is None or module.running_var is None:
            raise ValueError(
                f"{module}: batch norm without running statistics cannot be streamed; "
                "expected track_running_stats=True"
            )
        # Eval-mode batch norm is a per-channel affine map: fold it into scale and shift.
        scale = 1.0 / torch.sqrt(module.running_var.detach().double() + module.eps)
        if module.weight is not None:
            scale = scale * module.weight.detach().double()
        shift = -module.running_mean.detach().double() * scale
        if module.bias is not None:
            shift = shift + module.bias.detach().double()
        return Affine(scale, shift)
    return module  # another element-wise activation: applied as is


def block_modules(block: nn.Module) -> tuple[nn.Conv3d, list[nn.Module]]:
    """A trunk block as (its Conv3d, the element-wise modules after it)."""
    if isinstance(block, nn.Conv3d):
        return block, []
    children = list(block.children()) if isinstance(block, nn.Sequential) else []
    if not children or not isinstance(children[0], nn.Conv3d):
        raise ValueError(
            f"trunk block {type(block).__name__} cannot be streamed: expected a Conv3d or an "
            "nn.Sequential starting with a Conv3d"
        )
    tail = children[1:]
    for module in tail:
        if not isinstance(module, ELEMENTWISE_MODULES):
            raise ValueError(
                f"trunk block contains {type(module).__name__}, which is not element-wise; "
                f"expected only {', '.join(m.__name__ for m in ELEMENTWISE_MODULES)} after the Conv3d"
            )
    return children[0], tail


def compile_trunk(
    model: WindowModel,
    *,
    window_samples: int,
    step_samples: int,
    n_grids: int,
    use_fft: bool | None = None,
) -> list[Stage]:
    """Compile ``model.features`` into streaming stages, one per Conv3d block.

    Each block must be a ``Conv3d`` (valid padding, groups 1, spatial stride 1)
    followed by element-wise modules (:data:`ELEMENTWISE_MODULES`). Eval-mode batch
    norms are folded into the convolution next to them. A temporal kernel of at least
    ``FFT_MIN_KERNEL`` taps (undilated, stride 1) gets the spectrum of its taps and
    the partial inverse FFT of an overlap-save block; a shorter one its taps as GEMM
    matrices, in the row order of its spatially unfolded input ring.

    Parameters
    ----------
    model : WindowModel
        In eval mode, float32, on the CPU (the decoder's own copy).
    window_samples, step_samples : int
        The decoded window and the hop between windows, in input samples.
    n_grids : int
        Input channels of the first layer. The input patch is ``model.patch``.
    use_fft : bool or None
        None: FFT for long kernels as above; False: GEMM everywhere; True: FFT for
        every undilated stride-1 layer.

    Returns
    -------
    list of Stage
        In trunk order, each with an empty input ring sized for one step's reads.

    Raises
    ------
    ValueError
        If a block cannot be streamed (naming the block and what was expected).
    """
    stages: list[Stage] = []
    # The input patch: the model's (rows, cols), the paper's 6x6 for a model without one.
    h_in, w_in = getattr(model, "patch", (PATCH_SIZE, PATCH_SIZE))
    t_in, c_in = window_samples, n_grids
    new_in = step_samples
    pending: Affine | None = None  # the layer below's trailing batch norm
    for name, block in model.features.named_children():
        conv, tail = block_modules(block)
        k, kh, kw = conv.kernel_size
        d, s = conv.dilation[0], conv.stride[0]
        if conv.padding != (0, 0, 0) or conv.groups != 1 or conv.stride[1:] != (1, 1):
            raise ValueError(
                f"{name}: {conv} cannot be streamed; expected valid padding, groups=1 and "
                "spatial stride 1"
            )
        if conv.dilation[1:] != (1, 1) or conv.in_channels != c_in:
            raise ValueError(f"{name}: {conv} does not fit its input ({c_in} channels)")
        span = d * (k - 1) + 1
        t_out = (t_in - span) // s + 1
        # Eval-mode batch norms are folded into the convolutions next to them (two
        # passes over every step's outputs fewer; equal up to float rounding).
        weight, bias, post, pending = fold_affines(
            conv.weight.detach().double(),  # (c_out, c_in, k, kh, kw)
            conv.bias.detach().double()
            if conv.bias is not None
            else torch.zeros(conv.out_channels, dtype=torch.float64),
            pending,
            [op for op in map(post_op, tail) if op is not None],
        )
        stage = Stage(
            name=name,
            kernel=k,
            dilation=d,
            stride=s,
            kh=kh,
            kw=kw,
            c_in=c_in,
            c_out=conv.out_channels,
            h_out=h_in - kh + 1,
            w_out=w_in - kw + 1,
            t_out=t_out,
            advance=new_in // s,
            new=min(t_out, new_in // s),
            bias=bias.float(),
            post=post,
        )
        fft = k >= FFT_MIN_KERNEL and d == 1 and s == 1 if use_fft is None else use_fft
        if fft and d == 1 and s == 1:
            # One block holds a step's new outputs and their k - 1 samples of history.
            stage.n_fft = scipy.fft.next_fast_len(stage.new + k - 1, real=True)
            taps = weight.permute(2, 3, 4, 1, 0).reshape(k, kh * kw * c_in, stage.c_out)
            spectrum = torch.fft.rfft(taps, n=stage.n_fft, dim=0).conj()
            # (bins, kh*kw*c_in, c_out); conj: Conv3d is a correlation
            stage.spectrum = spectrum.to(torch.complex64).contiguous()
            hop = stage.n_fft - k + 1  # outputs of a block (more than `new` at the start)
            stage.inverse = partial_irfft_matrix(stage.n_fft, hop).float()
        else:
            # Rows in (dy, dx, c_in) order, that of the unfolded input frames.
            stage.taps = weight.permute(2, 3, 4, 1, 0).reshape(k, -1, stage.c_out)
            stage.taps = stage.taps.float().contiguous()
        # The GEMM path reads its input spatially unfolded: each frame is unfolded
        # once when written instead of once per tap when read.
        frame = (
            (stage.h_out, stage.w_out, kh * kw * c_in)
            if stage.taps is not None
            else (h_in, w_in, c_in)
        )
        capacity = t_in
        if stage.taps is not None:
            # A step's new outputs read the last s * new + span - 1 inputs; one more
            # chunk of them as slack. The unfolded input over a whole window would be
            # many times larger, far out of cache at paper size.
            capacity = min(t_in, s * stage.new + stage.span - 1 + new_in)
        stage.source = Ring(capacity, frame, torch.float32)
        stages.append(stage)
        t_in, h_in, w_in, c_in, new_in = (
            t_out,
            stage.h_out,
            stage.w_out,
            stage.c_out,
            new_in // s,
        )
    if not stages:
        raise ValueError("the model's trunk has no Conv3d layer to stream")
    if pending is not None:  # the last layer's trailing batch norm: no conv to fold into
        stages[-1].post.append(pending)
    return stages
