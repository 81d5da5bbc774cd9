"""Slow references that tests and benchmarks compare the production paths against.

Nothing in the package imports this module. Each function is the direct, obviously
correct form of a production path:

- :func:`prepare_subject`: preprocessing of segments already loaded whole (the
  two-step path ``prepare_subject(load_subject(path))``), which
  :func:`robustemg.preprocessing.prepare.load_prepared_subject` must equal to the bit;
- :func:`evaluate_dropout_reference`: the dropout protocol one window and one
  ``forward`` at a time, which :func:`robustemg.evaluation.protocol.evaluate_dropout` must equal;
- :func:`conv3d_folded`: a valid ``Conv3d`` as a ``Conv2d`` with the spatial taps
  folded into the channels, one of the formulations ``bench/bench_conv.py`` measures
  against :mod:`robustemg.models.fastconv`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from torch import nn

from robustemg.augmentation.masks import TEST_RATES, MaskBanks, resolve_offsets
from robustemg.data import Segments
from robustemg.data.windows import n_windows
from robustemg.evaluation.protocol import ProtocolResult, _check_inputs, _model_device
from robustemg.preprocessing.prepare import (
    PreparedSubject,
    _filtered,
    _normalise_in_place,
    _split_index,
    _splits,
    filter_sos,
)

__all__ = ["conv3d_folded", "evaluate_dropout_reference", "prepare_subject"]


def prepare_subject(
    segments: Segments,
    *,
    train_repetitions: Iterable[int] = (1, 3, 4),
    test_repetitions: Iterable[int] = (2, 5),
    low_hz: float = 10.0,
    high_hz: float = 500.0,
    order: int = 4,
    rectified: bool = True,
    notch_hz: float | None = None,
    notch_q: float = 30.0,
) -> PreparedSubject:
    """Band-pass, crop the context, z-score with training statistics, rectify.

    Parameters
    ----------
    segments : Segments
        A subject as loaded (with or without context samples).
    train_repetitions, test_repetitions : iterable of int
        The paper's split: train on 1, 3, 4 and test on 2, 5. Must not
        overlap; a repetition absent from ``segments`` (reported by the
        loader) simply contributes no segments. ``test_repetitions`` may be
        empty.
    low_hz, high_hz, order
        The band-pass, see :func:`robustemg.preprocessing.prepare.bandpass_sos`.
    notch_hz, notch_q
        The mains notch, see :func:`robustemg.preprocessing.prepare.notch_sos`.
    rectified : bool
        Rectify after the z-score (the networks' input); False keeps the signed
        signal that time-domain features such as zero crossings need.

    Returns
    -------
    PreparedSubject

    Raises
    ------
    ValueError
        If the band does not fit below ``segments.fs / 2`` (naming fs and the
        band), the splits overlap, or no segment has a training repetition.

    See Also
    --------
    robustemg.preprocessing.prepare.load_prepared_subject : the same result straight from a
        file, without holding the loaded segments (the path runs use).
    """
    filter_sos(segments.fs, low_hz, high_hz, order, notch_hz, notch_q)  # validate before any work
    train_reps, test_reps = _splits(train_repetitions, test_repetitions)
    train_idx, test_idx = _split_index(segments.repetition, train_reps, test_reps, segments.subject)
    band = {"low_hz": low_hz, "high_hz": high_hz, "order": order, "notch_hz": notch_hz,
            "notch_q": notch_q}
    train_emg = _filtered(segments, train_idx, segments.fs, **band)
    test_emg = _filtered(segments, test_idx, segments.fs, **band)
    mean, std = _normalise_in_place(train_emg, test_emg, rectified)

    def split(index: np.ndarray, emg: np.ndarray) -> Segments:
        return dataclasses.replace(
            segments,
            emg=emg,
            gesture=segments.gesture[index],
            repetition=segments.repetition[index],
            context_samples=0,
        )

    return PreparedSubject(
        train=split(train_idx, train_emg),
        test=split(test_idx, test_emg),
        mean=mean,
        std=std,
        low_hz=float(low_hz),
        high_hz=float(high_hz),
        order=int(order),
        notch_hz=None if notch_hz is None else float(notch_hz),
        notch_q=float(notch_q),
    )



@torch.inference_mode()
def evaluate_dropout_reference(
    model: nn.Module,
    test: Segments,
    banks: MaskBanks,
    *,
    window_samples: int,
    step_samples: int,
    rates: Sequence[float] = TEST_RATES,
    offsets: str | Sequence[tuple[int, int]] = "all",
) -> ProtocolResult:
    """The protocol window by window through ``model.forward``: slow, the reference.

    Every mask is evaluated, 0% included (no shortcut), masks are applied in
    numpy on the 8x8 crop, and each window is a separate forward pass. Run it inside
    ``robustemg.models.fast_paths(enabled=False)`` for a reference independent of the
    models' fast formulations (the tests do).

    Parameters
    ----------
    model, test, banks, window_samples, step_samples, rates, offsets
        As :func:`robustemg.evaluation.protocol.evaluate_dropout`.

    Returns
    -------
    ProtocolResult
        The same columns and confusion matrices as ``evaluate_dropout``.
    """
    _check_inputs(model, test, window_samples)
    device = _model_device(model)
    was_training = model.training
    model.eval()
    pr, pc = banks.shape  # the patch (the paper's 6x6)
    offsets = resolve_offsets(offsets, test.emg.shape[-2:], (pr, pc))
    n_out = int(getattr(model, "n_outputs", int(test.gesture.max()) + 1))
    n_win = n_windows(test.n_samples, window_samples, step_samples)
    rows = []
    confusion = {}
    for rate in rates:
        rate = float(rate)
        cm = np.zeros((n_out, n_out), dtype=np.int64)
        for i, mask in enumerate(np.asarray(banks.test[rate], dtype=bool)):
            correct = 0
            scored = 0
            for r, c in offsets:
                x_all = test.emg[..., r : r + pr, c : c + pc] * ~mask[:, None]  # (S, G, T, p, q)
                for s in range(test.n_segments):
                    for w in range(n_win):
                        start = w * step_samples
                        x = x_all[s : s + 1, :, start : start + window_samples]
                        x = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(device)
                        pred = int(model(x).argmax(-1))
                        truth = int(test.gesture[s])
                        correct += pred == truth
                        cm[truth, pred] += 1
                        scored += 1
            rows.append(
                {
                    "subject": test.subject,
                    "rate": rate,
                    "mask": i,
                    "accuracy": correct / scored,
                    "n_windows": scored,
                }
            )
        confusion[rate] = cm
    model.train(was_training)
    return ProtocolResult(per_mask=pd.DataFrame(rows), confusion=confusion)


def conv3d_folded(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, dilation: int = 1
) -> torch.Tensor:
    """Valid, stride-1 ``F.conv3d`` with temporal ``dilation`` as a ``Conv2d`` over (time, position).

    The ``kh x kw`` spatial taps are folded into the channels (one copy of the input,
    ``kh * kw * h_out * w_out / (H * W)`` times its size), so that the layer is a
    ``Conv2d`` with kernel ``(k, 1)`` whose second axis runs over the output positions.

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
    taps = [x[..., dy : dy + h_out, dx : dx + w_out] for dy in range(kh) for dx in range(kw)]
    folded = torch.stack(taps, dim=2)  # (batch, C_in, kh*kw, T, h_out, w_out)
    folded = folded.reshape(batch, c_in * kh * kw, n_samples, h_out * w_out)  # (B, C*kh*kw, T, P)
    kernel = weight.permute(0, 1, 3, 4, 2).reshape(c_out, c_in * kh * kw, k, 1)  # same order
    y = F.conv2d(folded, kernel, bias, dilation=(dilation, 1))  # (B, C_out, T', P)
    return y.reshape(batch, c_out, -1, h_out, w_out)  # (B, C_out, T', h_out, w_out)
