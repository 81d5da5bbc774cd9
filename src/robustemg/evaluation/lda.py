"""The dropout protocol for the LDA baseline (kept for its callers).

:func:`robustemg.evaluation.protocol.evaluate_dropout` scores every decoder through its
``masked_scorer``; the LDA's (:class:`robustemg.models.lda.model.LDAScorer`) computes the
clean test features once per segment and costs one matrix product per (mask,
offset), since a dropped electrode's features are 0. :func:`evaluate_dropout_lda`
is that call without the networks' ``batch_size``.
"""

from __future__ import annotations

from collections.abc import Sequence

from ..augmentation.masks import TEST_RATES, MaskBanks
from ..data import Segments
from ..models.lda.model import LDADecoder
from .protocol import ProtocolResult, evaluate_dropout

__all__ = ["evaluate_dropout_lda"]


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

    The same as :func:`robustemg.evaluation.protocol.evaluate_dropout` (same parameters less
    ``batch_size``, which the LDA does not use).
    """
    return evaluate_dropout(
        model, test, banks, window_samples=window_samples, step_samples=step_samples,
        rates=rates, offsets=offsets, progress=progress,
    )
