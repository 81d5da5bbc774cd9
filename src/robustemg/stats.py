"""Significance of the accuracy drop under dropout: Mann-Whitney U against 0%, Bonferroni.

The paper (section IV) compares, for one trained model variant, the distribution of
per-mask accuracies at each test dropout rate with the distribution at 0% using a
two-sided Mann-Whitney-Wilcoxon test, corrects the p-values of the compared rates with
Bonferroni and prints markers ns / * / ** / *** / ****. This module is that test on
plain arrays; building the per-mask samples from a results table is
:mod:`robustemg.report.tables`' job.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import pandas as pd
from scipy.stats import mannwhitneyu
from statsmodels.stats.multitest import multipletests

__all__ = [
    "EXACT_MAX_N",
    "METHOD_ALL_EQUAL",
    "METHOD_ASYMPTOTIC",
    "METHOD_EXACT",
    "COMPARISON_COLUMNS",
    "compare_rates",
    "marker",
    "rank_biserial",
]

#: The exact null distribution of U is used only when the smaller sample has at most
#: this many values and no value ties (scipy's own ``method="auto"`` rule); the exact
#: distribution assumes no ties, so with ties the tie-corrected normal approximation
#: is the honest choice.
EXACT_MAX_N = 8
#: ``method`` column values of :func:`compare_rates`.
METHOD_EXACT = "exact"
METHOD_ASYMPTOTIC = "asymptotic"
#: Every value of both samples is the same number: there is no evidence of a
#: difference, p is 1 by definition (the normal approximation would divide by a zero
#: variance).
METHOD_ALL_EQUAL = "all-equal"
#: Columns of the frame :func:`compare_rates` returns, in order.
COMPARISON_COLUMNS = (
    "n",
    "mean",
    "median",
    "U",
    "p",
    "p_bonferroni",
    "marker",
    "rank_biserial",
    "method",
)

# Upper bounds (exclusive) of each marker's p-value band, from the most significant.
_MARKER_BANDS = ((0.0001, "****"), (0.001, "***"), (0.01, "**"), (0.05, "*"))


def marker(p: float) -> str:
    """Significance marker of a (corrected) p-value, as in the paper.

    Parameters
    ----------
    p : float
        p-value in [0, 1].

    Returns
    -------
    str
        ``"ns"`` for p >= 0.05, ``"*"`` for 0.01 <= p < 0.05, ``"**"`` for
        0.001 <= p < 0.01, ``"***"`` for 0.0001 <= p < 0.001, ``"****"`` below.
        A p-value exactly on a boundary gets the less significant marker
        (p = 0.05 is ``"ns"``, p = 0.0001 is ``"***"``).

    Raises
    ------
    ValueError
        If ``p`` is NaN or outside [0, 1].
    """
    p = float(p)
    if not 0.0 <= p <= 1.0:  # also catches NaN
        raise ValueError(f"p must be a probability in [0, 1], got {p}")
    for upper, text in _MARKER_BANDS:
        if p < upper:
            return text
    return "ns"


def rank_biserial(u_statistic: float, n_x: int, n_y: int) -> float:
    """Rank-biserial correlation of a Mann-Whitney U statistic.

    ``r = 2 U / (n_x n_y) - 1`` where ``U`` counts the pairs (x_i, y_j) with
    x_i > y_j plus half the ties; so ``r = P(X > Y) - P(X < Y)`` over all pairs,
    in [-1, 1]: -1 when every x is below every y, 0 for complete overlap.

    Parameters
    ----------
    u_statistic : float
        U of the first sample (scipy's ``mannwhitneyu(x, y).statistic``).
    n_x, n_y : int
        Sample sizes (> 0).

    Returns
    -------
    float
    """
    if n_x < 1 or n_y < 1:
        raise ValueError(f"n_x and n_y must be >= 1, got {n_x}, {n_y}")
    return 2.0 * float(u_statistic) / (n_x * n_y) - 1.0


def _as_sample(values: object, rate: float) -> np.ndarray:
    """1-D float64 array of finite values, or a ValueError naming the rate."""
    sample = np.asarray(values, dtype=np.float64)
    if sample.ndim != 1 or sample.size == 0:
        raise ValueError(
            f"acc_by_rate[{rate}] must be a non-empty 1-D sequence of accuracies, "
            f"got shape {sample.shape}"
        )
    if not np.all(np.isfinite(sample)):
        raise ValueError(f"acc_by_rate[{rate}] contains NaN or infinite values: {sample}")
    return sample


def _find_key(keys: list[float], baseline: float) -> float:
    """The key equal to ``baseline`` up to float rounding (0.1 written two ways)."""
    matches = [k for k in keys if math.isclose(k, baseline, rel_tol=0.0, abs_tol=1e-9)]
    if not matches:
        raise ValueError(f"baseline rate {baseline} is not among the rates {sorted(keys)}")
    return matches[0]


def _one_test(x: np.ndarray, y: np.ndarray) -> tuple[float, float, str]:
    """U of ``x``, two-sided p and the method used, for ``x`` against ``y``."""
    pooled = np.concatenate([x, y])
    if np.all(pooled == pooled[0]):
        # Every rank is the same: U sits at its null mean and p = 1. scipy's
        # asymptotic path divides by a zero tie-corrected variance here (nan in some
        # versions), so the value is set rather than computed.
        return x.size * y.size / 2.0, 1.0, METHOD_ALL_EQUAL
    has_ties = np.unique(pooled).size < pooled.size
    small = min(x.size, y.size) <= EXACT_MAX_N
    method = METHOD_EXACT if small and not has_ties else METHOD_ASYMPTOTIC
    # use_continuity only affects the asymptotic method (scipy's default, kept).
    result = mannwhitneyu(x, y, alternative="two-sided", method=method)
    return float(result.statistic), float(result.pvalue), method


def compare_rates(acc_by_rate: Mapping[float, object], baseline: float = 0.0) -> pd.DataFrame:
    """Two-sided Mann-Whitney U of each rate's accuracies against the baseline's.

    Parameters
    ----------
    acc_by_rate : mapping float -> array-like, each of shape (n_rate,)
        Per-mask accuracies (in the paper: 30 masks, each the mean over subjects) at
        each test dropout rate. Must contain ``baseline``.
    baseline : float, default 0.0
        Rate the others are compared with.

    Returns
    -------
    pandas.DataFrame
        One row per compared rate (the baseline itself has no row), index ``rate``
        ascending, columns :data:`COMPARISON_COLUMNS`:

        - ``n``, ``mean``, ``median``: size, mean and median of that rate's values;
        - ``U``: Mann-Whitney U of that rate's sample (``x``) against the baseline
          (``y``), i.e. the number of pairs with x > y plus half the ties;
        - ``p``: two-sided p-value; ``p_bonferroni``: Bonferroni-corrected over the
          rows of this frame (``statsmodels.stats.multitest.multipletests``), capped
          at 1; ``marker``: :func:`marker` of ``p_bonferroni``;
        - ``rank_biserial``: :func:`rank_biserial` of ``U`` (negative when the rate's
          accuracies are below the baseline's);
        - ``method``: ``"exact"`` when the smaller sample has at most
          :data:`EXACT_MAX_N` values and no value occurs twice in the pooled
          samples; ``"asymptotic"`` (normal approximation with tie correction and
          continuity correction) otherwise; ``"all-equal"`` when every value of both
          samples is the same number, where p is set to 1 (no difference can be
          detected; the normal approximation is undefined).

        With no rate besides the baseline the frame has no rows.

    Raises
    ------
    ValueError
        If the baseline is missing or a sample is empty, not 1-D or not finite.
    """
    keys = [float(k) for k in acc_by_rate]
    samples = {float(k): _as_sample(v, float(k)) for k, v in acc_by_rate.items()}
    if len(samples) != len(keys):
        raise ValueError(f"acc_by_rate has duplicate rates after conversion to float: {keys}")
    base_key = _find_key(keys, float(baseline))
    y = samples[base_key]
    rates = sorted(k for k in keys if k != base_key)

    rows = []
    for rate in rates:
        x = samples[rate]
        u_stat, p_value, method = _one_test(x, y)
        rows.append(
            {
                "n": int(x.size),
                "mean": float(np.mean(x)),
                "median": float(np.median(x)),
                "U": u_stat,
                "p": p_value,
                "rank_biserial": rank_biserial(u_stat, x.size, y.size),
                "method": method,
            }
        )
    frame = pd.DataFrame(rows, index=pd.Index(rates, name="rate", dtype=np.float64))
    if rows:
        frame["p_bonferroni"] = multipletests(frame["p"].to_numpy(), method="bonferroni")[1]
        frame["marker"] = [marker(p) for p in frame["p_bonferroni"]]
    else:
        frame = pd.DataFrame(
            {c: pd.Series(dtype=object) for c in COMPARISON_COLUMNS},
            index=pd.Index([], name="rate", dtype=np.float64),
        )
    return frame.loc[:, list(COMPARISON_COLUMNS)]
