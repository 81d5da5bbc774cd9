"""The dropout test protocol of the paper's section IV.

For each test dropout rate (0, 10, 25, 50, 75%) and each of the rate's test
masks (30 by default, drawn once from the mask-bank seed and shared by every
model), a trained model is scored on every window of every test segment at
every shift offset with the mask's electrodes zeroed. The result is one
accuracy per (rate, mask): the distribution the Mann-Whitney tests compare.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch import nn

from ..augmentation.masks import TEST_RATES, MaskBanks, resolve_offsets
from ..data import Segments
from ..data.windows import n_windows
from ..models.decoder import Decoder, masked_scorer

__all__ = ["ProtocolResult", "evaluate_dropout", "check_patch_inputs"]

@dataclass
class ProtocolResult:
    """Per-mask accuracies and per-rate confusion matrices of one model on one subject.

    Attributes
    ----------
    per_mask : pandas.DataFrame
        Columns ``subject, rate, mask, accuracy, n_windows``; one row per
        (rate, mask). ``n_windows`` counts windows x offsets scored.
    confusion : dict of float -> ndarray of int64, shape (n_outputs, n_outputs)
        Rows true gesture, columns predicted, summed over the rate's masks.
    """

    per_mask: pd.DataFrame
    confusion: dict[float, np.ndarray]

    @property
    def accuracy_by_rate(self) -> dict[float, float]:
        """Mean over masks of the per-mask accuracy, per rate."""
        means = self.per_mask.groupby("rate")["accuracy"].mean()
        return {float(rate): float(acc) for rate, acc in means.items()}


def _check_inputs(model: Decoder | nn.Module, test: Segments, window_samples: int) -> None:
    if test.context_samples != 0:
        raise ValueError(
            f"test segments still carry {test.context_samples} context samples: "
            "evaluate prepared data (robustemg.preprocessing.prepare.load_prepared_subject)"
        )
    n_outputs = getattr(model, "n_outputs", None)
    if n_outputs is not None and test.gesture.max() >= n_outputs:
        raise ValueError(
            f"test gesture index {int(test.gesture.max())} is outside the model's "
            f"{n_outputs} outputs"
        )
    n_windows(test.n_samples, window_samples, 1)  # raises for segments shorter than a window


def check_patch_inputs(model: object, test: Segments, banks: MaskBanks) -> tuple[int, int]:
    """The patch ``(p, q)`` a protocol scores: the banks', checked against the model and the data.

    Raises
    ------
    ValueError
        If the banks' masks are for another number of grids than ``test``'s, a
        patch that does not fit its grid, or another patch than the model's
        (``model.patch`` where it has one); the message names ``augment.patch``.
    """
    patch = banks.shape
    if banks.n_grids != test.n_grids:
        raise ValueError(
            f"mask banks of {banks.n_grids} grid(s) for test segments of {test.n_grids}: make the "
            "banks for the run's geometry (robustemg.experiment.run.make_banks)"
        )
    grid = test.emg.shape[-2:]
    if patch[0] > grid[0] or patch[1] > grid[1]:
        raise ValueError(
            f"mask banks of {patch[0]}x{patch[1]} masks ('augment.patch') do not fit the "
            f"{grid[0]}x{grid[1]} grid of the test segments"
        )
    model_patch = getattr(model, "patch", None)
    if model_patch is not None and tuple(model_patch) != patch:
        raise ValueError(
            f"mask banks of {patch[0]}x{patch[1]} masks for a {type(model).__name__} built for "
            f"{model_patch[0]}x{model_patch[1]} patches: both must follow 'augment.patch'"
        )
    return patch


def _model_device(model: nn.Module) -> torch.device:
    try:
        return next(model.parameters()).device
    except StopIteration:
        return torch.device("cpu")


@torch.inference_mode()
def evaluate_dropout(
    model: Decoder,
    test: Segments,
    banks: MaskBanks,
    *,
    window_samples: int,
    step_samples: int,
    rates: Sequence[float] = TEST_RATES,
    offsets: str | Sequence[tuple[int, int]] = "all",
    batch_size: int = 16,
    progress: bool = False,
) -> ProtocolResult:
    """Score a trained decoder under the dropout protocol.

    The decoder's ``masked_scorer`` (:class:`robustemg.models.decoder.Decoder`) does
    the inner loop: a network runs its trunk once per (mask, offset, segment) through
    ``forward_windows``, masks applied on the fly on its device, so nothing of size
    masks x segments is ever stored; the LDA computes the clean features once and
    multiplies per mask. This function plans the rates, counts and tabulates.

    At 0% every test mask is the empty mask, so the rate is evaluated once and
    its accuracy repeated for each of the bank's masks (identical values: the
    0% distribution is constant).

    Parameters
    ----------
    model : Decoder
        Trained CNN3D, CapsNet3D or fitted LDA; put in eval mode here and its mode
        restored on every exit (an exception included).
    test : Segments
        Prepared test segments, ``emg`` shape ``(n_segments, n_grids, n_samples, rows, cols)``
        (the database: 8 x 8).
    banks : MaskBanks
        ``banks.test[rate]`` of shape ``(n_masks, n_grids, p, q)``, True = dropped; the
        patch ``(p, q)`` (the paper's 6x6) is ``banks.shape`` and must be the model's.
    window_samples, step_samples : int
        Window geometry.
    rates : sequence of float
        Test dropout rates; each must be in ``banks.test``.
    offsets : "all", "center" or list of (row, col)
        Shift patches scored for every mask.
    batch_size : int
        Segments per forward pass of a network (several masks share a pass when it is
        larger than the number of segments).
    progress : bool
        tqdm bar over (rate, mask), closed on every exit.

    Returns
    -------
    ProtocolResult
    """
    _check_inputs(model, test, window_samples)
    patch = check_patch_inputs(model, test, banks)
    offsets = resolve_offsets(offsets, test.emg.shape[-2:], patch)
    n_out = int(getattr(model, "n_outputs", int(test.gesture.max()) + 1))
    n_win = n_windows(test.n_samples, window_samples, step_samples)
    n_seg = test.n_segments

    plan: list[tuple[float, int, np.ndarray]] = []  # (rate, n_masks in bank, distinct masks to run)
    for rate in rates:
        rate = float(rate)
        if rate not in banks.test:
            raise ValueError(f"rate {rate} has no test masks in the bank (has {sorted(banks.test)})")
        masks = np.asarray(banks.test[rate], dtype=bool)
        plan.append((rate, len(masks), masks[:1] if rate == 0.0 else masks))

    from tqdm.auto import tqdm

    was_training = model.training
    total = sum(len(m) for _, _, m in plan)
    bar = tqdm(total=total, desc="dropout protocol", unit="mask", disable=not progress, mininterval=1.0)
    try:
        model.eval()
        scorer = masked_scorer(
            model, test.emg, window_samples=window_samples, step_samples=step_samples,
            batch_size=batch_size,
        )
        device = scorer.device
        gesture = torch.from_numpy(test.gesture).to(device).view(1, n_seg, 1)  # (1, S, 1)
        rows: list[dict[str, Any]] = []
        confusion: dict[float, np.ndarray] = {}
        for rate, n_bank, masks in plan:
            cm = torch.zeros(n_out * n_out, dtype=torch.int64, device=device)
            correct = torch.zeros(len(masks), dtype=torch.int64, device=device)
            step = scorer.masks_per_call
            for m0 in range(0, len(masks), step):
                chunk = masks[m0 : m0 + step]  # (m, G, p, q)
                for offset in offsets:
                    pred = scorer(chunk, offset)  # (m, S, n_windows)
                    correct[m0 : m0 + len(chunk)] += (pred == gesture).sum(dim=(1, 2))
                    cm += torch.bincount(
                        (gesture.expand_as(pred) * n_out + pred).reshape(-1), minlength=n_out * n_out
                    )
                bar.update(len(chunk))
            n_scored = n_seg * n_win * len(offsets)
            acc = (correct.double() / n_scored).cpu().numpy()
            cm_np = cm.reshape(n_out, n_out).cpu().numpy()
            if rate == 0.0:
                # One evaluation stands for the n_bank identical empty masks.
                acc = np.repeat(acc, n_bank)
                cm_np = cm_np * n_bank
            confusion[rate] = cm_np
            rows.extend(
                {
                    "subject": test.subject,
                    "rate": rate,
                    "mask": i,
                    "accuracy": float(a),
                    "n_windows": n_scored,
                }
                for i, a in enumerate(acc)
            )
    finally:
        bar.close()
        model.train(was_training)
    return ProtocolResult(per_mask=pd.DataFrame(rows), confusion=confusion)
