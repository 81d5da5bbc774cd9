"""The streaming decoder: raw chunks in, the newest window's scores out, computing only new positions.

:class:`StreamingDecoder` is fed raw chunks of ``step_samples`` samples and returns the
scores of the newest ``window_samples`` window after each chunk, the paper's 200 ms
window every 10 ms. Two things make a step cheap:

- the preprocessing is causal and stateful (:mod:`.preprocessor`), so each chunk is
  filtered once;
- every trunk layer (compiled by :mod:`.compiler`) keeps a ring buffer of the inputs
  its next outputs read (the whole window for the FFT layers, only the dilated taps'
  reach for the GEMM ones), and the head's input is a ring of the trunk's outputs
  over the window. The window advances by ``step_samples``, i.e. by ``step / stride``
  positions at each layer, so a step computes only those new positions and runs the
  head on the newest window.

Convolutions are computed directly on the ring buffers, laid out time-major and
channels-last ``(time, h, w, channels)`` so that the taps of new outputs are
contiguous: one im2col GEMM for short kernels and an overlap-save FFT for long ones
(CNN3D's 100-sample kernels), the formulations of :mod:`robustemg.models.fastconv`.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import TYPE_CHECKING, cast

import numpy as np
import torch
from torch import nn

from ..augmentation.masks import resolve_offsets
from ..core.validation import check_option
from ..faults.mitigation import mitigate
from ..models.base import WindowModel
from ..models.decoder import Decoder
from .compiler import ELEMENTWISE_MODULES, Stage, compile_trunk
from .head import check_head_dtype, head_weight_bytes, reduce_head
from .preprocessor import DEFAULT_MAX_ABS_Z, CausalPreprocessor, check_chunk
from .quality_stream import MaskSource, QualityEvent, StreamingQuality
from .ring import Ring

if TYPE_CHECKING:
    from ..faults.quality import QualityMonitor

__all__ = ["ELEMENTWISE_MODULES", "MITIGATIONS", "StreamingDecoder"]

#: What the decoder does with the electrodes its quality monitor flags.
MITIGATIONS = ("zero", "interpolate", "none")

#: Kernels of at most this many taps are one GEMM per tap on the unfolded input rows
#: (no copy); longer ones are one GEMM over an im2col copy of the taps.
_PER_TAP_MAX = 4


class StreamingDecoder:
    """Decode a stream of raw HD-sEMG chunks with a trained model, one window per chunk.

    Each :meth:`push` takes ``step_samples`` new raw samples of all electrodes, runs them
    through the causal preprocessing, and, once ``window_samples`` samples have arrived,
    returns the model's scores for the newest window (the last ``window_samples``
    preprocessed samples); before that it returns None.

    Preprocessing. The offline pipeline (:func:`robustemg.preprocessing.prepare.load_prepared_subject`)
    filters each segment with a *zero-phase* Butterworth band-pass (``sosfiltfilt``),
    which needs the future of the signal. A stream cannot do that, so the decoder uses
    the *causal* filter with the same design (``bandpass_sos``: order ``order`` at each
    edge, ``low_hz``-``high_hz``) through ``scipy.signal.sosfilt`` with a filter state
    per channel, carried from chunk to chunk; the state starts at the steady state for
    the first sample, so a DC offset does not ring. Its magnitude response is the
    square root of the offline one's (4th instead of 8th order roll-off) and its phase
    is not zero: a model trained offline sees slightly different filtering when
    streamed. Then the z-score with the given training statistics ``mean``/``std``
    (those of the prepared subject), the absolute value, and the 6x6 patch at
    ``offset``. Only the patch's channels are filtered
    (:class:`~robustemg.realtime.preprocessor.CausalPreprocessor`).

    Bad samples. An electrode with a NaN, infinite or out-of-range sample in a chunk
    (a preprocessed value beyond ``max_abs_z`` training standard deviations) is
    treated as dropped for that chunk: its samples never reach the filter state and
    its preprocessed output is zero, as the dropout augmentation trained the model
    for; :attr:`dropped` and :attr:`dropped_chunks` report it. The scores are always
    finite.

    Trunk. The decoder copies the model (eval mode, CPU, float32) and walks its trunk
    ``model.features``: each block must be a ``Conv3d`` (valid padding) followed by
    element-wise modules (:data:`ELEMENTWISE_MODULES`; batch norm in eval mode is a
    per-channel affine map, folded into a neighbouring convolution; see
    :func:`~robustemg.realtime.compiler.compile_trunk`). Every layer reads a ring
    buffer of its inputs laid out ``(time, h, w, channels)``, spatially unfolded for
    the GEMM layers and then holding only what the next outputs read (a fraction of
    the whole window's unfolded input, small enough for cache); a step computes only the new
    positions of each layer (``step_samples / stride`` of them, or fewer when a window
    needs fewer, as for CNN3D's last two layers), reading the dilated taps they need
    (a CapsNet layer with dilation ``d`` keeps ``2 d`` positions of history beyond
    them) from the layer below. Temporal kernels of at least ``FFT_MIN_KERNEL`` taps
    go through an overlap-save FFT (``use_fft``), shorter ones through one im2col
    GEMM. The stride-2 primary capsules need ``step_samples`` even (a multiple of the
    trunk stride), as ``forward_windows`` does. The layers' positions of the first
    window are computed as their inputs arrive, spreading its cost over the first
    chunks. Then the model's own ``head`` runs on the newest window (for CapsNet3D
    the capsule routing, whose no-grad path reads all the capsule weights once per
    step: the step's memory floor at paper size).

    A decoder without a convolutional trunk (``model.features``; the LDA) is scored on
    the newest window as a whole: ``forward_windows`` of the last ``window_samples``
    preprocessed samples (the LDA's features over that window), and its input is the
    signed z-score when ``model.rectified_input`` is False.

    Parameters
    ----------
    model : Decoder
        Trained CNN3D, CapsNet3D (any :class:`~robustemg.models.WindowModel` whose trunk
        has the structure above) or fitted LDA. Its weights are copied: later changes
        are not seen.
    fs : float
        Sampling rate of the stream in Hz.
    mean, std : array_like, shape (n_grids, rows, cols)
        Z-score statistics of the prepared training data (``PreparedSubject.mean``,
        ``.std``); their shape is the stream's grids (the database: 8 x 8).
    offset : "center" or (row, col)
        Which patch (the model's ``patch``, the paper's 6x6) of the grids to decode
        (every grid the same).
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
    max_abs_z : float
        A preprocessed value beyond this many training standard deviations marks its
        electrode's chunk as out of range (dropped). The default only catches readings
        no electrode produces; ``inf`` checks for NaN and infinity alone.
    head_dtype : {None, "float32", "bfloat16", "float16", "int8"}
        Storage type of the head's weights (the layers outside the trunk: CapsNet3D's
        ``FCCaps``, CNN3D's dense layers), opt in. None or ``"float32"`` (default) runs
        the model's own head. ``"bfloat16"``/``"float16"`` keep them at half the
        bytes, ``"int8"`` at about a quarter (symmetric, float32 scales per row);
        the arithmetic, the capsule routing included, stays float32 (see
        :mod:`robustemg.realtime.head`), so the scores differ from the float32
        head's by the weights' rounding only. At paper size CapsNet3D's step reads
        32 MB of capsule weights in float32: the narrower copy is the step's
        memory saving. Not for a model without a convolutional trunk (the LDA).
    quality : QualityMonitor, optional
        A :class:`~robustemg.faults.quality.QualityMonitor` fitted on the subject's
        training recordings (raw, the stream's array ``(n_grids, rows, cols)`` and
        ``fs``). It runs causally on every raw chunk, on every electrode of the array
        (:class:`~robustemg.realtime.quality_stream.StreamingQuality`: its flags are
        ``monitor.score``'s on the same recording), and the electrodes it flags bad
        are mitigated in the preprocessed frames the trunk sees, from the sample
        where the window that flagged them ends. :attr:`quality` holds the monitor's
        state after each step.
    mitigation : {"zero", "interpolate", "none", None}
        With ``quality``: ``"zero"`` (default) zeroes the flagged patch electrodes
        (the paper's dropout, which the dropout augmentation trained for);
        ``"interpolate"`` replaces each by the mean of its live 4-neighbours in the
        patch (signed z-score, then rectified; 0 where none is live; an electrode
        dropped for bad samples counts as flagged); ``"none"`` or None only
        monitors. Without ``quality`` it has no effect.
    on_quality_change : callable, optional
        With ``quality``: called with each
        :class:`~robustemg.realtime.quality_stream.QualityEvent` (an electrode
        flagged or cleared: grid, row, col, criterion, time), besides the INFO line
        on the ``robustemg.realtime.quality`` logger.

    Attributes
    ----------
    n_received : int
        Raw samples pushed so far.
    head_dtype : str
        The head's storage type, ``"float32"`` for the model's own head.
    head_weight_bytes : int
        Bytes of the head's weights (parameters and buffers outside the trunk).
    quality : StreamingQuality or None
        The monitor on the stream (None without ``quality``): after each
        :meth:`push`, ``quality.bad`` (bool ``(n_grids, rows, cols)``, the mask),
        ``quality.criteria()`` (what fired, by name), ``quality.events`` (the
        changes of the step).
    mitigation : str
        ``"zero"``, ``"interpolate"`` or ``"none"``.

    Transition. A mask enters the trunk like any other frame: the frames from the
    flagging sample on have the electrode zeroed (or interpolated), the earlier ones
    in the window still hold it live, and so do the cached positions of every layer
    computed from them. The scores equal the model's ``forward`` on the window with
    the electrode zeroed only once the newest window starts at or after the flagging
    sample (``window_samples`` later, 200 ms in the paper); until then they are
    those of a window whose older part still carries the fault.
    """

    def __init__(
        self,
        model: Decoder,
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
        max_abs_z: float = DEFAULT_MAX_ABS_Z,
        head_dtype: str | None = None,
        quality: QualityMonitor | None = None,
        mitigation: str | None = "zero",
        on_quality_change: Callable[[QualityEvent], None] | None = None,
    ):
        self.head_dtype = check_head_dtype(head_dtype)
        self.mitigation = "none" if mitigation is None else check_option("mitigation", mitigation, MITIGATIONS)
        if not isinstance(model, Decoder):
            raise ValueError(
                "model must be a robustemg decoder (a WindowModel such as CNN3D or CapsNet3D, or an "
                f"LDADecoder), got {type(model).__name__}"
            )
        model.check_window_geometry(window_samples, step_samples)
        self.n_grids = model.n_grids
        self.n_outputs = model.n_outputs
        self.fs = float(fs)
        self.window_samples = window_samples
        self.step_samples = step_samples
        self.patch = model.patch
        grid = np.shape(mean)[-2:]
        if len(grid) != 2:
            raise ValueError(f"mean has shape {np.shape(mean)}; expected (n_grids={self.n_grids}, rows, cols)")
        if isinstance(offset, str) and offset not in ("center", "centre"):
            # (as [offset], resolve_offsets would have unpacked the string's characters)
            raise ValueError(f"offset={offset!r}: expected 'center' or a (row, col) tuple")
        self.offset = resolve_offsets(
            "center" if isinstance(offset, str) else [offset], grid, self.patch
        )[0]
        self._pre = CausalPreprocessor(
            n_grids=self.n_grids,
            fs=fs,
            mean=mean,
            std=std,
            offset=self.offset,
            low_hz=low_hz,
            high_hz=high_hz,
            order=order,
            max_abs_z=max_abs_z,
            patch=self.patch,
            rectified=model.rectified_input,
        )
        self.quality: MaskSource | None = None if quality is None else self._monitor(
            quality, grid, on_quality_change)
        # A trunk the compiler can cache positions of; without one, the whole window.
        self._cached_trunk = isinstance(getattr(model, "features", None), nn.Sequential)
        self._model = copy.deepcopy(model).cpu().eval()
        if self._cached_trunk:
            self._model = self._model.float()
        for p in self._model.parameters():
            p.requires_grad_(False)
        bad = [
            name
            for name, value in [*self._model.named_parameters(), *self._model.named_buffers()]
            if value.is_floating_point() and not torch.isfinite(value).all()
        ]
        if bad:
            raise ValueError(
                f"model has non-finite values in {', '.join(bad[:4])}; expected finite weights"
            )
        # The first decoded window ends with the first chunk that completes it.
        self._first_end = -(-window_samples // step_samples) * step_samples
        self.n_received = 0
        if self.head_dtype != "float32":
            if not self._cached_trunk:
                raise ValueError(
                    f"head_dtype={self.head_dtype!r}: {type(model).__name__} has no convolutional "
                    "trunk and head to reduce; expected head_dtype=None or 'float32'"
                )
            reduce_head(self._model, self.head_dtype)
        self.head_weight_bytes = head_weight_bytes(self._model)
        if not self._cached_trunk:
            self._stages: list[Stage] = []
            self._input = Ring(window_samples, (*self.patch, self.n_grids), torch.float32)
            return
        network = cast(WindowModel, self._model)  # a trunk `features` and a `head`: a WindowModel
        self._stages = compile_trunk(
            network,
            window_samples=window_samples,
            step_samples=step_samples,
            n_grids=self.n_grids,
            use_fft=use_fft,
        )
        first = self._stages[0]
        assert first.source is not None  # compile_trunk gives every stage its input ring
        if first.source.data.shape[1:] == (*self.patch, self.n_grids):
            self._input = first.source  # the first layer reads plain frames: share the ring
        else:
            self._input = Ring(window_samples, (*self.patch, self.n_grids), torch.float32)
        last = self._stages[-1]
        self._features = Ring(last.t_out, (last.h_out, last.w_out, last.c_out), torch.float32)
        with torch.inference_mode():
            # Warm the head once (capsule weight layout, allocator) outside the stream.
            network.head(torch.zeros(1, last.c_out, last.t_out, last.h_out, last.w_out))

    # -- preprocessing ---------------------------------------------------------------------

    def preprocess(self, chunk: np.ndarray) -> np.ndarray:
        """Causally filter, z-score, rectify and crop one raw chunk, advancing the filter state.

        :meth:`push` calls this; call it directly only to inspect the preprocessing (it
        moves the filter state on without feeding the trunk). Electrodes with bad
        samples in the chunk are zeroed and reported in :attr:`dropped`.

        Parameters
        ----------
        chunk : array_like, shape (n_grids, n_samples, rows, cols)
            Raw signal of all electrodes, real numbers.

        Returns
        -------
        ndarray of float32, shape (n_grids, n_samples, p, q)
            The patch at ``offset``, preprocessed; always finite.

        Raises
        ------
        TypeError
            For complex, boolean, object or string samples.
        ValueError
            For a chunk of another shape.
        """
        return self._pre(chunk)

    def _monitor(self, quality: QualityMonitor, grid: tuple[int, int],
                 on_change: Callable[[QualityEvent], None] | None) -> StreamingQuality:
        """The stream's :class:`StreamingQuality`, or a clear error for a monitor that does not fit it."""
        stream = StreamingQuality(quality, on_change=on_change)  # refuses an unfitted monitor
        want = (self.n_grids, *grid)
        if stream.shape != want:
            raise ValueError(
                f"quality: the QualityMonitor was fitted on an array of {stream.shape} (n_grids, rows, cols); "
                f"expected one fitted on the stream's {want}"
            )
        if stream.fs != self.fs:
            raise ValueError(
                f"quality: the QualityMonitor was fitted at fs={stream.fs:g} Hz; expected the stream's "
                f"fs={self.fs:g} Hz"
            )
        return stream

    def _mitigated(self, chunk: np.ndarray) -> np.ndarray:
        """The preprocessed patch (G, n, p, q) with the monitor's flagged electrodes mitigated."""
        mask = cast(MaskSource, self.quality).push(chunk)  # (n, G, rows, cols): the mask at each sample
        r, c = self.offset
        p, q = self.patch
        bad = mask[:, :, r : r + p, c : c + q].transpose(1, 0, 2, 3)  # (G, n, p, q)
        if self.mitigation == "interpolate":
            signed = self._pre(chunk, signed=True)
            # An electrode dropped for bad samples is zero: no one's neighbour, interpolated too.
            z = mitigate(signed, bad | self._pre.dropped[:, None], "interpolate")
            return np.abs(z) if self._pre.rectified else z
        z = self._pre(chunk)
        if self.mitigation == "zero":
            z[bad] = 0.0  # zeroing commutes with the rectification: the paper's dropout
        return z

    @property
    def dropped(self) -> np.ndarray:
        """The patch electrodes zeroed in the last chunk, bool ``(n_grids, p, q)``.

        An electrode is dropped for a chunk with a NaN, infinite or out-of-range
        sample (see ``max_abs_z``); its samples never reach the filter state.
        """
        return self._pre.dropped

    @property
    def dropped_chunks(self) -> np.ndarray:
        """Chunks each patch electrode was dropped in since the last :meth:`reset`, int64 ``(n_grids, p, q)``."""
        return self._pre.dropped_chunks

    # -- streaming -------------------------------------------------------------------------

    @torch.inference_mode()
    def push(self, chunk: np.ndarray) -> np.ndarray | None:
        """Feed ``step_samples`` raw samples; scores of the newest window once one is full.

        Parameters
        ----------
        chunk : array_like, shape (n_grids, step_samples, rows, cols)

        Returns
        -------
        ndarray of float32, shape (n_outputs,), or None
            The model's scores (logits for CNN3D, capsule lengths for CapsNet3D) for the
            last ``window_samples`` preprocessed samples; None while fewer than
            ``window_samples`` samples have arrived.
        """
        grid = self._pre.grid
        chunk = check_chunk(chunk, self.n_grids, grid=grid)
        if chunk.shape[1] != self.step_samples:
            raise ValueError(
                f"chunk has shape {chunk.shape}; expected (n_grids={self.n_grids}, "
                f"step_samples={self.step_samples}, {grid[0]}, {grid[1]})"
            )
        z = self.preprocess(chunk) if self.quality is None else self._mitigated(chunk)  # (G, step, p, q)
        frames = torch.from_numpy(z.transpose(1, 2, 3, 0))  # (step, p, q, G): time-major
        # Input position 0 is the first window's first sample; earlier samples only
        # moved the filter state on, as do samples older than the newest window when
        # a chunk is longer than a window.
        first_start = self._first_end - self.window_samples
        start = self.n_received - first_start
        self.n_received += self.step_samples
        end = start + self.step_samples
        skip = max(0, -start, end - self.window_samples - start)
        if not self._cached_trunk:
            if skip < self.step_samples:
                self._input.write(start + skip, frames[skip:])
            if self.n_received < self._first_end:
                return None
            scores = self._whole_window()
        else:
            if skip < self.step_samples:
                if self._input is not self._stages[0].source:
                    self._input.write(start + skip, frames[skip:])
                self._feed(0, start + skip, frames[skip:])
            window = max(0, (self.n_received - self._first_end) // self.step_samples)
            self._advance(window, available=self.n_received - first_start)
            if self.n_received < self._first_end:
                return None
            scores = self._head(window)
        if not torch.isfinite(scores).all():
            # Unreachable with finite weights and the bounded inputs the preprocessing
            # guarantees; a control loop must never act on NaN scores.
            raise FloatingPointError(
                f"the model's scores are not finite after {self.n_received} samples"
            )
        return scores.to(torch.float32).numpy()

    def _whole_window(self) -> torch.Tensor:
        """Scores of the newest window from its samples (a decoder without a cached trunk)."""
        window = (self.n_received - self._first_end) // self.step_samples
        frames = self._input.read(window * self.step_samples, self.window_samples)  # (T, p, q, G)
        x = frames.permute(3, 0, 1, 2).unsqueeze(0)  # (1, G, window, p, q)
        return self._model.forward_windows(x, self.window_samples, self.step_samples)[0, -1]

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

    def _compute(self, stage: Stage, q0: int, q1: int) -> None:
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
        assert stage.source is not None  # compile_trunk gives every stage its input ring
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
    def _gemm_outputs(stage: Stage, q0: int, q1: int) -> torch.Tensor:
        # _compute sends the GEMM path's stages here (no spectrum): compile_trunk gave them taps,
        # and every stage its input ring.
        assert stage.source is not None and stage.taps is not None
        out: torch.Tensor | None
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
        assert out is not None  # a conv has at least one tap: the loop ran
        return StreamingDecoder._finish(stage, out)

    @staticmethod
    def _fft_outputs(stage: Stage, q0: int, q1: int) -> torch.Tensor:
        # _compute sends the FFT path's stages here (a spectrum): compile_trunk gave them the
        # partial inverse FFT with it, and every stage its input ring.
        assert stage.source is not None and stage.spectrum is not None and stage.inverse is not None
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
    def _finish(stage: Stage, rows: torch.Tensor) -> torch.Tensor:
        """The block's element-wise tail on (n*h_out*w_out, c_out) rows, as frames (n, h, w, c)."""
        for op in stage.post:
            rows = op(rows)
        return rows.view(-1, stage.h_out, stage.w_out, stage.c_out)  # (n, h_out, w_out, c_out)

    def _head(self, window: int) -> torch.Tensor:
        last = self._stages[-1]
        lo = window * last.advance
        feats = self._features.read(lo, last.t_out)  # (T, h, w, C), oldest first
        x = feats.permute(3, 0, 1, 2).unsqueeze(0)  # (1, C, T, h, w)
        return cast(WindowModel, self._model).head(x)[0]

    # -- inspection ------------------------------------------------------------------------

    def window(self) -> np.ndarray:
        """The preprocessed samples of the newest window, the input of the last scores.

        Returns
        -------
        ndarray of float32, shape (n_grids, window_samples, p, q)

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
        return frames.permute(3, 0, 1, 2).numpy().copy()  # (G, window, p, q)

    def reset(self) -> None:
        """Forget the stream: start decoding a new recording as if the decoder were new.

        Clears the filter state (the next chunk starts it at the steady state of its
        first sample), the samples received (the next window is full after
        ``window_samples`` more samples: :meth:`push` returns None until then), the
        cached trunk activations, the dropped-electrode counts and the quality
        monitor's filters, running statistics and flags. The model, the z-score
        statistics and the fitted monitor are kept. Call it between recordings: without it the
        filter and the cached activations would join the end of one to the start of
        the next.
        """
        self._pre.reset()
        if self.quality is not None:
            self.quality.reset()
        self.n_received = 0
        self._input.clear()  # (may be the first layer's source, cleared again below)
        if self._cached_trunk:
            self._features.clear()
        for stage in self._stages:
            stage.done = 0
            assert stage.source is not None  # compile_trunk gives every stage its input ring
            stage.source.clear()
