"""Significance of the accuracy drop under dropout: tests against 0%, Bonferroni, resolution.

The paper (section IV) compares, for one trained model variant, the accuracies at each
test dropout rate with those at 0% using a two-sided Mann-Whitney-Wilcoxon test,
corrects the p-values of the compared rates with Bonferroni and prints markers
ns / * / ** / *** / ****. This module holds the tests on plain arrays:

- :func:`compare_rates`: the paper's unpaired Mann-Whitney U of each rate against the
  baseline;
- :func:`compare_rates_paired`: the Wilcoxon signed-rank test of each unit's drop, for
  samples paired by position (one value per subject at every rate);
- :func:`mann_whitney_min_p` and :func:`wilcoxon_min_p`: the smallest p-value a test
  can give with n values, so that a table of ``ns`` over few subjects explains itself.

Which values form a sample (the statistical unit, :data:`UNITS`) is decided by
:mod:`robustemg.report.tables`, which builds the samples from a results table.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import pandas as pd
from scipy.stats import PermutationMethod, mannwhitneyu, norm, wilcoxon
from statsmodels.stats.multitest import multipletests

__all__ = [
    "UNIT_SUBJECT",
    "UNIT_MASK",
    "UNITS",
    "TEST_MANN_WHITNEY",
    "TEST_WILCOXON",
    "TESTS",
    "EXACT_MAX_N",
    "WILCOXON_EXACT_MAX_N",
    "METHOD_ALL_EQUAL",
    "METHOD_ASYMPTOTIC",
    "METHOD_EXACT",
    "METHOD_PERMUTATION",
    "COMPARISON_COLUMNS",
    "PAIRED_COLUMNS",
    "compare_rates",
    "compare_rates_paired",
    "mann_whitney_min_p",
    "wilcoxon_min_p",
    "min_p",
    "marker",
    "rank_biserial",
]

#: Statistical unit "subject": one value per subject, the mean over its test masks
#: at that rate (the paper's unit: n = 19 subjects per side).
UNIT_SUBJECT = "subject"
#: Statistical unit "mask": one value per test mask, averaged over subjects. At 0%
#: every mask is the empty mask, so that sample is one value repeated.
UNIT_MASK = "mask"
#: The statistical units a grid file's ``stats.unit`` accepts.
UNITS = (UNIT_SUBJECT, UNIT_MASK)
#: The paper's unpaired two-sided Mann-Whitney U test.
TEST_MANN_WHITNEY = "mann-whitney"
#: The paired two-sided Wilcoxon signed-rank test (subject unit only).
TEST_WILCOXON = "wilcoxon"
#: Test names, and how captions spell them.
TESTS = {
    TEST_MANN_WHITNEY: "two-sided Mann-Whitney U",
    TEST_WILCOXON: "two-sided Wilcoxon signed-rank of each subject's drop",
}

#: The exact null distribution of U is used only when the smaller sample has at most
#: this many values and no value ties (scipy's own ``method="auto"`` rule); the exact
#: distribution assumes no ties, so with ties the tie-corrected normal approximation
#: is the honest choice.
EXACT_MAX_N = 8
#: The signed-rank test uses its exact null distribution up to this many non-zero
#: differences when none is zero and no two absolute differences tie (scipy's
#: ``method="auto"`` rule); otherwise the tie-corrected normal approximation.
WILCOXON_EXACT_MAX_N = 50
#: ``method`` column values of :func:`compare_rates`.
METHOD_EXACT = "exact"
METHOD_ASYMPTOTIC = "asymptotic"
#: Every value of both samples is the same number: there is no evidence of a
#: difference, p is 1 by definition (the normal approximation would divide by a zero
#: variance).
METHOD_ALL_EQUAL = "all-equal"
#: Signed-rank test with zero or tied differences on few subjects: every one of the
#: 2**n sign assignments is enumerated (scipy's permutation method, exact here).
METHOD_PERMUTATION = "permutation"
#: Up to this many pairs, 2**n sign assignments fit in scipy's default 9999 resamples,
#: so the permutation test enumerates them all and is deterministic.
WILCOXON_PERMUTATION_MAX_N = 13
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

#: Columns of the frame :func:`compare_rates_paired` returns, in order. ``W`` is the
#: signed-rank statistic (sum of the ranks of the positive differences rate - baseline)
#: and ``mean_drop`` / ``median_drop`` summarise baseline - rate per unit (positive
#: when accuracy falls).
PAIRED_COLUMNS = (
    "n",
    "mean_drop",
    "median_drop",
    "W",
    "p",
    "p_bonferroni",
    "marker",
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


def _split_samples(
    acc_by_rate: Mapping[float, object], baseline: float
) -> tuple[np.ndarray, list[tuple[float, np.ndarray]]]:
    """The baseline sample and the other rates' samples, rates ascending."""
    keys = [float(k) for k in acc_by_rate]
    samples = {float(k): _as_sample(v, float(k)) for k, v in acc_by_rate.items()}
    if len(samples) != len(keys):
        raise ValueError(f"acc_by_rate has duplicate rates after conversion to float: {keys}")
    base_key = _find_key(keys, float(baseline))
    rates = sorted(k for k in keys if k != base_key)
    return samples[base_key], [(rate, samples[rate]) for rate in rates]


def _corrected(rows: list[dict], rates: list[float], columns: tuple[str, ...]) -> pd.DataFrame:
    """Rows as a frame indexed by rate, with Bonferroni over the rows and the markers."""
    index = pd.Index(rates, name="rate", dtype=np.float64)
    if not rows:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in columns}, index=index)
    frame = pd.DataFrame(rows, index=index)
    frame["p_bonferroni"] = multipletests(frame["p"].to_numpy(), method="bonferroni")[1]
    frame["marker"] = [marker(p) for p in frame["p_bonferroni"]]
    return frame.loc[:, list(columns)]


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
        The sample of each test dropout rate at one statistical unit: one value per
        subject (the mean over its test masks; the paper's 19 subjects) or one per
        test mask (averaged over subjects). Must contain ``baseline``.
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
    y, others = _split_samples(acc_by_rate, baseline)
    rows = []
    for _, x in others:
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
    return _corrected(rows, [rate for rate, _ in others], COMPARISON_COLUMNS)


def _one_paired_test(x: np.ndarray, y: np.ndarray) -> tuple[float, float, str]:
    """scipy's two-sided signed-rank statistic, p and the method, for ``x - y``."""
    differences = x - y  # (n,) rate minus baseline, per unit
    nonzero = differences[differences != 0]
    if nonzero.size == 0:
        # No unit changed: no evidence of a drop (scipy's normal path divides by 0).
        return 0.0, 1.0, METHOD_ALL_EQUAL
    untied = np.unique(np.abs(nonzero)).size == nonzero.size
    if untied and nonzero.size == differences.size and differences.size <= WILCOXON_EXACT_MAX_N:
        method, scipy_method = METHOD_EXACT, "exact"
    elif differences.size <= WILCOXON_PERMUTATION_MAX_N:
        # Zeros or ties make the exact table wrong; enumerating the signs is not.
        method, scipy_method = METHOD_PERMUTATION, PermutationMethod()
    else:
        method, scipy_method = METHOD_ASYMPTOTIC, "asymptotic"
    result = wilcoxon(x, y, zero_method="wilcox", alternative="two-sided", method=scipy_method)
    return float(result.statistic), float(result.pvalue), method


def compare_rates_paired(acc_by_rate: Mapping[float, object], baseline: float = 0.0) -> pd.DataFrame:
    """Two-sided Wilcoxon signed-rank test of each unit's change from the baseline.

    The samples are paired by position: value ``i`` of every rate belongs to the same
    unit (subject ``i``), so the test asks whether the per-subject drops are centred
    on zero, which removes the between-subject spread that the unpaired
    :func:`compare_rates` must fight.

    Parameters
    ----------
    acc_by_rate : mapping float -> array-like, each of shape (n_units,)
        One value per subject at each rate, subjects in the same order everywhere.
        Must contain ``baseline``.
    baseline : float, default 0.0

    Returns
    -------
    pandas.DataFrame
        One row per compared rate, index ``rate`` ascending, columns
        :data:`PAIRED_COLUMNS`:

        - ``n``: pairs; ``mean_drop``, ``median_drop``: of baseline - rate (positive
          when accuracy falls);
        - ``W``: scipy's two-sided statistic, the smaller of the rank sums of the
          positive and of the negative differences (zeros dropped, ``"wilcox"``);
        - ``p``, ``p_bonferroni`` (over the rows of this frame), ``marker``;
        - ``method``: ``"exact"`` with no zero and no tied difference and at most
          :data:`WILCOXON_EXACT_MAX_N` pairs; ``"permutation"`` (all 2**n sign
          assignments) with zeros or ties and at most
          :data:`WILCOXON_PERMUTATION_MAX_N` pairs; ``"asymptotic"`` otherwise;
          ``"all-equal"`` when no unit changed (p = 1).

    Raises
    ------
    ValueError
        If the baseline is missing, a sample is empty, not 1-D or not finite, or the
        samples differ in length (they cannot be paired).
    """
    y, others = _split_samples(acc_by_rate, baseline)
    rows = []
    for rate, x in others:
        if x.size != y.size:
            raise ValueError(
                f"acc_by_rate[{rate}] has {x.size} values and the baseline {y.size}: "
                "paired samples need one value per unit at every rate"
            )
        w_stat, p_value, method = _one_paired_test(x, y)
        drop = y - x  # (n,) positive where accuracy fell
        rows.append(
            {
                "n": int(x.size),
                "mean_drop": float(np.mean(drop)),
                "median_drop": float(np.median(drop)),
                "W": w_stat,
                "p": p_value,
                "method": method,
            }
        )
    return _corrected(rows, [rate for rate, _ in others], PAIRED_COLUMNS)


def _check_size(name: str, n: int) -> int:
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"{name} must be a whole number >= 1, got {n!r}")
    return int(n)


def mann_whitney_min_p(n_x: int, n_y: int, method: str = METHOD_EXACT) -> float:
    """Smallest two-sided Mann-Whitney p-value samples of these sizes can give.

    It is reached when every value of one sample lies above every value of the other
    (U = 0) and nothing ties. Exact: 2 of the C(n_x + n_y, n_x) equally likely rank
    splits are that extreme, so p = 2 / C(n_x + n_y, n_x). Asymptotic (normal
    approximation with continuity correction, as :func:`compare_rates` uses above
    :data:`EXACT_MAX_N`): p = 2 sf((n_x n_y / 2 - 1/2) / sigma), with
    sigma**2 = n_x n_y (n_x + n_y + 1) / 12.

    Parameters
    ----------
    n_x, n_y : int
        Sample sizes (>= 1).
    method : {"exact", "asymptotic"}

    Returns
    -------
    float
        In (0, 1], capped at 1, before any multiple-test correction.
    """
    n_x, n_y = _check_size("n_x", n_x), _check_size("n_y", n_y)
    if method == METHOD_EXACT:
        return min(1.0, 2.0 / math.comb(n_x + n_y, n_x))
    if method == METHOD_ASYMPTOTIC:
        sigma = math.sqrt(n_x * n_y * (n_x + n_y + 1) / 12.0)
        z = (n_x * n_y / 2.0 - 0.5) / sigma
        return min(1.0, 2.0 * float(norm.sf(z)))
    raise ValueError(f"method must be {METHOD_EXACT!r} or {METHOD_ASYMPTOTIC!r}, got {method!r}")


def wilcoxon_min_p(n: int, method: str = METHOD_EXACT) -> float:
    """Smallest two-sided signed-rank p-value ``n`` pairs can give.

    Reached when every unit changes in the same direction. Exact (and the
    permutation method, which enumerates the same 2**n sign assignments): 2 of the
    2**n are that extreme, p = 2 / 2**n. Asymptotic (no continuity correction, as
    scipy's default): p = 2 sf(sqrt(3 n (n + 1) / (2 (2 n + 1)))).

    Returns
    -------
    float
        In (0, 1], before any multiple-test correction.
    """
    n = _check_size("n", n)
    if method in (METHOD_EXACT, METHOD_PERMUTATION):
        return min(1.0, 2.0 / 2.0**n)
    if method == METHOD_ASYMPTOTIC:
        # (n(n+1)/2 - n(n+1)/4) / sqrt(n(n+1)(2n+1)/24), simplified.
        z = math.sqrt(3.0 * n * (n + 1) / (2.0 * (2.0 * n + 1)))
        return min(1.0, 2.0 * float(norm.sf(z)))
    raise ValueError(
        f"method must be {METHOD_EXACT!r}, {METHOD_PERMUTATION!r} or {METHOD_ASYMPTOTIC!r}, got {method!r}"
    )


def min_p(test: str, n_x: int, n_y: int | None = None) -> tuple[float, str]:
    """Smallest p-value (before correction) of ``test`` as this module runs it, and its method.

    The method is the one :func:`compare_rates` / :func:`compare_rates_paired` pick for
    untied samples of these sizes: for Mann-Whitney exact when the smaller sample has
    at most :data:`EXACT_MAX_N` values, else asymptotic; for the signed-rank test
    exact up to :data:`WILCOXON_EXACT_MAX_N` pairs.

    Parameters
    ----------
    test : {"mann-whitney", "wilcoxon"}
    n_x : int
        Size of the compared rate's sample (pairs, for the signed-rank test).
    n_y : int, optional
        Size of the baseline sample (Mann-Whitney only; default ``n_x``).

    Returns
    -------
    (float, str)
        The p-value and the method name.
    """
    if test == TEST_MANN_WHITNEY:
        n_y = n_x if n_y is None else n_y
        method = METHOD_EXACT if min(n_x, n_y) <= EXACT_MAX_N else METHOD_ASYMPTOTIC
        return mann_whitney_min_p(n_x, n_y, method), method
    if test == TEST_WILCOXON:
        method = METHOD_EXACT if n_x <= WILCOXON_EXACT_MAX_N else METHOD_ASYMPTOTIC
        return wilcoxon_min_p(n_x, method), method
    raise ValueError(f"test must be one of {list(TESTS)}, got {test!r}")
