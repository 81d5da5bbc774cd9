"""Exact fast formulations of the models' valid ``Conv3d`` layers, chosen per layer.

CNN3D's temporal kernels are 100 samples long. On CPU, ``F.conv3d`` falls back to
``slow_conv3d`` (im2col + GEMM) for them and is memory bound. Of the alternatives
(``bench/bench_conv.py`` compares them: mkldnn/``slow_conv3d`` as-is,
``channels_last_3d``, unfold + matmul, the spatial taps folded into channels so that
the layer becomes a ``Conv2d`` over time, and FFT) the FFT wins for every layer with
a long kernel, on a window and on a segment, while being *more* accurate than the
direct float32 sum (the FFT's error grows with log n, a direct sum's with the kernel
length).

The FFT formulation is overlap-save: the input is cut into overlapping blocks of
``n_fft`` samples; in the frequency domain the layer is, per frequency bin, one
complex matrix product ``(C_out, C_in * kh * kw) @ (C_in * kh * kw, batch * blocks *
h_out * w_out)`` (the spatial taps folded into the contraction), and each block gives
``n_fft - k + 1`` valid outputs. Short kernels (CapsNet3D's 3 taps, CNN3D's last layer)
gain nothing from an FFT. CNN3D's last layer (4 taps, 64 channels, 2x2 -> 1x1) is
one GEMM over a channels-last im2col (``conv3d_im2col``), faster than
``F.conv3d``, which sends batch-1 inputs of this size to ``slow_conv3d``; CapsNet3D's
dilated 3-tap layers use oneDNN's ``F.conv3d`` on ``channels_last_3d`` input for
dilations 4 and 16, and three accumulating GEMMs over a time-major, spatially folded
copy of the input (``conv3d_taps``) for dilation 64.

Everything here is differentiable (``torch.fft`` and ``matmul``), so training uses the
same formulation. In inference (no grad) the kernel spectra are cached per weight
version, so evaluating many segments transforms each kernel once.
"""

from __future__ import annotations

import weakref

import scipy.fft
import torch
import torch.nn.functional as F
from torch import nn

from .switches import fast_paths_enabled

__all__ = [
    "FFT_MIN_KERNEL",
    "FFT_MAX_BLOCK",
    "conv3d",
    "conv3d_fft",
    "conv3d_im2col",
    "conv3d_taps",
    "fft_block_samples",
    "kernel_spectrum",
    "uses_channels_last",
    "uses_taps",
    "uses_fft",
    "uses_im2col",
]

#: Temporal kernels at least this long go through the FFT: at 100 taps it beats every
#: direct form, at 3-4 taps it is slower (bench/bench_conv.py).
FFT_MIN_KERNEL = 16

#: Longest FFT block. Long segments are cut into overlapping blocks of this size:
#: kernel spectra stay small (cheap to compute when training) and the per-bin
#: matrix products get more columns (bench/bench_conv.py compares block sizes).
FFT_MAX_BLOCK = 512


def uses_fft(conv: nn.Conv3d) -> bool:
    """True when :func:`conv3d` computes ``conv`` by FFT (long, undilated, valid, stride 1)."""
    return (
        conv.kernel_size[0] >= FFT_MIN_KERNEL
        and conv.stride == (1, 1, 1)
        and conv.dilation == (1, 1, 1)
        and conv.padding == (0, 0, 0)
        and conv.groups == 1
        and conv.padding_mode == "zeros"
    )


def fft_block_samples(n_samples: int, kernel_samples: int) -> int:
    """FFT block length for an input of ``n_samples`` and a kernel of ``kernel_samples``.

    One block of a fast size (``scipy.fft.next_fast_len``) when the whole input fits in
    about :data:`FFT_MAX_BLOCK` samples, otherwise blocks of ``FFT_MAX_BLOCK`` (at least
    twice the kernel, so that each block yields more outputs than it overlaps).
    """
    if n_samples < kernel_samples:
        raise ValueError(
            f"n_samples={n_samples} is shorter than the kernel ({kernel_samples} samples)"
        )
    whole = scipy.fft.next_fast_len(n_samples, real=True)
    if whole <= FFT_MAX_BLOCK * 5 // 4:
        return whole
    return scipy.fft.next_fast_len(max(FFT_MAX_BLOCK, 2 * kernel_samples), real=True)


def kernel_spectrum(weight: torch.Tensor, n_fft: int) -> torch.Tensor:
    """Conjugate spectra of the temporal kernels, laid out for the per-bin products.

    Parameters
    ----------
    weight : torch.Tensor, shape (C_out, C_in, k, kh, kw)
        A ``Conv3d`` weight.
    n_fft : int
        FFT length, at least ``k``.

    Returns
    -------
    torch.Tensor, complex, shape (n_fft // 2 + 1, C_out, C_in * kh * kw)
        Contraction index ``(c_in * kh + dy) * kw + dx``. Conjugated because ``Conv3d``
        is a cross-correlation.
    """
    c_out, c_in, k, kh, kw = weight.shape
    if n_fft < k:
        raise ValueError(f"n_fft={n_fft} is shorter than the kernel ({k} samples)")
    folded = weight.permute(0, 1, 3, 4, 2).reshape(c_out, c_in * kh * kw, k)  # (Co, C*kh*kw, k)
    spectrum = torch.fft.rfft(folded, n=n_fft, dim=-1)  # (Co, C*kh*kw, n_fft//2+1)
    return spectrum.conj().permute(2, 0, 1).contiguous()  # (bins, Co, C*kh*kw)


class _SpectrumCache:
    """Kernel spectra per weight tensor, valid while the weight's version is unchanged.

    Used only without autograd: a cached spectrum is a constant and must not stand in
    for the differentiable transform of a trainable weight.
    """

    def __init__(self) -> None:
        # id(weight) -> (weakref to weight, stamp, {n_fft: spectrum}). Keyed by id
        # because tensors compare elementwise, so they cannot be dictionary keys.
        self._entries: dict[int, tuple[weakref.ref, tuple, dict[int, torch.Tensor]]] = {}

    def get(self, weight: torch.Tensor, n_fft: int) -> torch.Tensor:
        # _version counts in-place updates (optimizer steps, load_state_dict's copy_).
        stamp = (weight._version, weight.device, weight.dtype)
        entry = self._entries.get(id(weight))
        if entry is None or entry[0]() is not weight or entry[1] != stamp:
            self._prune()
            entry = (weakref.ref(weight), stamp, {})
            self._entries[id(weight)] = entry
        spectra = entry[2]
        if n_fft not in spectra:
            spectra[n_fft] = kernel_spectrum(weight.detach(), n_fft)
        return spectra[n_fft]

    def _prune(self) -> None:
        """Forget the spectra of weights that no longer exist."""
        for key in [key for key, entry in self._entries.items() if entry[0]() is None]:
            del self._entries[key]


_SPECTRA = _SpectrumCache()


def conv3d_fft(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    *,
    n_fft: int | None = None,
    spectrum: torch.Tensor | None = None,
) -> torch.Tensor:
    """Valid, stride-1, undilated ``F.conv3d(x, weight, bias)`` by overlap-save FFT.

    Parameters
    ----------
    x : torch.Tensor, shape (batch, C_in, T, H, W)
    weight : torch.Tensor, shape (C_out, C_in, k, kh, kw)
    bias : torch.Tensor, shape (C_out,), optional
    n_fft : int, optional
        Block length; :func:`fft_block_samples` by default.
    spectrum : torch.Tensor, optional
        ``kernel_spectrum(weight, n_fft)``, precomputed (inference); computed from
        ``weight`` (differentiably) when None.

    Returns
    -------
    torch.Tensor, shape (batch, C_out, T - k + 1, H - kh + 1, W - kw + 1)
    """
    if x.ndim != 5 or weight.ndim != 5 or x.shape[1] != weight.shape[1]:
        raise ValueError(
            f"conv3d_fft: x has shape {tuple(x.shape)} and weight {tuple(weight.shape)}; "
            "expected (batch, C_in, T, H, W) and (C_out, C_in, k, kh, kw)"
        )
    batch, c_in, n_samples, height, width = x.shape
    c_out, _, k, kh, kw = weight.shape
    h_out, w_out, t_out = height - kh + 1, width - kw + 1, n_samples - k + 1
    if t_out < 1 or h_out < 1 or w_out < 1:
        raise ValueError(
            f"conv3d_fft: input {tuple(x.shape)} is smaller than the kernel {tuple(weight.shape[2:])}"
        )
    if n_fft is None:
        n_fft = fft_block_samples(n_samples, k)
    hop = n_fft - k + 1  # valid outputs per block
    n_blocks = -(-t_out // hop)
    padded = (n_blocks - 1) * hop + n_fft
    if padded > n_samples:
        x = F.pad(x, (0, 0, 0, 0, 0, padded - n_samples))
    blocks = x.unfold(2, n_fft, hop)  # (batch, C_in, n_blocks, H, W, n_fft), a view
    spec_x = torch.fft.rfft(blocks, dim=-1)  # (batch, C_in, n_blocks, H, W, bins)
    bins = spec_x.shape[-1]
    taps = torch.stack(
        [spec_x[:, :, :, dy : dy + h_out, dx : dx + w_out] for dy in range(kh) for dx in range(kw)],
        dim=2,
    )  # (batch, C_in, kh*kw, n_blocks, h_out, w_out, bins)
    columns = batch * n_blocks * h_out * w_out
    taps = taps.permute(6, 1, 2, 0, 3, 4, 5).reshape(bins, c_in * kh * kw, columns)
    # (bins, C_in*kh*kw, batch*n_blocks*h_out*w_out): one matrix per frequency bin
    if spectrum is None:
        spectrum = kernel_spectrum(weight, n_fft)
    spec_y = torch.matmul(spectrum, taps)  # (bins, C_out, columns)
    # Circular cross-correlation: output t of a block is exact for t < hop (no wrap).
    y = torch.fft.irfft(spec_y, n=n_fft, dim=0)[:hop]  # (hop, C_out, columns)
    y = y.reshape(hop, c_out, batch, n_blocks, h_out, w_out)  # split the columns
    y = y.permute(2, 1, 3, 0, 4, 5).reshape(batch, c_out, n_blocks * hop, h_out, w_out)
    # (batch, C_out, n_blocks * hop, h_out, w_out): blocks back to back in time
    y = y[:, :, :t_out]
    if bias is not None:
        y = y + bias.view(1, c_out, 1, 1, 1)
    return y.contiguous()


#: im2col GEMM for short undilated kernels with at least this many input channels.
IM2COL_MIN_CHANNELS = 16

#: Largest im2col chunk, in elements: time is processed in chunks of about this size
#: so that the copied matrix stays in cache whatever the segment length.
IM2COL_CHUNK_ELEMENTS = 1 << 21


def uses_im2col(conv: nn.Conv3d) -> bool:
    """True when :func:`conv3d` computes ``conv`` as an im2col GEMM (inference only)."""
    return (
        not uses_fft(conv)
        and conv.in_channels >= IM2COL_MIN_CHANNELS
        and conv.dilation == (1, 1, 1)
        and conv.stride == (1, 1, 1)
        and conv.padding == (0, 0, 0)
        and conv.groups == 1
    )


def conv3d_im2col(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """Valid, stride-1, undilated ``F.conv3d(x, weight, bias)`` as chunked im2col + GEMM.

    ``x`` is copied once to channels-last, time-major ``(batch, H, W, T, C_in)``, so that
    every im2col row is a run of contiguous channel vectors; time is cut into chunks of
    about :data:`IM2COL_CHUNK_ELEMENTS` elements. Inference only: ``as_strided`` views
    have a slow backward.

    Parameters
    ----------
    x : torch.Tensor, shape (batch, C_in, T, H, W)
    weight : torch.Tensor, shape (C_out, C_in, k, kh, kw)
    bias : torch.Tensor, shape (C_out,), optional

    Returns
    -------
    torch.Tensor, shape (batch, C_out, T - k + 1, H - kh + 1, W - kw + 1)
    """
    batch, c_in, n_samples, height, width = x.shape
    c_out, _, k, kh, kw = weight.shape
    t_out, h_out, w_out = n_samples - k + 1, height - kh + 1, width - kw + 1
    if x.shape[1] != weight.shape[1] or t_out < 1 or h_out < 1 or w_out < 1:
        raise ValueError(
            f"conv3d_im2col: x has shape {tuple(x.shape)} and weight {tuple(weight.shape)}; "
            "expected (batch, C_in, T >= k, H >= kh, W >= kw) and (C_out, C_in, k, kh, kw)"
        )
    xt = x.permute(0, 3, 4, 2, 1).contiguous()  # (batch, H, W, T, C_in)
    s_b, s_h, s_w, s_t, _ = xt.stride()
    n_cols = k * kh * kw * c_in
    matrix = weight.permute(0, 2, 3, 4, 1).reshape(c_out, n_cols).t()  # (k*kh*kw*C_in, C_out)
    if bias is None:
        bias = weight.new_zeros(c_out)
    out = x.new_empty(batch, t_out, h_out, w_out, c_out)
    chunk = max(1, IM2COL_CHUNK_ELEMENTS // (batch * h_out * w_out * n_cols))
    for t0 in range(0, t_out, chunk):
        t1 = min(t_out, t0 + chunk)
        rows = xt.as_strided(
            (batch, t1 - t0, h_out, w_out, k, kh, kw, c_in),
            (s_b, s_t, s_h, s_w, s_t, s_h, s_w, 1),
            xt.storage_offset() + t0 * s_t,
        )  # (batch, t, h_out, w_out, k, kh, kw, C_in): a view of xt
        product = torch.addmm(bias, rows.reshape(-1, n_cols), matrix)  # (batch*t*h*w, C_out)
        out[:, t0:t1] = product.view(batch, t1 - t0, h_out, w_out, c_out)
    return out.permute(0, 4, 1, 2, 3).contiguous()  # (batch, C_out, t_out, h_out, w_out)


#: Dilated short kernels over many channels with at most this temporal dilation run on
#: channels_last_3d input (oneDNN): faster than channels-first for CapsNet3D's
#: dilation-4 and -16 layers, but slower at dilation 64 (bench/bench_conv.py).
CHANNELS_LAST_MAX_DILATION = 16


def uses_channels_last(conv: nn.Conv3d) -> bool:
    """True when :func:`conv3d` runs ``conv`` on channels_last_3d input (inference only)."""
    return (
        not uses_fft(conv)
        and not uses_im2col(conv)
        and conv.in_channels >= IM2COL_MIN_CHANNELS
        and 1 < conv.dilation[0] <= CHANNELS_LAST_MAX_DILATION
    )


def uses_taps(conv: nn.Conv3d) -> bool:
    """True when :func:`conv3d` runs ``conv`` as one GEMM per tap (inference only).

    Dilations above :data:`CHANNELS_LAST_MAX_DILATION` (CapsNet3D's 64): there
    :func:`conv3d_taps` beats ``F.conv3d`` at window and segment length
    (bench/bench_conv.py); at dilation 4 its copies make it lose.
    """
    return (
        not uses_fft(conv)
        and not uses_im2col(conv)
        and conv.in_channels >= IM2COL_MIN_CHANNELS
        and conv.dilation[0] > CHANNELS_LAST_MAX_DILATION
        and conv.stride == (1, 1, 1)
        and conv.padding == (0, 0, 0)
        and conv.groups == 1
        and conv.dilation[1:] == (1, 1)
    )


def conv3d_taps(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, dilation: int = 1
) -> torch.Tensor:
    """Valid, stride-1 ``F.conv3d`` with temporal ``dilation`` as one GEMM per temporal tap.

    ``x`` is laid out time-major and channels-last with the ``kh x kw`` spatial taps
    folded into the channels, ``(T, batch, h_out, w_out, kh*kw*C_in)`` (one copy); the
    rows tap ``j`` reads for every output are then one contiguous block, starting at
    ``j * dilation``, and the layer is ``k`` accumulating GEMMs with no im2col copy.

    Parameters
    ----------
    x : torch.Tensor, shape (batch, C_in, T, H, W)
    weight : torch.Tensor, shape (C_out, C_in, k, kh, kw)
    bias : torch.Tensor, shape (C_out,), optional
    dilation : int
        Temporal dilation.

    Returns
    -------
    torch.Tensor, shape (batch, C_out, T - dilation * (k - 1), H - kh + 1, W - kw + 1)
    """
    batch, c_in, n_samples, height, width = x.shape
    c_out, _, k, kh, kw = weight.shape
    h_out, w_out = height - kh + 1, width - kw + 1
    t_out = n_samples - dilation * (k - 1)
    if t_out < 1 or h_out < 1 or w_out < 1 or x.shape[1] != weight.shape[1]:
        raise ValueError(
            f"conv3d_taps: x has shape {tuple(x.shape)} and weight {tuple(weight.shape)} with "
            f"dilation {dilation}; expected (batch, C_in, T, H, W) covering the kernel"
        )
    xt = x.permute(2, 0, 3, 4, 1)  # (T, batch, H, W, C_in), a view
    folded = torch.cat(
        [xt[:, :, dy : dy + h_out, dx : dx + w_out] for dy in range(kh) for dx in range(kw)],
        dim=-1,
    )  # (T, batch, h_out, w_out, kh*kw*C_in) in (dy, dx, c) order
    per_tap = weight.permute(2, 3, 4, 1, 0).reshape(k, kh * kw * c_in, c_out)  # same order
    rows = t_out * batch * h_out * w_out
    if bias is None:
        bias = weight.new_zeros(c_out)
    y = torch.addmm(bias, folded[:t_out].reshape(rows, -1), per_tap[0])  # (rows, C_out)
    for j in range(1, k):
        y.addmm_(folded[j * dilation : j * dilation + t_out].reshape(rows, -1), per_tap[j])
    y = y.view(t_out, batch, h_out, w_out, c_out)  # split the rows
    return y.permute(1, 4, 0, 2, 3).contiguous()  # (batch, C_out, t_out, h_out, w_out)


def conv3d(conv: nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)`` by the fastest exact formulation for this layer.

    FFT (:func:`conv3d_fft`) for long temporal kernels (:func:`uses_fft`), with the
    kernel spectra cached when autograd is off; without autograd, an im2col GEMM
    (:func:`conv3d_im2col`) for short undilated kernels over many channels
    (:func:`uses_im2col`), channels_last_3d input for moderately dilated ones
    (:func:`uses_channels_last`) and one GEMM per tap for strongly dilated ones
    (:func:`uses_taps`); ``conv`` itself otherwise (channels-first), and on devices
    other than the CPU (cuDNN chooses there).
    """
    if x.device.type != "cpu" or not fast_paths_enabled():
        return conv(x)
    weight = conv.weight
    grad = torch.is_grad_enabled() and (weight.requires_grad or x.requires_grad)
    if not uses_fft(conv):
        if uses_im2col(conv) and not grad:
            return conv3d_im2col(x, weight, conv.bias)
        if uses_channels_last(conv) and not grad:
            return conv(x.contiguous(memory_format=torch.channels_last_3d))
        if uses_taps(conv) and not grad:
            return conv3d_taps(x, weight, conv.bias, conv.dilation[0])
        # oneDNN follows the input's layout: a channels-last input (from the layer
        # above) would send this layer down the channels-last path too.
        return conv(x.contiguous())
    n_fft = fft_block_samples(x.shape[2], conv.kernel_size[0])
    spectrum = None
    if not grad:
        spectrum = _SPECTRA.get(weight, n_fft)
    return conv3d_fft(x, weight, conv.bias, n_fft=n_fft, spectrum=spectrum)
