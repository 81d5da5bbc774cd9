"""The dropout protocol for the LDA baseline, from clean features computed once.

:func:`robustemg.evaluate.evaluate_dropout` scores any model with ``forward_windows``,
the LDA included, by recomputing features of every masked segment: 121 feature passes
over the test set. A dropped electrode's features are 0, so the features of a masked
window are the clean ones times the mask's keep vector ``k``, and the LDA's scores
are ``f @ (coef * k).T + intercept``: here the test features are computed once per
segment over the whole 8x8 grids, and each (mask, offset) costs one matrix product.
The result (per-mask accuracies, confusion matrices, the 0% shortcut) is that of
:func:`robustemg.evaluate.evaluate_dropout` (tested against the window-by-window
reference).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
import torch

from .augment import TEST_RATES, MaskBanks, resolve_offsets
from .data import Segments
from .evaluate import ProtocolResult, check_patch_inputs
from .lda_training import clean_grid_features, keep_vectors, patch_features
from .models.lda import LDADecoder

__all__ = ["evaluate_dropout_lda"]


@torch.no_grad()
def evaluate_dropout_lda(
    model: LDADecoder,
    test: Segments,
    banks: MaskBanks,
    *,
    window_samples: int,
    step_samples: int,
    rates: Sequence[float] = TEST_RATES,
    offsets: str | Sequence[tuple[int, int]] = "all",
    progress: bool = False,
) -> ProtocolResult:
    """Score a fitted :class:`LDADecoder` under the dropout protocol.

    Parameters
    ----------
    model : LDADecoder
        Fitted (:func:`robustemg.lda_training.fit_lda`).
    test : Segments
        Prepared test segments, emg (n_segments, n_grids, n_samples, rows, cols).
    banks : MaskBanks
        ``banks.test[rate]`` of shape (n_masks, n_grids, p, q), True = dropped; the
        patch ``banks.shape`` must be the model's.
    window_samples, step_samples : int
        Window geometry; ``window_samples`` must be the model's ``n_times``.
    rates : sequence of float
        Test dropout rates, each in ``banks.test``.
    offsets : "all", "center" or list of (row, col)
        Shift patches scored for every mask.
    progress : bool
        tqdm bar over (rate, mask).

    Returns
    -------
    ProtocolResult
        As :func:`robustemg.evaluate.evaluate_dropout`.
    """
    from tqdm.auto import tqdm

    if not isinstance(model, LDADecoder):
        raise ValueError(f"model must be an LDADecoder, got {type(model).__name__}")
    if test.context_samples != 0:
        raise ValueError(
            f"test segments still carry {test.context_samples} context samples: evaluate prepared data"
        )
    if window_samples != model.n_times:
        raise ValueError(f"window_samples={window_samples}; expected the model's n_times={model.n_times}")
    n_out = model.n_outputs
    if test.gesture.max() >= n_out:
        raise ValueError(f"test gesture index {int(test.gesture.max())} is outside the model's {n_out} outputs")
    patch = check_patch_inputs(model, test, banks)
    offsets = resolve_offsets(offsets, test.emg.shape[-2:], patch)
    grid = clean_grid_features(test, window_samples, step_samples, **model.thresholds)
    n_win = grid.shape[1]
    scale = model.feature_scale.detach().cpu().numpy()
    scaled = [torch.from_numpy(patch_features(grid, o, patch) / scale) for o in offsets]  # each (S*W, p)
    truth = torch.from_numpy(np.repeat(test.gesture.astype(np.int64), n_win))  # (S*W,)
    coef = model.coef.detach().cpu()
    intercept = model.intercept.detach().cpu()

    plan = []
    for rate in rates:
        rate = float(rate)
        if rate not in banks.test:
            raise ValueError(f"rate {rate} has no test masks in the bank (has {sorted(banks.test)})")
        masks = np.asarray(banks.test[rate], dtype=bool)
        plan.append((rate, len(masks), masks[:1] if rate == 0.0 else masks))
    bar = tqdm(total=sum(len(m) for *_, m in plan), desc="dropout protocol (lda)", unit="mask",
               disable=not progress, mininterval=1.0)
    rows, confusion = [], {}
    n_scored = test.n_segments * n_win * len(offsets)
    for rate, n_bank, masks in plan:
        keep = torch.from_numpy(keep_vectors(masks, test.n_grids))  # (M, p)
        cm = torch.zeros(n_out * n_out, dtype=torch.int64)
        correct = np.zeros(len(masks), dtype=np.int64)
        for i, k in enumerate(keep):
            masked_coef = (coef * k).T  # (p, n_out): the mask's zeros moved onto the weights
            for features in scaled:
                pred = (features @ masked_coef + intercept).argmax(-1)  # (S*W,)
                correct[i] += int((pred == truth).sum())
                cm += torch.bincount(truth * n_out + pred, minlength=n_out * n_out)
            bar.update()
        acc = correct / n_scored
        cm = cm.reshape(n_out, n_out).numpy()
        if rate == 0.0:
            acc, cm = np.repeat(acc, n_bank), cm * n_bank
        confusion[rate] = cm
        rows.extend(
            {"subject": test.subject, "rate": rate, "mask": i, "accuracy": float(a), "n_windows": n_scored}
            for i, a in enumerate(acc)
        )
    bar.close()
    return ProtocolResult(per_mask=pd.DataFrame(rows), confusion=confusion)
