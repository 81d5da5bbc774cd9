"""robustemg.stats: Mann-Whitney U against the baseline, Bonferroni, markers, effect size."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import mannwhitneyu
from statsmodels.stats.multitest import multipletests

from robustemg.stats import COMPARISON_COLUMNS, compare_rates, marker, rank_biserial


@pytest.mark.parametrize(
    ("p", "expected"),
    [
        (1.0, "ns"),
        (0.2, "ns"),
        (0.05, "ns"),
        (np.nextafter(0.05, 0.0), "*"),
        (0.01, "*"),
        (np.nextafter(0.01, 0.0), "**"),
        (0.001, "**"),
        (np.nextafter(0.001, 0.0), "***"),
        (0.0001, "***"),
        (np.nextafter(0.0001, 0.0), "****"),
        (0.0, "****"),
    ],
)
def test_marker_bands_and_boundaries(p, expected):
    assert marker(p) == expected


@pytest.mark.parametrize("p", [-0.01, 1.01, float("nan")])
def test_marker_rejects_non_probabilities(p):
    with pytest.raises(ValueError, match="p must be a probability"):
        marker(p)


def test_rank_biserial_by_hand():
    x, y = [1.0, 2.0, 3.0], [2.0, 4.0]
    # Pairs (x, y): 1<2, 1<4, 2=2, 2<4, 3>2, 3<4 -> 1 greater, 1 tie, 4 smaller.
    u_by_hand = 1 + 0.5
    r_by_hand = 1 / 6 - 4 / 6
    assert mannwhitneyu(x, y).statistic == u_by_hand
    assert rank_biserial(u_by_hand, 3, 2) == pytest.approx(r_by_hand)
    row = compare_rates({0.0: y, 0.5: x}).loc[0.5]
    assert row["U"] == u_by_hand
    assert row["rank_biserial"] == pytest.approx(r_by_hand)


def _expected_rows(samples: dict[float, np.ndarray], baseline: float, method: str):
    """The frame's numbers computed directly with scipy and statsmodels."""
    y = samples[baseline]
    rates = sorted(r for r in samples if r != baseline)
    u = [mannwhitneyu(samples[r], y, alternative="two-sided", method=method).statistic for r in rates]
    p = [mannwhitneyu(samples[r], y, alternative="two-sided", method=method).pvalue for r in rates]
    p_bonf = multipletests(p, method="bonferroni")[1]
    return rates, np.array(u), np.array(p), p_bonf


def test_compare_rates_with_ties_and_constant_baseline_matches_scipy_statsmodels():
    rng = np.random.default_rng(3)
    # At 0% every test mask is the empty mask: 30 copies of one accuracy.
    baseline = np.full(30, 0.8)
    samples = {0.0: baseline}
    for rate, centre in [(0.1, 0.79), (0.25, 0.7), (0.5, 0.5), (0.75, 0.3)]:
        # Rounded to 2 decimals so that values tie, also with the baseline's 0.8.
        samples[rate] = np.round(rng.normal(centre, 0.03, size=30), 2)
    assert np.any(samples[0.1] == 0.8)
    result = compare_rates(samples)
    rates, u, p, p_bonf = _expected_rows(samples, 0.0, "asymptotic")

    assert list(result.columns) == list(COMPARISON_COLUMNS)
    assert list(result.index) == rates
    assert result.index.name == "rate"
    np.testing.assert_allclose(result["U"], u)
    np.testing.assert_allclose(result["p"], p, rtol=1e-12)
    np.testing.assert_allclose(result["p_bonferroni"], p_bonf, rtol=1e-12)
    assert list(result["marker"]) == [marker(q) for q in p_bonf]
    assert set(result["method"]) == {"asymptotic"}
    assert list(result["n"]) == [30] * 4
    np.testing.assert_allclose(result["mean"], [samples[r].mean() for r in rates])
    np.testing.assert_allclose(result["median"], [np.median(samples[r]) for r in rates])
    np.testing.assert_allclose(result["rank_biserial"], 2 * u / 900 - 1)
    # Bonferroni over 4 comparisons, capped at 1.
    np.testing.assert_allclose(result["p_bonferroni"], np.minimum(4 * p, 1.0), rtol=1e-12)
    # The collapse at 75% is certain: every value is below the baseline.
    assert result.loc[0.75, "rank_biserial"] == -1.0
    assert result.loc[0.75, "marker"] == "****"


def test_small_samples_without_ties_use_the_exact_distribution():
    samples = {0.0: [0.9, 0.85, 0.88, 0.91, 0.87], 0.25: [0.8, 0.86, 0.7, 0.75, 0.89]}
    result = compare_rates(samples)
    expected = mannwhitneyu(samples[0.25], samples[0.0], alternative="two-sided", method="exact")
    assert result.loc[0.25, "method"] == "exact"
    assert result.loc[0.25, "p"] == pytest.approx(expected.pvalue, rel=1e-12)
    assert result.loc[0.25, "U"] == expected.statistic


def test_small_samples_with_ties_use_the_tie_corrected_approximation():
    samples = {0.0: [0.9, 0.85, 0.88, 0.9, 0.87], 0.25: [0.8, 0.85, 0.7, 0.75, 0.89]}
    result = compare_rates(samples)
    expected = mannwhitneyu(samples[0.25], samples[0.0], alternative="two-sided", method="asymptotic")
    assert result.loc[0.25, "method"] == "asymptotic"
    assert result.loc[0.25, "p"] == pytest.approx(expected.pvalue, rel=1e-12)


def test_all_equal_samples_give_p_one_and_enter_bonferroni():
    samples = {0.0: np.full(30, 0.5), 0.1: np.full(30, 0.5), 0.5: np.linspace(0.1, 0.4, 30)}
    result = compare_rates(samples)
    row = result.loc[0.1]
    assert row["method"] == "all-equal"
    assert row["p"] == 1.0
    assert row["U"] == 30 * 30 / 2
    assert row["rank_biserial"] == 0.0
    assert row["marker"] == "ns"
    p_other = mannwhitneyu(samples[0.5], samples[0.0], method="asymptotic").pvalue
    np.testing.assert_allclose(
        result["p_bonferroni"], multipletests([1.0, p_other], method="bonferroni")[1]
    )


def test_baseline_is_found_up_to_float_rounding_and_can_be_another_rate():
    samples = {0.1 + 1e-12: [0.5, 0.6, 0.7], 0.25: [0.2, 0.3, 0.4], 0.0: [0.8, 0.9, 0.95]}
    result = compare_rates(samples, baseline=0.1)
    assert list(result.index) == [0.0, 0.25]


def test_only_the_baseline_gives_an_empty_frame():
    result = compare_rates({0.0: [0.5, 0.6]})
    assert len(result) == 0
    assert list(result.columns) == list(COMPARISON_COLUMNS)


@pytest.mark.parametrize(
    ("samples", "message"),
    [
        ({0.1: [0.5]}, "baseline rate 0.0 is not among"),
        ({0.0: [0.5], 0.1: []}, "non-empty 1-D"),
        ({0.0: [[0.5, 0.4]], 0.1: [0.5]}, "non-empty 1-D"),
        ({0.0: [0.5, float("nan")], 0.1: [0.5]}, "NaN or infinite"),
    ],
)
def test_bad_input_is_rejected(samples, message):
    with pytest.raises(ValueError, match=message):
        compare_rates(samples)


def test_rank_biserial_rejects_empty_samples():
    with pytest.raises(ValueError, match="n_x and n_y"):
        rank_biserial(0.0, 0, 3)


def test_result_is_a_dataframe_with_float_rate_index():
    result = compare_rates({0: [0.9, 0.8, 0.85], 1: [0.1, 0.2, 0.15]}, baseline=0)
    assert isinstance(result, pd.DataFrame)
    assert result.index.dtype == np.float64
    assert math.isclose(result.index[0], 1.0)
