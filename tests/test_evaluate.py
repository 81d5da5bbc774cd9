"""The dropout protocol: the fast path equals the window-by-window reference; masks hit the right electrodes."""

import numpy as np
import pytest
import torch
from torch import nn

from reference import evaluate_dropout_reference
from robustemg.augmentation.masks import make_mask_banks
from robustemg.data import Segments
from robustemg.evaluation.protocol import evaluate_dropout
from robustemg.models import build_model, fast_paths


def prepared_segments(n_per_class=2, n_classes=3, n_samples=40, seed=0):
    rng = np.random.default_rng(seed)
    n = n_per_class * n_classes
    emg = np.abs(rng.standard_normal((n, 2, n_samples, 8, 8))).astype(np.float32)
    return Segments(
        emg=emg,
        gesture=np.repeat(np.arange(n_classes), n_per_class).astype(np.int64),
        repetition=np.resize([2, 5], n).astype(np.int64),
        fs=100.0,
        subject="t",
    )


class ElectrodeReader(nn.Module):
    """Predicts class 1 when the window mean of one patch electrode exceeds 0.5, else class 0."""

    n_outputs = 2

    def __init__(self, grid, row, col):
        super().__init__()
        self.grid, self.row, self.col = grid, row, col
        self.dummy = nn.Parameter(torch.zeros(()))  # gives the module a device

    def forward(self, x):  # (B, G, W, 6, 6)
        v = x[:, self.grid, :, self.row, self.col].mean(-1)
        return torch.stack([0.5 - v, v - 0.5], dim=-1)

    def forward_windows(self, x, window_samples, step_samples):  # (B, G, T, 6, 6)
        v = x[:, self.grid, :, self.row, self.col].unfold(1, window_samples, step_samples).mean(-1)
        return torch.stack([0.5 - v, v - 0.5], dim=-1)  # (B, n_windows, 2)


def test_masks_drop_exactly_the_masked_electrode():
    # Gesture 1 segments carry 1.0 at the centre patch's electrode (2, 3) of grid 1
    # (8x8 position (3, 4)); everything else is 0. The reader is right on every
    # window unless the mask drops that electrode, then wrong on every gesture-1 window.
    seg = prepared_segments(n_per_class=2, n_classes=2, n_samples=30)
    emg = np.zeros_like(seg.emg)
    emg[seg.gesture == 1, 1, :, 3, 4] = 1.0
    seg = seg.with_emg(emg)
    banks = make_mask_banks([0.0, 0.25, 0.5], n_train=2, n_test=12, seed=3)
    result = evaluate_dropout(
        ElectrodeReader(1, 2, 3), seg, banks, window_samples=10, step_samples=4, offsets="center",
        rates=[0.0, 0.25, 0.5],
    )
    for rate in (0.25, 0.5):
        masks = banks.test[rate]
        acc = result.per_mask.query("rate == @rate").sort_values("mask")["accuracy"].to_numpy()
        dropped = masks[:, 1, 2, 3]
        assert dropped.any() and not dropped.all(), "the bank should contain both cases"
        np.testing.assert_allclose(acc, np.where(dropped, 0.5, 1.0))
    assert (result.per_mask.query("rate == 0")["accuracy"] == 1.0).all()


@pytest.mark.parametrize("name", ["cnn3d", "capsnet3d"])
@pytest.mark.parametrize("offsets", ["center", "all"])
def test_fast_protocol_equals_window_by_window_reference(name, offsets):
    seg = prepared_segments(n_per_class=1, n_classes=3, n_samples=44)
    window, step = 24, 4
    model = build_model(name, n_grids=2, n_times=window, n_outputs=3, width=0.0625,
                        time_scale=0.06, seed=1)
    # Random weights give near-constant predictions; scaling the last layer spreads them.
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(3.0)
    banks = make_mask_banks([0.0, 0.1, 0.5], n_train=2, n_test=3, seed=0)
    kwargs = dict(window_samples=window, step_samples=step, rates=[0.0, 0.1, 0.5], offsets=offsets)
    fast = evaluate_dropout(model, seg, banks, batch_size=5, **kwargs)
    with fast_paths(enabled=False):  # the reference through PyTorch's own modules
        slow = evaluate_dropout_reference(model, seg, banks, **kwargs)
    cols = ["rate", "mask", "accuracy", "n_windows"]
    np.testing.assert_allclose(fast.per_mask[cols].to_numpy(), slow.per_mask[cols].to_numpy())
    for rate in slow.confusion:
        np.testing.assert_array_equal(fast.confusion[rate], slow.confusion[rate])
    n_win = 1 + (44 - window) // step
    assert fast.per_mask["n_windows"].iloc[0] == 3 * n_win * (9 if offsets == "all" else 1)
    assert len(fast.per_mask) == 3 * 3
    assert set(fast.accuracy_by_rate) == {0.0, 0.1, 0.5}


def test_zero_rate_is_evaluated_once_and_repeated():
    seg = prepared_segments(n_per_class=2, n_classes=2, n_samples=30)
    banks = make_mask_banks([0.0], n_train=1, n_test=7, seed=0)
    calls = []

    class Counting(ElectrodeReader):
        def forward_windows(self, x, w, s):
            calls.append(x.shape[0])
            return super().forward_windows(x, w, s)

    result = evaluate_dropout(
        Counting(0, 0, 0), seg, banks, window_samples=10, step_samples=5, rates=[0.0],
        offsets="center", batch_size=64,
    )
    assert sum(calls) == seg.n_segments, "the empty mask must be scored once, not 7 times"
    acc = result.per_mask["accuracy"].to_numpy()
    assert len(acc) == 7 and np.all(acc == acc[0])
    assert result.confusion[0.0].sum() == 7 * seg.n_segments * 5


def test_refuses_unprepared_data_and_unknown_rates():
    seg = prepared_segments(n_classes=2)
    banks = make_mask_banks([0.0], n_train=1, n_test=2, seed=0)
    with pytest.raises(ValueError, match="context"):
        evaluate_dropout(
            ElectrodeReader(0, 0, 0), seg.with_emg(seg.emg, context_samples=2), banks,
            window_samples=10, step_samples=5,
        )
    with pytest.raises(ValueError, match="rate 0.25 has no test masks"):
        evaluate_dropout(
            ElectrodeReader(0, 0, 0), seg, banks, window_samples=10, step_samples=5,
            rates=[0.0, 0.25],
        )
