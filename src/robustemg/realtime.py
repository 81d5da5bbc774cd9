"""Real-time decoding: causal preprocessing and a trunk that computes only new time steps.

:class:`StreamingDecoder` is fed raw chunks of ``step_samples`` samples and returns the
scores of the newest ``window_samples`` window after each chunk, the paper's 200 ms
window every 10 ms. Two things make a step cheap:

- the preprocessing is causal and stateful (filter state, fixed z-score statistics),
  so each chunk is filtered once;
- every trunk layer keeps a ring buffer of the inputs its next outputs read (the
  whole window for the FFT layers, only the dilated taps' reach for the GEMM ones),
  and the head's input is a ring of the trunk's outputs over the window. The
  window advances by ``step_samples``, i.e. by ``step / stride`` positions at each
  layer, so a step computes only those new positions (CapsNet3D: 20 of 408..240 at
  each conv layer, 10 primary capsules; CNN3D: 20 new positions of its first three
  layers and the 14 and 11 its last two layers need) and runs the head on the newest
  window.

Convolutions are computed here directly on the ring buffers, laid out time-major and
channels-last ``(time, h, w, channels)`` so that the taps of new outputs are
contiguous: one im2col GEMM for short kernels and an overlap-save FFT for long ones
(CNN3D's 100-sample kernels), the formulations of :mod:`robustemg.models.fastconv`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
import scipy.signal
import torch
from torch import nn

from .augment import resolve_offsets
from .models import WindowModel
from .models.fastconv import FFT_MIN_KERNEL
from .preprocess import bandpass_sos

__all__ = ["StreamingDecoder", "ELEMENTWISE_MODULES", "ReplayReport", "replay"]

PATCH = 6
GRID = 8

#: Kernels of at most this many taps are one GEMM per tap on the unfolded input rows
#: (no copy); longer ones are one GEMM over an im2col copy of the taps.
_PER_TAP_MAX = 4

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


class _Ring:
    """Ring buffer over time of ``(capacity, h, w, c)`` frames, stored twice.

    Frame ``p`` lives at rows ``p % capacity`` and ``p % capacity + capacity``; any
    ``capacity`` consecutive frames are then one contiguous slice, so reading the taps
    of new outputs needs no copy and no wrap-around logic. Reads are checked against
    the positions the ring holds (the last ``capacity`` written).
    """

    def __init__(self, capacity: int, frame: tuple[int, ...], dtype: torch.dtype):
        self.capacity = capacity
        self.data = torch.zeros((2 * capacity, *frame), dtype=dtype)
        self.end = 0  # one past the newest position written

    def clear(self) -> None:
        """Zero the frames and forget the positions written."""
        self.data.zero_()
        self.end = 0

    def write(self, start: int, frames: torch.Tensor) -> None:
        """Store ``frames`` (n, h, w, c), n <= capacity, as positions ``start .. start + n - 1``."""
        n = frames.shape[0]
        if n > self.capacity:
            raise RuntimeError(f"ring write of {n} frames; it holds {self.capacity}")
        self.end = max(self.end, start + n)
        i = start % self.capacity
        first = min(n, self.capacity - i)  # frames before the wrap
        for row in (i, i + self.capacity):
            self.data[row : row + first] = frames[:first]
        if first < n:
            for row in (0, self.capacity):
                self.data[row : row + n - first] = frames[first:]

    def read(self, start: int, n: int) -> torch.Tensor:
        """Positions ``start .. start + n - 1`` (n <= capacity) as a contiguous view (n, h, w, c)."""
        if start < self.end - self.capacity or start + n > self.end:
            # A geometry bug would otherwise read stale or unwritten frames silently.
            raise RuntimeError(
                f"ring read of positions {start}..{start + n - 1}; it holds "
                f"{max(0, self.end - self.capacity)}..{self.end - 1}"
            )
        i = start % self.capacity
        return self.data[i : i + n]


@dataclass
class _Stage:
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
    source: _Ring | None = None  # the input over the window; unfolded for the GEMM path
    done: int = 0  # positions computed so far are [.., done)

    @property
    def span(self) -> int:
        """Input positions one output reads: ``dilation * (kernel - 1) + 1``."""
        return self.dilation * (self.kernel - 1) + 1


def _partial_irfft_matrix(n_fft: int, n: int) -> torch.Tensor:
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
class _Affine:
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


def _fold_affines(
    weight: torch.Tensor, bias: torch.Tensor, before: _Affine | None, post: list
) -> tuple[torch.Tensor, torch.Tensor, list, _Affine | None]:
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
    before : _Affine or None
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
    while post and isinstance(post[0], _Affine):
        affine = post.pop(0)
        weight = weight * affine.scale.view(-1, 1, 1, 1, 1)
        bias = bias * affine.scale + affine.shift
    after = post.pop() if len(post) > 1 and isinstance(post[-1], _Affine) else None
    return weight, bias, post, after


def _post_op(module: nn.Module) -> Callable[[torch.Tensor], torch.Tensor] | None:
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
        return _Affine(scale, shift)
    return module  # another element-wise activation: applied as is


def _block_modules(block: nn.Module) -> tuple[nn.Conv3d, list[nn.Module]]:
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


@dataclass
class _Preprocessor:
    """Causal band-pass, z-score and rectification of the chosen patch's channels."""

    sos: np.ndarray
    mean: np.ndarray  # (n_channels,) float64
    std: np.ndarray  # (n_channels,) float64
    zi: np.ndarray | None = field(default=None)


class StreamingDecoder:
    """Decode a stream of raw HD-sEMG chunks with a trained model, one window per chunk.

    Each :meth:`push` takes ``step_samples`` new raw samples of all electrodes, runs them
    through the causal preprocessing, and, once ``window_samples`` samples have arrived,
    returns the model's scores for the newest window (the last ``window_samples``
    preprocessed samples); before that it returns None.

    Preprocessing. The offline pipeline (:func:`robustemg.preprocess.prepare_subject`)
    filters each segment with a *zero-phase* Butterworth band-pass (``sosfiltfilt``),
    which needs the future of the signal. A stream cannot do that, so the decoder uses
    the *causal* filter with the same design (``bandpass_sos``: order ``order`` at each
    edge, ``low_hz``-``high_hz``) through ``scipy.signal.sosfilt`` with a filter state
    ``zi`` per channel, carried from chunk to chunk; the state starts at the steady
    state for the first sample (``sosfilt_zi`` times it), so a DC offset does not ring.
    Its magnitude response is the square root of the offline one's (4th instead of 8th
    order roll-off) and its phase is not zero: a model trained offline sees slightly
    different filtering when streamed. Then the z-score with the given training
    statistics ``mean``/``std`` (those of the prepared subject), the absolute value, and
    the 6x6 patch at ``offset``. Only the patch's channels are filtered.

    Trunk. The decoder copies the model (eval mode, CPU, float32) and walks its trunk
    ``model.features``: each block must be a ``Conv3d`` (valid padding) followed by
    element-wise modules (:data:`ELEMENTWISE_MODULES`; batch norm in eval mode is a
    per-channel affine map, folded into a neighbouring convolution). Every layer reads
    a ring buffer of its inputs laid out ``(time, h, w, channels)``, spatially unfolded
    for the GEMM layers and then holding only what the next outputs read (11.5 MB of
    rings for CapsNet3D at paper size instead of 60); a step computes only the new
    positions of each layer (``step_samples / stride`` of them, or fewer when a window
    needs fewer, as for CNN3D's last two layers), reading the dilated taps they need
    (a CapsNet layer with dilation ``d`` keeps ``2 d`` positions of history beyond
    them) from the layer below. Temporal kernels of at least ``FFT_MIN_KERNEL`` taps
    go through an overlap-save FFT (``use_fft``), shorter ones through one im2col
    GEMM. The stride-2 primary capsules need ``step_samples`` even (a multiple of the
    trunk stride), as ``forward_windows`` does. The layers' positions of the first
    window are computed as their inputs arrive, spreading its cost over the first
    chunks. Then the model's own ``head`` runs on the newest window (for CapsNet3D
    the capsule routing, whose no-grad path reads the 32 MB of capsule weights once
    per step: the step's memory floor at paper size).

    Parameters
    ----------
    model : WindowModel
        Trained CNN3D or CapsNet3D (any :class:`~robustemg.models.WindowModel` whose trunk
        has the structure above). Its weights are copied: later changes are not seen.
    fs : float
        Sampling rate of the stream in Hz.
    mean, std : array_like, shape (n_grids, 8, 8)
        Z-score statistics of the prepared training data (``PreparedSubject.mean``,
        ``.std``).
    offset : "center" or (row, col)
        Which 6x6 patch of the 8x8 grids to decode (both grids the same).
    low_hz, high_hz : float
        Band-pass edges in Hz.
    order : int
        Butterworth order of each edge.
    window_samples : int
        Window length, the model's ``n_times``.
    step_samples : int
        Samples per chunk: the hop between decoded windows.
    use_fft : bool or None
        FFT for long temporal kernels; None (default) uses it for kernels of at least
        ``FFT_MIN_KERNEL`` taps, False always uses the GEMM.

    Attributes
    ----------
    n_received : int
        Raw samples pushed so far.
    """

    def __init__(
        self,
        model: WindowModel,
        *,
        fs: float,
        mean: np.ndarray,
        std: np.ndarray,
        offset: str | tuple[int, int] = "center",
        low_hz: float = 10.0,
        high_hz: float = 500.0,
        order: int = 4,
        window_samples: int,
        step_samples: int,
        use_fft: bool | None = None,
    ):
        if not isinstance(model, WindowModel):
            raise ValueError(
                f"model must be a robustemg WindowModel (CNN3D, CapsNet3D), got {type(model).__name__}"
            )
        model.check_window_geometry(window_samples, step_samples)
        self.n_grids = model.n_grids
        self.n_outputs = model.n_outputs
        self.fs = float(fs)
        self.window_samples = window_samples
        self.step_samples = step_samples
        self.offset = resolve_offsets("center" if offset in ("center", "centre") else [offset])[0]
        self._pre = self._make_preprocessor(mean, std, fs, low_hz, high_hz, order)

        self._model = copy.deepcopy(model).cpu().float().eval()
        for p in self._model.parameters():
            p.requires_grad_(False)
        self._stages = self._compile_trunk(self._model, use_fft)
        first = self._stages[0]
        if first.source.data.shape[1:] == (PATCH, PATCH, self.n_grids):
            self._input = first.source  # the first layer reads plain frames: share the ring
        else:
            self._input = _Ring(window_samples, (PATCH, PATCH, self.n_grids), torch.float32)
        last = self._stages[-1]
        self._features = _Ring(last.t_out, (last.h_out, last.w_out, last.c_out), torch.float32)
        with torch.inference_mode():
            # Warm the head once (capsule weight layout, allocator) outside the stream.
            self._model.head(torch.zeros(1, last.c_out, last.t_out, last.h_out, last.w_out))
        # The first decoded window ends with the first chunk that completes it.
        self._first_end = -(-window_samples // step_samples) * step_samples
        self.n_received = 0

    # -- construction ----------------------------------------------------------------------

    def _make_preprocessor(self, mean, std, fs, low_hz, high_hz, order) -> _Preprocessor:
        expected = (self.n_grids, GRID, GRID)
        mean, std = np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)
        for name, value in (("mean", mean), ("std", std)):
            if value.shape != expected:
                raise ValueError(f"{name} has shape {value.shape}; expected {expected}")
            if not np.isfinite(value).all():
                raise ValueError(f"{name} has non-finite values; expected finite statistics")
        if (std <= 0).any():
            raise ValueError(f"std has {(std <= 0).sum()} value(s) <= 0; expected positive stds")
        r, c = self.offset
        sl = (slice(None), slice(r, r + PATCH), slice(c, c + PATCH))
        # Channel order (grid, row, col) of the patch, as the chunks are flattened.
        return _Preprocessor(
            sos=bandpass_sos(fs, low_hz, high_hz, order),
            mean=mean[sl].reshape(-1),
            std=std[sl].reshape(-1),
        )

    def _compile_trunk(self, model: WindowModel, use_fft: bool | None) -> list[_Stage]:
        stages: list[_Stage] = []
        t_in, h_in, w_in, c_in = self.window_samples, PATCH, PATCH, self.n_grids
        new_in = self.step_samples
        pending: _Affine | None = None  # the layer below's trailing batch norm
        for name, block in model.features.named_children():
            conv, tail = _block_modules(block)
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
            weight, bias, post, pending = _fold_affines(
                conv.weight.detach().double(),  # (c_out, c_in, k, kh, kw)
                conv.bias.detach().double()
                if conv.bias is not None
                else torch.zeros(conv.out_channels, dtype=torch.float64),
                pending,
                [op for op in map(_post_op, tail) if op is not None],
            )
            stage = _Stage(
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
                stage.inverse = _partial_irfft_matrix(stage.n_fft, hop).float()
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
                # 55 MB for CapsNet3D at paper size, far out of cache.
                capacity = min(t_in, s * stage.new + stage.span - 1 + new_in)
            stage.source = _Ring(capacity, frame, torch.float32)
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

    # -- preprocessing ---------------------------------------------------------------------

    def preprocess(self, chunk: np.ndarray) -> np.ndarray:
        """Causally filter, z-score, rectify and crop one raw chunk, advancing the filter state.

        :meth:`push` calls this; call it directly only to inspect the preprocessing (it
        moves the filter state on without feeding the trunk).

        Parameters
        ----------
        chunk : array_like, shape (n_grids, n_samples, 8, 8)
            Raw signal of all electrodes.

        Returns
        -------
        ndarray of float32, shape (n_grids, n_samples, 6, 6)
            The patch at ``offset``, preprocessed.
        """
        chunk = np.asarray(chunk)
        if chunk.ndim != 4 or chunk.shape[0] != self.n_grids or chunk.shape[2:] != (GRID, GRID):
            raise ValueError(
                f"chunk has shape {chunk.shape}; expected (n_grids={self.n_grids}, n_samples, 8, 8)"
            )
        n = chunk.shape[1]
        r, c = self.offset
        patch = chunk[:, :, r : r + PATCH, c : c + PATCH].astype(np.float64)  # (G, n, 6, 6)
        flat = patch.transpose(1, 0, 2, 3).reshape(n, -1)  # (n, G*36): time first for sosfilt
        pre = self._pre
        if pre.zi is None:
            # Steady state for the first sample: a DC offset does not ring through the filter.
            pre.zi = scipy.signal.sosfilt_zi(pre.sos)[:, :, None] * flat[0]  # (sections, 2, G*36)
        filtered, pre.zi = scipy.signal.sosfilt(pre.sos, flat, axis=0, zi=pre.zi)
        z = np.abs((filtered - pre.mean) / pre.std).astype(np.float32)  # (n, G*36)
        return np.ascontiguousarray(z.reshape(n, self.n_grids, PATCH, PATCH).transpose(1, 0, 2, 3))

    # -- streaming -------------------------------------------------------------------------

    @torch.inference_mode()
    def push(self, chunk: np.ndarray) -> np.ndarray | None:
        """Feed ``step_samples`` raw samples; scores of the newest window once one is full.

        Parameters
        ----------
        chunk : array_like, shape (n_grids, step_samples, 8, 8)

        Returns
        -------
        ndarray of float32, shape (n_outputs,), or None
            The model's scores (logits for CNN3D, capsule lengths for CapsNet3D) for the
            last ``window_samples`` preprocessed samples; None while fewer than
            ``window_samples`` samples have arrived.
        """
        chunk = np.asarray(chunk)
        if chunk.ndim != 4 or chunk.shape[1] != self.step_samples:
            raise ValueError(
                f"chunk has shape {chunk.shape}; expected (n_grids={self.n_grids}, "
                f"step_samples={self.step_samples}, 8, 8)"
            )
        z = self.preprocess(chunk)  # (G, step, 6, 6)
        frames = torch.from_numpy(z.transpose(1, 2, 3, 0))  # (step, 6, 6, G): time-major
        # Input position 0 is the first window's first sample; earlier samples only
        # moved the filter state on, as do samples older than the newest window when
        # a chunk is longer than a window.
        first_start = self._first_end - self.window_samples
        start = self.n_received - first_start
        self.n_received += self.step_samples
        end = start + self.step_samples
        skip = max(0, -start, end - self.window_samples - start)
        if skip < self.step_samples:
            if self._input is not self._stages[0].source:
                self._input.write(start + skip, frames[skip:])
            self._feed(0, start + skip, frames[skip:])
        window = max(0, (self.n_received - self._first_end) // self.step_samples)
        self._advance(window, available=self.n_received - first_start)
        if self.n_received < self._first_end:
            return None
        return self._head(window).numpy()

    def _advance(self, window: int, available: int) -> None:
        """Compute every layer's positions of window ``window`` whose inputs exist."""
        for stage in self._stages:
            lo = window * stage.advance
            hi = lo + stage.t_out
            stage.done = max(stage.done, lo)  # positions of earlier windows are never needed
            ready = (available - stage.span) // stage.stride + 1 if available >= stage.span else 0
            end = min(hi, ready)
            if end > stage.done:
                self._compute(stage, stage.done, end)
                stage.done = end
            available = stage.done

    def _compute(self, stage: _Stage, q0: int, q1: int) -> None:
        """Outputs ``q0 .. q1 - 1`` of ``stage`` from its input ring, fed to the next layer."""
        index = self._stages.index(stage)
        if stage.spectrum is None:
            self._feed(index + 1, q0, self._gemm_outputs(stage, q0, q1))
            return
        hop = stage.n_fft - stage.kernel + 1  # valid outputs per FFT block
        for a in range(q0, q1, hop):
            self._feed(index + 1, a, self._fft_outputs(stage, a, min(q1, a + hop)))

    def _feed(self, index: int, start: int, frames: torch.Tensor) -> None:
        """Write output frames (n, h, w, c) of layer ``index - 1`` where layer ``index`` reads."""
        if index == len(self._stages):
            self._features.write(start, frames)
            return
        stage = self._stages[index]
        if stage.taps is not None and stage.kh * stage.kw > 1:
            frames = torch.cat(
                [
                    frames[:, dy : dy + stage.h_out, dx : dx + stage.w_out]
                    for dy in range(stage.kh)
                    for dx in range(stage.kw)
                ],
                dim=-1,
            )  # (n, h_out, w_out, kh*kw*c_in) in (dy, dx, c_in) order
        stage.source.write(start, frames)

    @staticmethod
    def _gemm_outputs(stage: _Stage, q0: int, q1: int) -> torch.Tensor:
        n, s, d = q1 - q0, stage.stride, stage.dilation
        if stage.kernel > _PER_TAP_MAX:
            # Long kernel: one GEMM over the im2col of the new outputs' taps.
            block = stage.source.read(s * q0, s * (n - 1) + stage.span)  # (t, h_out, w_out, K)
            s_t, s_h, s_w, _ = block.stride()
            rows = block.as_strided(
                (n, stage.h_out, stage.w_out, stage.kernel, block.shape[-1]),
                (s * s_t, s_h, s_w, d * s_t, 1),
                block.storage_offset(),
            )  # (n, h_out, w_out, tap, kh*kw*c_in): a view
            columns = rows.reshape(n * stage.h_out * stage.w_out, -1)  # (n*h*w, k*kh*kw*c_in)
            out = torch.addmm(stage.bias, columns, stage.taps.view(-1, stage.c_out))
            return StreamingDecoder._finish(stage, out)
        out = None
        for j in range(stage.kernel):
            # Tap j of outputs q0..q1-1 reads unfolded input frames s*q + j*dilation:
            # contiguous rows, so each tap is one GEMM without any copy.
            frames = stage.source.read(s * q0 + j * d, s * (n - 1) + 1)[::s]
            rows = frames.reshape(n * stage.h_out * stage.w_out, -1)  # (n*h_out*w_out, kh*kw*c_in)
            if out is None:
                out = torch.addmm(stage.bias, rows, stage.taps[j])  # (n*h_out*w_out, c_out)
            else:
                out.addmm_(rows, stage.taps[j])
        return StreamingDecoder._finish(stage, out)

    @staticmethod
    def _fft_outputs(stage: _Stage, q0: int, q1: int) -> torch.Tensor:
        n, positions = q1 - q0, stage.h_out * stage.w_out
        block = stage.source.read(q0, n + stage.kernel - 1)  # (n + k - 1, h, w, c_in)
        spec = torch.fft.rfft(block, n=stage.n_fft, dim=0)  # (bins, h, w, c_in)
        taps = torch.cat(
            [
                spec[:, dy : dy + stage.h_out, dx : dx + stage.w_out]
                for dy in range(stage.kh)
                for dx in range(stage.kw)
            ],
            dim=-1,
        )  # (bins, h_out, w_out, K = kh*kw*c_in) in (dy, dx, c_in) order
        taps = taps.reshape(taps.shape[0], positions, -1)  # (bins, P, K)
        product = torch.matmul(taps, stage.spectrum)  # (bins, P, c_out), complex
        # Only the first n outputs of the block are wanted (the rest wrap around): the
        # inverse real FFT restricted to them is one small real GEMM over the (bin,
        # re/im) planes, half the cost of irfft here.
        planes = torch.view_as_real(product).permute(0, 3, 1, 2)  # (bins, re/im, P, c_out)
        out = torch.mm(stage.inverse[:n], planes.reshape(-1, positions * stage.c_out))
        return StreamingDecoder._finish(stage, out.view(-1, stage.c_out).add_(stage.bias))

    @staticmethod
    def _finish(stage: _Stage, rows: torch.Tensor) -> torch.Tensor:
        """The block's element-wise tail on (n*h_out*w_out, c_out) rows, as frames (n, h, w, c)."""
        for op in stage.post:
            rows = op(rows)
        return rows.view(-1, stage.h_out, stage.w_out, stage.c_out)  # (n, h_out, w_out, c_out)

    def _head(self, window: int) -> torch.Tensor:
        last = self._stages[-1]
        lo = window * last.advance
        feats = self._features.read(lo, last.t_out)  # (T, h, w, C), oldest first
        x = feats.permute(3, 0, 1, 2).unsqueeze(0)  # (1, C, T, h, w)
        return self._model.head(x)[0]

    # -- inspection ------------------------------------------------------------------------

    def window(self) -> np.ndarray:
        """The preprocessed samples of the newest window, the input of the last scores.

        Returns
        -------
        ndarray of float32, shape (n_grids, window_samples, 6, 6)

        Raises
        ------
        ValueError
            Before the first window is full.
        """
        if self.n_received < self._first_end:
            raise ValueError(
                f"window: {self.n_received} samples received; the first window is full after "
                f"{self._first_end}"
            )
        window = (self.n_received - self._first_end) // self.step_samples
        frames = self._input.read(window * self.step_samples, self.window_samples)
        return frames.permute(3, 0, 1, 2).numpy().copy()  # (G, window, 6, 6)

    def reset(self) -> None:
        """Forget the stream: filter state, received samples and cached activations."""
        self._pre.zi = None
        self.n_received = 0
        self._input.clear()  # (may be the first layer's source, cleared again below)
        self._features.clear()
        for stage in self._stages:
            stage.done = 0
            stage.source.clear()


@dataclass
class ReplayReport:
    """What :func:`replay` measured.

    Attributes
    ----------
    step_ms : ndarray of float, shape (n_steps,)
        Wall time of each :meth:`StreamingDecoder.push` that returned scores, in ms.
    late_steps : int
        Steps whose processing ran past the arrival of the next chunk (real-time
        replay only; 0 with ``speed=0``).
    segments : pandas.DataFrame
        One row per replayed segment: ``segment, gesture, repetition, n_steps,
        step_accuracy`` (scored windows inside the labelled part whose argmax is the
        gesture) and ``decision`` (the majority of the last ``vote_steps`` predictions
        at the end of the labelled part) with ``correct``.
    """

    step_ms: np.ndarray
    late_steps: int
    segments: object  # pandas.DataFrame

    def percentiles(self) -> dict[str, float]:
        """``p50, p90, p99, max`` of the step times in ms."""
        p50, p90, p99 = np.percentile(self.step_ms, [50, 90, 99])
        return {"p50": p50, "p90": p90, "p99": p99, "max": float(self.step_ms.max())}


def replay(
    decoder: StreamingDecoder,
    segments,
    *,
    speed: float = 1.0,
    vote_steps: int = 10,
    clock: Callable[[], float] | None = None,
    sleep: Callable[[float], None] | None = None,
) -> ReplayReport:
    """Stream raw segments through ``decoder``, one after another, at real time or faster.

    Each segment (raw signal with its context, as loaded) is a separate stream: the
    decoder is reset before it, fed ``step_samples`` chunks from its first sample,
    and the windows that lie inside the labelled part are scored against the
    segment's gesture.

    Parameters
    ----------
    decoder : StreamingDecoder
    segments : robustemg.data.Segments
        Raw (unfiltered) segments, ``emg`` ``(n, n_grids, n_samples, 8, 8)``, with
        ``context_samples`` on each side of the labelled part.
    speed : float
        1 replays at the recording's pace (a chunk every ``step_samples / fs`` s), 2
        twice as fast, 0 as fast as possible.
    vote_steps : int
        Predictions in the majority vote of the decision.
    clock, sleep : callable, optional
        ``time.perf_counter`` and ``time.sleep`` by default (tests pass fakes).

    Returns
    -------
    ReplayReport
    """
    import time

    import pandas as pd

    if not (isinstance(speed, int | float) and speed >= 0 and math.isfinite(speed)):
        raise ValueError(f"speed={speed!r}: expected a number >= 0 (0 = as fast as possible)")
    if isinstance(vote_steps, bool) or not isinstance(vote_steps, int) or vote_steps < 1:
        raise ValueError(f"vote_steps must be an int >= 1, got {vote_steps!r}")
    clock = clock or time.perf_counter
    sleep = sleep or time.sleep
    step, window = decoder.step_samples, decoder.window_samples
    period_s = step / decoder.fs / speed if speed > 0 else 0.0
    first, last = segments.context_samples, segments.context_samples + segments.labelled_samples
    times, rows, late = [], [], 0
    for index in range(segments.n_segments):
        decoder.reset()
        gesture = int(segments.gesture[index])
        predictions = []
        due = clock()
        for start in range(0, segments.n_samples - step + 1, step):
            if period_s:
                due += period_s  # the chunk is complete at this time
                wait = due - clock()
                if wait > 0:
                    sleep(wait)
                elif start:
                    late += 1
            t0 = clock()
            scores = decoder.push(segments.emg[index, :, start : start + step])
            elapsed = clock() - t0
            end = start + step  # the window ends with this chunk
            if scores is None:
                continue
            times.append(elapsed * 1e3)
            if end - window >= first and end <= last:
                predictions.append(int(np.argmax(scores)))
        votes = np.bincount(predictions[-vote_steps:], minlength=decoder.n_outputs)
        decision = int(votes.argmax()) if predictions else -1
        rows.append(
            {
                "segment": index,
                "gesture": gesture,
                "repetition": int(segments.repetition[index]),
                "n_steps": len(predictions),
                "step_accuracy": float(np.mean(np.equal(predictions, gesture)))
                if predictions
                else float("nan"),
                "decision": decision,
                "correct": decision == gesture,
            }
        )
    if not times:
        raise ValueError(
            f"no segment is long enough for a window: {segments.n_samples} samples, window {window}"
        )
    return ReplayReport(step_ms=np.asarray(times), late_steps=late, segments=pd.DataFrame(rows))
