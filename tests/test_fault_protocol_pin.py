"""One small ``evaluate_faults`` call pinned: its result tables, bit for bit.

The digests were computed by running this call on the fault protocol as it was
before ``evaluate_faults`` was split into plan / inject / handle / score helpers
(commit adcc150, the one 142-line function): the split must give the same
tables, the same rows in the same order, every accuracy the same float.
"""

import hashlib
import warnings

import numpy as np
import pytest
import torch

from reference import prepare_subject
from robustemg.augmentation.masks import make_mask_banks
from robustemg.data import load_subject
from robustemg.data.derivation import derivation_matrix
from robustemg.faults.protocol import evaluate_faults
from robustemg.faults.quality import QualityMonitor


class _Probe(torch.nn.Module):
    """A decoder whose answer follows its input: a fixed random projection of each window's channel means.

    An untrained network answers one class whatever its input (the pin would see no change);
    this one's per-window argmax moves with every channel, so a changed fault or handling
    changes the accuracies.
    """

    rectified_input = True
    n_outputs = 3

    def __init__(self, n_channels: int):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.weight = torch.nn.Parameter(torch.randn(self.n_outputs, n_channels, generator=g, dtype=torch.float64))

    def forward_windows(self, x: torch.Tensor, window_samples: int, step_samples: int) -> torch.Tensor:
        """``x`` (batch, G, T, p, q) -> logits (batch, n_windows, n_outputs)."""
        means = x.double().unfold(2, window_samples, step_samples).mean(-1)  # (batch, G, n_win, p, q)
        feats = means.permute(0, 2, 1, 3, 4).flatten(2)  # (batch, n_win, G * p * q)
        # Centred across channels: rectified means share a positive level that would pick one class.
        return (feats - feats.mean(-1, keepdim=True)) @ self.weight.T

#: SHA-256 of the CSV of ``per_mask`` and of ``detection`` (floats at 9 significant digits: the last
#: bits of sums may differ between CPUs, a changed protocol moves far more),
#: computed by running the pre-split evaluate_faults (commit adcc150; the 17-digit pin matched too).
PER_MASK_SHA256 = "4b8b1bb8efc3ac8af9a1f2f8e3906c19facf2b4f1051101edf454a0cf1634c36"
DETECTION_SHA256 = "d01a08fa8f03be74a241b65beb03f7a02096d90c6b5d990441ca862552911ce2"


def _sha256(frame) -> str:
    return hashlib.sha256(frame.to_csv(index=False, float_format="%.9g").encode()).hexdigest()


@pytest.fixture(scope="module")
def result(synthetic_subject_file):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        segments = load_subject(synthetic_subject_file, duration_s=0.6, context_s=0.2)
    prepared = prepare_subject(segments)
    raw_test = segments.select_repetitions([2, 5])
    monitor = QualityMonitor(segments.fs).fit(segments.select_repetitions([1, 3, 4]).emg)
    window = 205
    banks = make_mask_banks([0.0, 0.25], n_train=2, n_test=3, seed=3)
    model = _Probe(2 * int(np.prod(banks.shape)))
    # Every branch: the zero fault (the dropout arithmetic), a contact fault through the derivation,
    # the bridge (partners), rate 0 (one mask repeated), two offsets, masks and segments in batches.
    return evaluate_faults(
        model, raw_test, prepared, banks, window_samples=window, step_samples=102, monitor=monitor,
        faults=["zero", "powerline", "bridge", "noise"], rates=[0.0, 0.25], n_masks=2,
        offsets=[(0, 0), (1, 2)], derivation=derivation_matrix(2, "column-major"), seed=5, batch_size=4,
    )


def test_evaluate_faults_tables_are_bit_identical_to_the_pre_split_code(result):
    per_mask, detection = result.per_mask, result.detection
    assert list(per_mask.columns) == ["subject", "fault", "rate", "mask", "handling", "accuracy", "n_windows"]
    assert len(per_mask) == 4 * (2 + 2) * 5 and len(detection) == 4 * (2 + 2)  # rate 0: its one mask, repeated
    assert per_mask["accuracy"].nunique() > 8  # the model's answers change with the fault and handling
    assert _sha256(per_mask) == PER_MASK_SHA256
    assert _sha256(detection) == DETECTION_SHA256
