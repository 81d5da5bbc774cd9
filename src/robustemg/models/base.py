"""What both models share: argument checks, time geometry, seeded init, and ``forward_windows``.

A model is split into a *trunk* (``self.features``, an ``nn.Sequential`` of blocks that
convolve over time with valid padding) and a *head* (everything after it). Because the
trunk is convolutional in time, running it once over a whole segment computes every
window's trunk output at once; ``forward_windows`` then hands each window its slice to
the head in a single batched call. A streaming decoder can walk ``self.features`` block
by block, cache activations, and call ``head`` per step.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from ..augmentation.masks import PATCH_SIZE, patch_shape
from ..data.windows import n_windows
from . import fastconv
from .decoder import Decoder

__all__ = [
    "PATCH_SIZE",
    "WindowModel",
    "spatial_kernels",
    "round_half_up",
    "scale_count",
    "scale_time",
    "time_scale_for",
    "conv_time_geometry",
    "Dropout",
    "run_sequential",
]

#: Windows per head call in ``forward_windows`` without autograd (evaluation).
HEAD_CHUNK_WINDOWS = 64


def spatial_kernels(patch: tuple[int, int], n_layers: int, kernel: int = 2) -> list[tuple[int, int]]:
    """The spatial kernel of each of ``n_layers`` valid convolutions over a ``patch``.

    The rule: along each axis, a layer's kernel is ``kernel`` (2) while the
    axis entering it is longer than 1 electrode (and at least ``kernel``
    long), else 1, so that no axis shrinks below one electrode. The paper's
    6x6 patch gets 2x2 in every layer (CNN3D's five shrink it to 1x1,
    CapsNet3D's four to 2x2); a 14x4 patch gets 2x2 in CNN3D's first three
    layers and 2x1 after (14x4 -> 9x1).

    Parameters
    ----------
    patch : (int, int)
        ``(rows, cols)`` of the input patch.
    n_layers : int
        Valid convolutions in a row.
    kernel : int
        The paper's spatial kernel along each axis.

    Returns
    -------
    list of (int, int), length n_layers
    """
    sizes = list(patch_shape(patch, "patch"))
    out = []
    for _ in range(n_layers):
        k = tuple(kernel if n > 1 and n >= kernel else 1 for n in sizes)
        out.append((k[0], k[1]))
        sizes = [n - kk + 1 for n, kk in zip(sizes, k, strict=True)]
    return out


def round_half_up(x: float) -> int:
    """``floor(x + 0.5)``: the rounding :func:`robustemg.data.windows.seconds_to_samples` uses."""
    return int(math.floor(x + 0.5))


def scale_count(count: int, width: float) -> int:
    """Filter or unit count ``count`` times the width multiplier, rounded, at least 1."""
    return max(1, round_half_up(count * width))


def scale_time(length: int, time_scale: float, minimum: int = 1) -> int:
    """A temporal kernel length or dilation times ``time_scale``, rounded, at least ``minimum``."""
    return max(minimum, round_half_up(length * time_scale))


def time_scale_for(fs: float, reference_fs: float = 2048.0) -> float:
    """The ``time_scale`` that gives a recording at ``fs`` the paper's receptive field in seconds.

    The paper's kernels and dilations are sized for 2048 Hz; at 1024 Hz the same
    duration spans half the samples, so ``time_scale_for(1024) == 0.5``.

    Parameters
    ----------
    fs : float
        Sampling rate of the data the model will see, in Hz.
    reference_fs : float
        Sampling rate the architecture's defaults were designed for, in Hz.
    """
    for name, value in (("fs", fs), ("reference_fs", reference_fs)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(
                f"time_scale_for: {name} must be a positive number of Hz, got {value!r}"
            )
    return float(fs) / float(reference_fs)


def check_int(name: str, value: Any, minimum: int = 1) -> int:
    """Return ``value`` if it is an int >= ``minimum`` (bools refused), else raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return value


def check_positive(name: str, value: Any) -> float:
    """Return ``value`` as a float if it is a finite number > 0, else raise ValueError."""
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not (math.isfinite(value) and value > 0)
    ):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def check_probability(name: str, value: Any) -> float:
    """Return ``value`` as a float if it lies in [0, 1), else raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value < 1.0:
        raise ValueError(f"{name} must be a number in [0, 1), got {value!r}")
    return float(value)


def check_activation(value: Any) -> Callable[[], nn.Module]:
    """An activation class (or no-argument factory) building an ``nn.Module``.

    A string names a class of ``torch.nn`` ("ReLU", "ELU", "SiLU"), so that grid files
    and logged hyper-parameters can spell it.
    """
    if isinstance(value, str):
        found = getattr(nn, value, None)
        if not (isinstance(found, type) and issubclass(found, nn.Module)):
            raise ValueError(f"activation={value!r} is not a module class of torch.nn, e.g. 'ReLU'")
        return found
    if not callable(value) or isinstance(value, nn.Module):
        raise ValueError(
            f"activation must be a module class such as nn.ReLU (not an instance), got {value!r}"
        )
    return value


def conv_time_geometry(convs: list[nn.Conv3d]) -> tuple[int, int]:
    """Receptive field and total stride in time of a chain of valid ``Conv3d`` layers.

    Parameters
    ----------
    convs : list of nn.Conv3d
        In the order the input passes through them.

    Returns
    -------
    min_times : int
        Shortest input length that yields one output time step.
    stride : int
        Product of the temporal strides: output step ``j`` of a window starting at input
        sample ``s`` is output step ``s / stride + j`` of the whole segment when
        ``s % stride == 0``.
    """
    min_times, stride = 1, 1
    # Walk backwards: the input length a layer needs for `min_times` outputs.
    for conv in reversed(convs):
        if conv.padding[0] != 0:
            raise ValueError(f"{conv} pads in time; forward_windows needs valid padding")
        kernel, dilation, layer_stride = conv.kernel_size[0], conv.dilation[0], conv.stride[0]
        min_times = (min_times - 1) * layer_stride + dilation * (kernel - 1) + 1
    for conv in convs:
        stride *= conv.stride[0]
    return min_times, stride


def conv_output_times(convs: list[nn.Conv3d], n_times: int) -> int:
    """Output length in time of the chain ``convs`` for an input of ``n_times`` samples."""
    length = n_times
    for conv in convs:
        kernel, dilation, stride = conv.kernel_size[0], conv.dilation[0], conv.stride[0]
        length = (length - dilation * (kernel - 1) - 1) // stride + 1
    return length


def _init_default(module: nn.Conv3d | nn.Linear, generator: torch.Generator | None) -> None:
    """torch's own default init for Conv/Linear, drawn from ``generator``.

    The same as ``module.reset_parameters()`` (kaiming-uniform with ``a=sqrt(5)``,
    bias uniform in ``+-1/sqrt(fan_in)``) but reproducible from a local generator.
    """
    weight = module.weight
    nn.init.kaiming_uniform_(weight, a=math.sqrt(5), generator=generator)
    if module.bias is not None:
        fan_in = weight.shape[1] * math.prod(weight.shape[2:])
        bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
        nn.init.uniform_(module.bias, -bound, bound, generator=generator)


class Dropout(nn.Dropout):
    """``nn.Dropout`` whose mask comes from ``torch.rand`` and an optional local generator.

    Same semantics as ``nn.Dropout`` (zero with probability ``p``, scale the rest by
    ``1 / (1 - p)``, identity in eval mode), but about twice as fast on CPU, where
    ``bernoulli_`` dominates the CapsNet's training step, and reproducible without
    global RNG state when ``generator`` is set (it must live on the input's device).
    """

    def __init__(self, p: float = 0.5, generator: torch.Generator | None = None):
        super().__init__(p)
        self.generator = generator

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        noise = torch.rand(x.shape, generator=self.generator, dtype=x.dtype, device=x.device)
        keep = (noise >= self.p).to(x.dtype)  # 1 = kept; .to keeps x's dtype (no promotion)
        return x * keep.mul_(1.0 / (1.0 - self.p))


class WindowModel(Decoder):
    """Base class: a temporal-conv trunk ``self.features`` and a per-window ``head``.

    Subclasses check and store the shared hyper-parameters with :meth:`_set_scaling`,
    set their own, record them with :meth:`_record_hparams`, then call :meth:`_construct`, which
    calls their ``_build_trunk`` and ``_build_head`` on the meta device (so that building
    draws no random numbers) and then initialises every parameter once, from a local
    ``torch.Generator`` when ``seed`` is an int.

    Parameters
    ----------
    n_grids : int
        Electrode grids, the input channels.
    n_times : int
        Window length in samples.
    n_outputs : int
        Number of classes.
    patch : int or (int, int)
        The electrode patch ``(rows, cols)`` of each grid the model sees (an
        int: square; the paper's 6).

    A :class:`~robustemg.models.decoder.Decoder` trained by gradient descent
    (``closed_form = False``); subclasses set ``name``, their registry name.
    """

    def __init__(self, *, n_grids: int, n_times: int, n_outputs: int, patch: Any = PATCH_SIZE):
        super().__init__()
        self.n_grids = check_int("n_grids", n_grids)
        self.n_times = check_int("n_times", n_times)
        self.n_outputs = check_int("n_outputs", n_outputs)
        self.patch = patch_shape(patch, "patch")
        self.min_times = 0  # set by _construct
        self.trunk_stride = 1
        self.feature_times = 0
        self.hparams: dict[str, Any] = {}

    # -- construction ------------------------------------------------------------------

    def _set_scaling(self, *, width: Any, time_scale: Any, drop_prob: Any, activation: Any) -> None:
        """Check and store the hyper-parameters every model shares besides its shape."""
        self.width = check_positive("width", width)
        self.time_scale = check_positive("time_scale", time_scale)
        self.drop_prob = check_probability("drop_prob", drop_prob)
        self.activation = check_activation(activation)

    def _record_hparams(self, seed: int | None, **specific: Any) -> None:
        """Set :attr:`hparams`: the shared keyword arguments, ``specific`` ones, then ``seed``.

        The activation is recorded by name, so that the dict is JSON-friendly and
        ``build_model(name, **hparams)`` rebuilds the same model.
        """
        self.hparams = {
            "n_grids": self.n_grids,
            "n_times": self.n_times,
            "n_outputs": self.n_outputs,
            "patch": list(self.patch),
            "width": self.width,
            "time_scale": self.time_scale,
            **specific,
            "seed": seed,
        }

    def _activation_name(self) -> str:
        return getattr(self.activation, "__name__", repr(self.activation))

    def _build_trunk(self) -> nn.Sequential:
        raise NotImplementedError

    def _build_head(self, feature_shape: tuple[int, int, int, int]) -> None:
        """Create the head modules for trunk outputs of shape (channels, times, h, w)."""
        raise NotImplementedError

    def _construct(self, seed: int | None) -> None:
        if seed is not None:
            check_int("seed", seed, minimum=0)
        with torch.device("meta"):
            self.features = self._build_trunk()
            convs = self.trunk_convs()
            self.min_times, self.trunk_stride = conv_time_geometry(convs)
            if self.n_times < self.min_times:
                raise ValueError(
                    f"{type(self).__name__}: n_times={self.n_times} is shorter than the "
                    f"receptive field; expected n_times >= min_times={self.min_times}"
                )
            self.feature_times = conv_output_times(convs, self.n_times)
            with torch.no_grad():
                probe = torch.empty(1, self.n_grids, self.n_times, *self.patch)
                feature_shape = tuple(self.features(probe).shape[1:])  # (C, T, H, W)
            self._build_head(feature_shape)
        self.to_empty(device="cpu")
        self.reset_parameters(seed)

    def reset_parameters(self, seed: int | None = None) -> None:
        """(Re)initialise all parameters and buffers.

        Conv and Linear layers get torch's default init, BatchNorm ones and zeros,
        modules with their own ``reset_parameters(generator)`` (FCCaps) their own.

        Parameters
        ----------
        seed : int or None
            An int draws from a local ``torch.Generator`` seeded with it, so that the
            same seed gives the same weights without touching torch's global RNG;
            None draws from torch's default generator like torch's own init.
        """
        generator = None
        if seed is not None:
            # On the parameters' device, as torch.nn.init requires; the same seed gives the
            # same weights on the same device type (CPU and CUDA generators differ).
            device = next(self.parameters()).device
            generator = torch.Generator(device=device)
            generator.manual_seed(check_int("seed", seed, minimum=0))
        for module in self.modules():
            owns_tensors = any(True for _ in module.parameters(recurse=False)) or any(
                True for _ in module.buffers(recurse=False)
            )
            if not owns_tensors:
                continue
            if isinstance(module, nn.Conv3d | nn.Linear):
                _init_default(module, generator)
            elif isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.reset_parameters()  # deterministic: weight 1, bias 0, fresh running stats
            elif callable(reset := getattr(module, "reset_parameters", None)) and "generator" in (
                _parameter_names(reset)
            ):
                reset(generator=generator)
            else:
                # An unknown layer would be left with the garbage of `to_empty`.
                raise TypeError(
                    f"{type(self).__name__}: do not know how to initialise {type(module).__name__}"
                )

    # -- shapes ----------------------------------------------------------------------------

    def trunk_convs(self) -> list[nn.Conv3d]:
        """The trunk's ``Conv3d`` layers in order; they alone set its time geometry."""
        return [m for m in self.features.modules() if isinstance(m, nn.Conv3d)]

    def trunk_times(self, n_samples: int) -> int:
        """Trunk output length in time for an input of ``n_samples`` samples."""
        return conv_output_times(self.trunk_convs(), n_samples)

    @property
    def n_parameters(self) -> int:
        """Number of scalar parameters (all are trainable)."""
        return sum(p.numel() for p in self.parameters())

    def set_dropout_generator(self, generator: torch.Generator | None) -> None:
        """Draw every dropout mask from ``generator`` (None: torch's default generator)."""
        for module in self.modules():
            if isinstance(module, Dropout):
                module.generator = generator

    def _check_input(self, x: torch.Tensor, name: str, n_times: int | None) -> None:
        """Raise ValueError unless ``x`` is (batch, n_grids, T, rows, cols) floating point.

        ``n_times`` fixes T (windows); None only asks T >= n_times of the model (segments).
        """
        want_t = "n_times" if n_times is not None else "n_samples>=n_times"
        want = (
            f"(batch, n_grids={self.n_grids}, {want_t}={self.n_times}, {self.patch[0]}, {self.patch[1]})"
        )
        if not isinstance(x, torch.Tensor):
            raise ValueError(
                f"{name} must be a torch.Tensor of shape {want}, got {type(x).__name__}"
            )
        shape = tuple(x.shape)
        if x.ndim != 5 or shape[1] != self.n_grids or shape[3:] != self.patch:
            raise ValueError(f"{name} has shape {shape}; expected {want}")
        if shape[2] < self.min_times:
            raise ValueError(
                f"{name} has shape {shape}: {shape[2]} samples is shorter than the receptive "
                f"field of {type(self).__name__}, min_times={self.min_times}; expected {want}"
            )
        if (n_times is not None and shape[2] != n_times) or shape[2] < self.n_times:
            raise ValueError(f"{name} has shape {shape}; expected {want}")
        if not x.is_floating_point():
            raise ValueError(f"{name} must be floating point, got dtype {x.dtype}")

    # -- computation -----------------------------------------------------------------------

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        """Temporal-conv trunk: (batch, n_grids, T, rows, cols) -> (batch, C, T', h, w).

        The same computation as ``self.features(x)``, but each ``Conv3d`` goes through
        :func:`robustemg.models.fastconv.conv3d` (FFT for long temporal kernels), much
        faster on CPU than ``Conv3d.forward`` for CNN3D's 100-sample kernels.
        """
        return run_sequential(self.features, x)

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """Per-window head: (n, C, feature_times, h, w) -> scores (n, n_outputs)."""
        raise NotImplementedError

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Scores of single windows.

        Parameters
        ----------
        x : torch.Tensor, shape (batch, n_grids, n_times, rows, cols)

        Returns
        -------
        torch.Tensor, shape (batch, n_outputs)
            Unnormalised scores (logits for CNN3D, capsule lengths for CapsNet3D).
        """
        self._check_input(x, "x", self.n_times)
        return self.head(self.trunk(x))

    def check_window_geometry(self, window_samples: int, step_samples: int) -> None:
        """Raise ValueError unless windows of ``window_samples`` every ``step_samples`` fit this model.

        The window must be the model's ``n_times`` (the head is sized for it) and the
        step a multiple of ``trunk_stride``, so that every window starts on a trunk
        output position.
        """
        check_int("window_samples", window_samples)
        check_int("step_samples", step_samples)
        if window_samples != self.n_times:
            raise ValueError(
                f"window_samples={window_samples}; expected the model's n_times={self.n_times}"
            )
        if step_samples % self.trunk_stride != 0:
            raise ValueError(
                f"step_samples={step_samples}; {type(self).__name__}'s trunk has stride "
                f"{self.trunk_stride} in time, so step_samples must be a multiple of "
                f"{self.trunk_stride}"
            )

    def forward_windows(
        self, x_seq: torch.Tensor, window_samples: int, step_samples: int
    ) -> torch.Tensor:
        """Scores of every sliding window of whole segments, from one trunk pass.

        Window ``w`` covers samples ``[w * step_samples, w * step_samples + window_samples)``
        (:func:`robustemg.data.windows.window_starts`). The trunk runs once over each segment;
        window ``w`` reads trunk outputs ``[w * step_samples / trunk_stride, ... +
        feature_times)``, exactly what :meth:`forward` computes on that window, and all
        windows go through :meth:`head` in one batched call. In eval mode the result equals
        ``forward`` on each window (up to float rounding). In training mode dropout masks
        and batch-norm statistics are those of the whole segment, shared by the windows.

        Parameters
        ----------
        x_seq : torch.Tensor, shape (batch, n_grids, n_samples, rows, cols)
            ``n_samples >= n_times``.
        window_samples : int
            Must equal ``n_times``: the head is sized for one window length.
        step_samples : int
            Hop between windows; a multiple of ``trunk_stride`` (2 for CapsNet3D).

        Returns
        -------
        torch.Tensor, shape (batch, n_windows, n_outputs)
        """
        self.check_window_geometry(window_samples, step_samples)
        self._check_input(x_seq, "x_seq", None)
        batch, n_samples = x_seq.shape[0], x_seq.shape[2]
        count = n_windows(n_samples, window_samples, step_samples)
        features = self.trunk(x_seq)  # (batch, C, T_f, h, w)
        channels, height, width = features.shape[1], features.shape[3], features.shape[4]
        # A view: slices of length feature_times every step/stride trunk steps.
        slices = features.unfold(2, self.feature_times, step_samples // self.trunk_stride)
        # (batch, C, n_slices, h, w, feature_times); with a stride-2 trunk an odd
        # leftover sample can add one slice past the last whole input window.
        if slices.shape[2] < count:
            raise RuntimeError(
                f"trunk gave {slices.shape[2]} window slices for {count} windows; "
                "time geometry is inconsistent"
            )
        slices = slices[:, :, :count].permute(0, 2, 1, 5, 3, 4)  # (batch, n_win, C, T, h, w)
        slices = slices.reshape(batch * count, channels, self.feature_times, height, width)
        if torch.is_grad_enabled() or slices.shape[0] <= HEAD_CHUNK_WINDOWS:
            scores = self.head(slices)  # (batch * n_win, n_outputs)
        else:
            # Without autograd, chunks bound the head's temporaries (CapsNet3D's routing
            # holds n_windows x 1904 x 65 x 8 floats, gigabytes for a batch of
            # paper-size segments); chunks of this size cost no speed.
            scores = torch.cat(
                [
                    self.head(slices[i : i + HEAD_CHUNK_WINDOWS])
                    for i in range(0, slices.shape[0], HEAD_CHUNK_WINDOWS)
                ]
            )  # (batch * n_win, n_outputs)
        return scores.reshape(batch, count, self.n_outputs)  # (batch, n_win, n_outputs)

    def loss(self, scores: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Training loss of ``scores`` (..., n_outputs) against class indices ``target`` (...)."""
        raise NotImplementedError

    def _check_loss_args(self, scores: torch.Tensor, target: torch.Tensor) -> None:
        if (
            scores.ndim < 2
            or scores.shape[-1] != self.n_outputs
            or target.shape != scores.shape[:-1]
        ):
            raise ValueError(
                f"loss: scores has shape {tuple(scores.shape)} and target {tuple(target.shape)}; "
                f"expected (..., n_outputs={self.n_outputs}) and (...)"
            )


def run_sequential(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``module(x)`` for nested ``nn.Sequential`` blocks, with each ``Conv3d`` by :func:`fastconv.conv3d`.

    Forward hooks of the ``Conv3d`` layers themselves are not called.
    """
    if isinstance(module, nn.Sequential):
        for child in module:
            x = run_sequential(child, x)
        return x
    if isinstance(module, nn.Conv3d):
        return fastconv.conv3d(module, x)
    return module(x)


def _parameter_names(function: Callable[..., Any]) -> set[str]:
    try:
        return set(inspect.signature(function).parameters)
    except (TypeError, ValueError):
        return set()
