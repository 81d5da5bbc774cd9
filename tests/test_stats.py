"""robustemg.evaluation.stats: Mann-Whitney U and the signed-rank test against the baseline, Bonferroni,
markers, effect size, resolution; the grid files' ``stats`` section."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import mannwhitneyu, wilcoxon
from statsmodels.stats.multitest import multipletests

from robustemg.evaluation import stats
from robustemg.evaluation.stats import (
    COMPARISON_COLUMNS,
    PAIRED_COLUMNS,
    compare_rates,
    compare_rates_paired,
    mann_whitney_min_p,
    marker,
    min_p,
    rank_biserial,
    wilcoxon_min_p,
)
from robustemg.experiment.config import ConfigError, load_grid

REPO = Path(__file__).resolve().parents[1]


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


@pytest.mark.slow  # a fresh interpreter
def test_stats_does_not_import_the_report_package():
    # The tables import stats; stats importing them back would be a cycle.
    code = "import sys, robustemg.evaluation.stats; print(sorted(m for m in sys.modules if m.startswith('robustemg.')))"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "robustemg.report" not in loaded and "robustemg.evaluation.stats" in loaded
    assert not hasattr(stats, "accuracy_table")


def test_result_is_a_dataframe_with_float_rate_index():
    result = compare_rates({0: [0.9, 0.8, 0.85], 1: [0.1, 0.2, 0.15]}, baseline=0)
    assert isinstance(result, pd.DataFrame)
    assert result.index.dtype == np.float64
    assert math.isclose(result.index[0], 1.0)


# ------------------------------------------------------------------ the paired test


def _drops(n: int, seed: int, rate_means: dict[float, float]) -> dict[float, np.ndarray]:
    """Per-subject accuracies: a level per subject, a drop per rate, subject noise."""
    rng = np.random.default_rng(seed)
    level = rng.uniform(0.5, 0.9, size=n)
    samples = {0.0: level}
    for rate, drop in rate_means.items():
        samples[rate] = level - drop + rng.normal(0.0, 0.02, size=n)
    return samples


@pytest.mark.parametrize(("n", "method"), [(6, "exact"), (19, "exact"), (60, "asymptotic")])
def test_paired_test_matches_scipy_wilcoxon_and_statsmodels(n, method):
    samples = _drops(n, seed=n, rate_means={0.1: 0.005, 0.25: 0.02, 0.5: 0.1})
    result = compare_rates_paired(samples)
    assert list(result.columns) == list(PAIRED_COLUMNS)
    rates = [0.1, 0.25, 0.5]
    assert list(result.index) == rates
    expected = [wilcoxon(samples[r], samples[0.0], alternative="two-sided", method=method) for r in rates]
    np.testing.assert_allclose(result["W"], [e.statistic for e in expected])
    np.testing.assert_allclose(result["p"], [e.pvalue for e in expected], rtol=1e-12)
    p_bonf = multipletests([e.pvalue for e in expected], method="bonferroni")[1]
    np.testing.assert_allclose(result["p_bonferroni"], p_bonf, rtol=1e-12)
    assert list(result["marker"]) == [marker(q) for q in p_bonf]
    assert set(result["method"]) == {method}
    np.testing.assert_allclose(result["mean_drop"], [np.mean(samples[0.0] - samples[r]) for r in rates])
    np.testing.assert_allclose(result["median_drop"], [np.median(samples[0.0] - samples[r]) for r in rates])


def test_paired_test_with_zero_or_tied_differences_enumerates_the_signs():
    base = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    # One subject unchanged (a zero difference), two drops that tie.
    samples = {0.0: base, 0.5: base - np.array([0.0, 0.02, 0.02, 0.05, 0.1])}
    row = compare_rates_paired(samples).loc[0.5]
    assert row["method"] == "permutation"
    # By hand: zeros dropped, ranks of |d| = 0.02, 0.02, 0.05, 0.1 are 1.5, 1.5, 3, 4, all
    # negative; of the 2**4 sign assignments only "all negative" and "all positive"
    # are as extreme, so p = 2/16.
    assert row["p"] == pytest.approx(2 / 16)
    assert row["p"] == pytest.approx(wilcoxon(samples[0.5], base).pvalue)
    assert row["W"] == 0.0


def test_paired_test_without_change_gives_p_one_and_rejects_unpaired_samples():
    same = {0.0: [0.5, 0.6, 0.7], 0.1: [0.5, 0.6, 0.7]}
    row = compare_rates_paired(same).loc[0.1]
    assert (row["p"], row["method"], row["marker"]) == (1.0, "all-equal", "ns")
    with pytest.raises(ValueError, match="paired samples need one value per unit"):
        compare_rates_paired({0.0: [0.5, 0.6, 0.7], 0.1: [0.5, 0.6]})


# ------------------------------------------------------------------------ resolution


@pytest.mark.parametrize(
    ("n", "n_splits"),
    # C(2n, n) by hand: 6!/(3!3!) = 20; 12!/(6!6!) = 924; 20!/(10!10!) = 184756;
    # 38!/(19!19!) = 35345263800.
    [(3, 20), (6, 924), (10, 184_756), (19, 35_345_263_800)],
)
def test_mann_whitney_resolution_is_two_over_the_number_of_rank_splits(n, n_splits):
    assert mann_whitney_min_p(n, n) == pytest.approx(2 / n_splits, rel=1e-12)
    # The exact test reaches it: one sample entirely above the other.
    x, y = np.arange(n, dtype=float), np.arange(n, 2 * n, dtype=float)
    assert mannwhitneyu(x, y, method="exact").pvalue == pytest.approx(2 / n_splits, rel=1e-9)


@pytest.mark.parametrize("n", [3, 6, 10, 19])
def test_min_p_is_what_compare_rates_gives_for_separated_samples(n):
    x, y = np.arange(n, dtype=float), np.arange(n, 2 * n, dtype=float)
    floor, method = min_p("mann-whitney", n)
    row = compare_rates({0.0: y, 0.5: x}).loc[0.5]
    assert row["method"] == method == ("exact" if n <= stats.EXACT_MAX_N else "asymptotic")
    assert row["p"] == pytest.approx(floor, rel=1e-12)
    # Above 8 per side the normal approximation is used, and it cannot reach the exact bound.
    assert (floor > mann_whitney_min_p(n, n)) == (n > stats.EXACT_MAX_N)
    paired_floor, paired_method = min_p("wilcoxon", n)
    drops = y - 0.01 * np.arange(1, n + 1)  # every subject drops, no two drops alike
    paired = compare_rates_paired({0.0: y, 0.5: drops}).loc[0.5]
    assert paired_method == paired["method"] == "exact"
    assert paired["p"] == pytest.approx(paired_floor, rel=1e-12)
    assert paired_floor == pytest.approx(2 / 2**n)


def test_asymptotic_floors_match_scipy():
    x, y = np.arange(30, dtype=float), np.arange(30, 60, dtype=float)
    assert mann_whitney_min_p(30, 30, "asymptotic") == pytest.approx(
        mannwhitneyu(x, y, method="asymptotic").pvalue, rel=1e-10
    )
    assert wilcoxon_min_p(60, "asymptotic") == pytest.approx(
        wilcoxon(np.arange(1, 61, dtype=float), np.zeros(60), method="asymptotic").pvalue, rel=1e-10
    )
    with pytest.raises(ValueError, match="n_x must be a whole number"):
        mann_whitney_min_p(0, 3)
    with pytest.raises(ValueError, match="test must be one of"):
        min_p("t-test", 3)


# ------------------------------------------------------------------------ grid files


def _grid_file(tmp_path: Path, subjects: str, stats_section: str = "") -> Path:
    path = tmp_path / "g.yaml"
    path.write_text(
        "name: g\ngrid: {model: [cnn3d], augmentation: ['0'], subject: " + subjects + "}\n" + stats_section
    )
    return path


def test_grid_files_default_the_unit_by_the_number_of_subjects(tmp_path):
    assert load_grid(_grid_file(tmp_path, "[1]")).stats.unit == "mask"
    many = load_grid(_grid_file(tmp_path, "[1, 2, 3]"))
    assert (many.stats.unit, many.stats.unit_from_file) == ("subject", False)
    chosen = load_grid(_grid_file(tmp_path, "[1, 2, 3]", "stats: {unit: mask}\n"))
    assert (chosen.stats.unit, chosen.stats.unit_from_file) == ("mask", True)
    # The unit is not part of the runs' configs: changing it keeps finished runs valid.
    assert many.run_config(many.runs[0]) == chosen.run_config(chosen.runs[0])


def test_grid_files_refuse_the_subject_unit_with_one_subject(tmp_path):
    with pytest.raises(ConfigError, match=r"'stats.unit' = 'subject' needs at least 2 subjects.*'grid.subject' has 1"):
        load_grid(_grid_file(tmp_path, "[4]", "stats: {unit: subject}\n"))
    with pytest.raises(ConfigError, match=r"'stats.unit' = 'window': expected one of \['subject', 'mask'\]"):
        load_grid(_grid_file(tmp_path, "[1, 2]", "stats: {unit: window}\n"))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['stats.units'\]"):
        load_grid(_grid_file(tmp_path, "[1, 2]", "stats: {units: mask}\n"))


def test_shipped_grid_files_state_their_unit(monkeypatch, tmp_path):
    monkeypatch.setenv("ROBUSTEMG_DATA", str(tmp_path))
    units = {name: load_grid(REPO / "params" / f"{name}.yaml").stats for name in ("paper", "demo", "smoke3")}
    assert units["paper"].unit == "subject" and units["paper"].unit_from_file
    assert units["demo"].unit == "mask" and units["demo"].unit_from_file
    assert units["smoke3"].unit == "subject" and len(load_grid(REPO / "params" / "smoke3.yaml").axes["subject"]) == 3
