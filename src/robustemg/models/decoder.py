"""The decoder protocol: the methods every model of the grid (CNN3D, CapsNet3D, LDA) provides.

The dropout protocol (:func:`robustemg.evaluation.protocol.evaluate_dropout`), the trainer
(:func:`robustemg.experiment.run.train_model`), the fault protocol
(:func:`robustemg.faults.protocol.evaluate_faults`), the streaming decoder
(:class:`robustemg.realtime.StreamingDecoder`) and :func:`robustemg.models.load_model`
call these and nothing else, so none of them asks which model it holds: every model
derives from :class:`Decoder` (a small ``nn.Module`` base class, so that the type
checker sees one type), the LDA from :class:`ClosedFormDecoder`.

A saved model is one ``torch.save`` file of plain types (:func:`model_payload`): the
model's registry name, its hyper-parameters and its ``state_dict``, so that
``build_model(name, **hparams)`` followed by ``load_state_dict`` rebuilds it without
the grid file. It loads with ``torch.load(..., weights_only=True)`` (no pickle of code).
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

__all__ = [
    "Decoder",
    "ClosedFormDecoder",
    "MaskedScorer",
    "WindowScorer",
    "masked_scorer",
    "MODEL_FORMAT",
    "model_payload",
]

#: The ``format`` entry of a saved model file (:func:`model_payload`).
MODEL_FORMAT = "robustemg-model/1"


@runtime_checkable
class MaskedScorer(Protocol):
    """Predictions of one decoder on fixed test segments under electrode masks.

    Built once per protocol call by :meth:`Decoder.masked_scorer` (a network keeps the
    segments on its device, the LDA their clean features), then called once per
    (chunk of masks, shift offset).

    Attributes
    ----------
    masks_per_call : int
        How many masks the protocol should pass per call (memory bound).
    device : torch.device
        Where the returned predictions live.

    Methods
    -------
    __call__(masks, offset) -> torch.Tensor
        ``masks`` bool ndarray (m, n_grids, p, q), True = dropped, ``(p, q)`` the
        decoder's ``patch`` (the paper's 6x6); ``offset`` (row, col) of the patch in
        the grid. Returns int64 predictions (m, n_segments, n_windows).
    """

    masks_per_call: int
    device: torch.device

    def __call__(self, masks: np.ndarray, offset: tuple[int, int]) -> torch.Tensor: ...


class Decoder(nn.Module):
    """Base class of every model: what the protocols, the trainer and the streaming decoder call.

    Every model is a ``torch.nn.Module`` (so ``train``, ``eval``, ``training``,
    ``parameters``, ``state_dict`` and ``load_state_dict`` have torch's meaning) with:

    Attributes
    ----------
    name : str (class attribute)
        The registry name (:data:`robustemg.core.names.MODEL_NAMES`): ``build_model(name, **hparams)``.
    closed_form : bool (class attribute)
        True for a :class:`ClosedFormDecoder` (fitted by ``fit(X, y, ...)``,
        scikit-learn style); False for one trained by gradient descent on ``loss``
        (:class:`robustemg.training.trainer.Trainer`).
    rectified_input : bool (class attribute)
        True when the decoder takes the rectified prepared signal (the networks),
        False for the signed one (the LDA: zero crossings need the sign); the data
        stages, the fault protocol and the streaming decoder prepare its input so.
    n_grids, n_times, n_outputs : int
        Electrode grids, window length in samples, classes.
    patch : (int, int)
        The electrode patch ``(p, q)`` of each grid the decoder takes (``augment.patch``;
        the paper's 6x6).
    hparams : dict
        JSON-friendly keyword arguments that rebuild an untrained copy.

    Methods
    -------
    forward(x) -> scores
        ``x`` (batch, n_grids, n_times, p, q) -> (batch, n_outputs).
    forward_windows(x_seq, window_samples, step_samples) -> scores
        Every sliding window of whole segments: ``x_seq`` (batch, n_grids, n_samples, p, q)
        -> (batch, n_windows, n_outputs).
    loss(scores, target) -> loss
        The training loss of scores (..., n_outputs) against class indices (...), for a
        decoder trained by gradient descent (``closed_form`` False).
    predict(scores) -> classes
        (..., n_outputs) -> (...) int64, the argmax.
    check_window_geometry(window_samples, step_samples)
        Raise ValueError unless windows of that length and hop fit the model.
    masked_scorer(emg, *, window_samples, step_samples, batch_size) -> MaskedScorer
        The dropout protocol's inner loop for prepared test segments ``emg``
        (n_segments, n_grids, n_samples, rows, cols) (the database: 8x8 grids); by
        default :class:`WindowScorer`.
    """

    name: ClassVar[str] = ""
    closed_form: ClassVar[bool] = False
    rectified_input: ClassVar[bool] = True
    n_grids: int
    n_times: int
    n_outputs: int
    patch: tuple[int, int]
    hparams: dict[str, Any]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward_windows(
        self, x_seq: torch.Tensor, window_samples: int, step_samples: int
    ) -> torch.Tensor:
        raise NotImplementedError

    def loss(self, scores: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    @staticmethod
    def predict(scores: torch.Tensor) -> torch.Tensor:
        """Predicted class: argmax over the last axis, (..., n_outputs) -> (...) int64."""
        return scores.argmax(dim=-1)

    def check_window_geometry(self, window_samples: int, step_samples: int) -> None:
        raise NotImplementedError

    def masked_scorer(
        self, emg: np.ndarray, *, window_samples: int, step_samples: int, batch_size: int
    ) -> MaskedScorer:
        """The dropout protocol's inner loop: masked patches through :meth:`forward_windows`."""
        self.check_window_geometry(window_samples, step_samples)
        return WindowScorer(
            self, emg, window_samples=window_samples, step_samples=step_samples, batch_size=batch_size
        )


class ClosedFormDecoder(Decoder):
    """A :class:`Decoder` fitted in closed form by :meth:`fit`, scikit-learn style.

    ``fit`` returns the decoder, the learned parameters end in ``_``, and
    ``history_`` holds the training metrics (one row in the networks' history layout).
    """

    closed_form: ClassVar[bool] = True
    history_: Any

    def fit(
        self, X: np.ndarray, y: np.ndarray, *, masks: np.ndarray | None = None, offsets: Any = "center",
        window_samples: int | None = None, step_samples: int, progress: bool = False,
    ) -> ClosedFormDecoder:
        """Fit on prepared segments ``X`` (n_segments, n_grids, n_samples, rows, cols) with gestures
        ``y`` (n_segments,), augmented by ``masks`` (n_copies, n_grids, p, q) and shift
        ``offsets`` (every copy x segment x offset x window); returns self."""
        raise NotImplementedError


def _device_of(model: torch.nn.Module) -> torch.device:
    try:
        return next(model.parameters()).device
    except StopIteration:
        return torch.device("cpu")


class WindowScorer:
    """The generic :class:`MaskedScorer`: masked patches through ``forward_windows``.

    The test segments go to the model's device once; each call zeroes the masks'
    electrodes of every segment on the fly, so nothing of size masks x segments is
    stored. ``batch_size`` segments (times masks) go through one forward pass. The
    patch ``(p, q)`` is the masks' (checked against the model's by the protocols,
    :func:`robustemg.evaluation.protocol.check_patch_inputs`), so a plain module without a
    ``patch`` attribute scores as well.

    Parameters
    ----------
    model : Decoder
    emg : ndarray of float32, shape (n_segments, n_grids, n_samples, rows, cols)
    window_samples, step_samples : int
    batch_size : int
        Segments per forward pass; several masks share a pass when it is larger than
        the number of segments (:attr:`masks_per_call`).
    """

    def __init__(
        self, model: Any, emg: np.ndarray, *, window_samples: int, step_samples: int,
        batch_size: int,
    ) -> None:
        self.model = model
        self.device = _device_of(model)
        self.emg = torch.from_numpy(np.ascontiguousarray(emg)).to(self.device)  # (S, G, T, rows, cols)
        self.window_samples, self.step_samples = window_samples, step_samples
        self.batch_size = max(1, int(batch_size))
        self.masks_per_call = max(1, self.batch_size // self.emg.shape[0])

    def __call__(self, masks: np.ndarray, offset: tuple[int, int]) -> torch.Tensor:
        r, c = offset
        masks = np.asarray(masks, dtype=bool)  # (m, G, p, q)
        p, q = masks.shape[-2:]
        keep = torch.from_numpy(~masks).to(self.device, self.emg.dtype)
        patch = self.emg[..., r : r + p, c : c + q]  # (S, G, T, p, q) view
        preds = []
        for s0 in range(0, patch.shape[0], self.batch_size):
            seg = patch[s0 : s0 + self.batch_size]  # (s, G, T, p, q)
            # (m, s, G, T, p, q): every mask of the chunk on every segment of the batch
            x = seg.unsqueeze(0) * keep[:, None, :, None]
            m, s = x.shape[:2]
            x = x.reshape(m * s, *seg.shape[1:])  # (m * s, G, T, p, q)
            scores = self.model.forward_windows(x, self.window_samples, self.step_samples)
            preds.append(scores.argmax(-1).reshape(m, s, -1))  # (m, s, n_windows): the prediction
        return torch.cat(preds, dim=1)  # (m, S, n_windows)


def masked_scorer(
    model: Any, emg: np.ndarray, *, window_samples: int, step_samples: int, batch_size: int
) -> MaskedScorer:
    """``model.masked_scorer(...)``; a module with only ``forward_windows`` gets :class:`WindowScorer`.

    The fallback lets a plain ``nn.Module`` with ``forward_windows`` (a test double,
    a user's own network) go through the protocols as the grid's models do.
    """
    make = getattr(model, "masked_scorer", None)
    if make is None:
        return WindowScorer(
            model, emg, window_samples=window_samples, step_samples=step_samples, batch_size=batch_size
        )
    scorer: MaskedScorer = make(
        emg, window_samples=window_samples, step_samples=step_samples, batch_size=batch_size
    )
    return scorer


def model_payload(model: Decoder) -> dict[str, Any]:
    """What a saved model file holds: format, name, hyper-parameters, CPU ``state_dict``.

    Only plain types and tensors, so that ``torch.load(path, weights_only=True)``
    reads it back.
    """
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return {
        "format": MODEL_FORMAT,
        "name": type(model).name,
        "hparams": dict(model.hparams),
        "state_dict": state,
    }

