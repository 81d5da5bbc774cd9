"""robustemg.report: the paper's tables, exports and plots from a hand-built per-mask frame."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure
from matplotlib.patches import Circle, PathPatch, Rectangle
from scipy.stats import mannwhitneyu, wilcoxon
from statsmodels.stats.multitest import multipletests

from robustemg.data import Segments
from robustemg.evaluation.stats import marker
from robustemg.report import paper, plots, significance, tables

SUBJECTS = ["s10", "s2", "s1"]


@pytest.fixture(autouse=True)
def _close_figures():
    # The plots make pyplot figures (so that notebooks show them); do not pile them up.
    yield
    plt.close("all")

# Scrambled on purpose: the tables must put them in the paper's order.
AUGMENTATIONS = ["combined", "0.5", "0"]
RATES = [0.0, 0.25, 0.5]
N_MASKS = 4
BASE = {"0": 0.9, "0.5": 0.8, "combined": 0.85}
SLOPE = {"0": 1.2, "0.5": 0.4, "combined": 0.2}


def _accuracy(aug: str, subject_index: int, rate: float, mask: int) -> float:
    # Masks differ only when something is dropped (at 0% all masks are empty).
    spread = 0.01 * mask if rate > 0 else 0.0
    # Uneven subject offsets (0, 0.01, 0.04): a median over subjects would differ from the mean.
    return BASE[aug] - SLOPE[aug] * rate + spread + 0.01 * subject_index**2


def _per_mask(model: str = "cnn3d", n_masks: int = N_MASKS) -> pd.DataFrame:
    rows = []
    for aug in AUGMENTATIONS:
        for i, subject in enumerate(SUBJECTS):
            for rate in RATES:
                for mask in range(n_masks):
                    rows.append((model, aug, subject, rate, mask, _accuracy(aug, i, rate, mask), 50))
    return pd.DataFrame(rows, columns=list(tables.PER_MASK_COLUMNS))


def _subject_mean(aug: str, rate: float, mask: int) -> float:
    values = [_accuracy(aug, i, rate, mask) for i in range(len(SUBJECTS))]
    return sum(values) / len(values)


def _cell(aug: str, rate: float) -> float:
    values = [_subject_mean(aug, rate, m) for m in range(N_MASKS)]
    return sum(values) / len(values)


ROW_LABELS = ["0% Augmentation", "50% Augmentation", "Combined"]
COLUMN_LABELS = ["0%", "25%", "50%"]
ORDERED = ["0", "0.5", "combined"]


# ------------------------------------------------------------------------ labels


def test_labels_and_order():
    assert tables.augmentation_key(0) == "0"
    assert tables.augmentation_key("0.10") == "0.1"
    assert tables.augmentation_key(0.25) == "0.25"
    assert tables.augmentation_key("Combined") == "combined"
    assert tables.augmentation_label("0.1") == "10% Augmentation"
    assert tables.augmentation_label("combined") == "Combined"
    assert tables.augmentation_label("online") == "Online"
    assert tables.rate_label(0.1) == "10%"
    assert tables.rate_label(0.75) == "75%"
    order = tables.augmentation_order(["online", "combined", "0.75", 0, "0.1", "0.25", 0.5])
    assert order == ["0", "0.1", "0.25", "0.5", "0.75", "combined", "online"]


# ------------------------------------------------------------------------ tables


def test_accuracy_table_values_labels_and_shape():
    table = tables.accuracy_table(_per_mask(), "cnn3d")
    assert table.shape == (3, 3)
    assert list(table.index) == ROW_LABELS
    assert list(table.columns) == COLUMN_LABELS
    for label, aug in zip(ROW_LABELS, ORDERED, strict=True):
        for column, rate in zip(COLUMN_LABELS, RATES, strict=True):
            assert table.loc[label, column] == pytest.approx(_cell(aug, rate))


def test_tables_survive_a_csv_round_trip():
    # Read back from CSV: augmentation "0"/"0.5" become numbers, subjects stay text here
    # but would be ints for numeric ids.
    frame = _per_mask().assign(subject=lambda f: f["subject"].str.lstrip("s").astype(int))
    buffer = io.StringIO()
    frame.to_csv(buffer, index=False)
    buffer.seek(0)
    reread = pd.read_csv(buffer)
    pd.testing.assert_frame_equal(
        tables.accuracy_table(reread, "cnn3d"), tables.accuracy_table(_per_mask(), "cnn3d")
    )


def test_subject_average_and_rate_samples_at_the_mask_unit():
    averaged = tables.subject_average(_per_mask(), "cnn3d")
    assert set(averaged["n_subjects"]) == {3}
    samples = tables.rate_samples(_per_mask(), "cnn3d", "combined", unit="mask")
    assert list(samples) == RATES
    for rate in RATES:
        np.testing.assert_allclose(
            samples[rate], [_subject_mean("combined", rate, m) for m in range(N_MASKS)]
        )


def test_rate_samples_at_the_subject_unit_are_per_subject_means_in_natural_order():
    samples = tables.rate_samples(_per_mask(), "cnn3d", "combined")  # 3 subjects: subject by default
    explicit = tables.rate_samples(_per_mask(), "cnn3d", "combined", unit="subject")
    assert list(explicit) == list(samples)
    for rate in samples:
        np.testing.assert_array_equal(samples[rate], explicit[rate])
    # Natural order s1, s2, s10 = indices 2, 1, 0 of SUBJECTS.
    for rate in RATES:
        expected = [np.mean([_accuracy("combined", i, rate, m) for m in range(N_MASKS)]) for i in (2, 1, 0)]
        np.testing.assert_allclose(samples[rate], expected)
    means = tables.subject_means(_per_mask(), "cnn3d")
    assert set(means["n_masks"]) == {N_MASKS}
    assert list(means["subject"][:3]) == ["s1", "s2", "s10"]


def test_unit_defaults_and_refusals():
    one = _per_mask()[lambda f: f["subject"] == "s1"]
    assert tables.resolve_unit(_per_mask(), "cnn3d", None) == "subject"
    assert tables.resolve_unit(one, "cnn3d", None) == "mask"
    with pytest.raises(ValueError, match="unit 'subject' needs at least 2 subjects, but per_mask has 1"):
        tables.significance_table(one, "cnn3d", unit="subject")
    with pytest.raises(ValueError, match="unit must be one of"):
        tables.significance_table(_per_mask(), "cnn3d", unit="window")
    with pytest.raises(ValueError, match="needs unit 'subject'"):
        tables.significance_table(_per_mask(), "cnn3d", unit="mask", test="wilcoxon")
    with pytest.raises(ValueError, match="lack some subjects"):
        tables.subject_means(_per_mask()[lambda f: ~((f["subject"] == "s2") & (f["rate"] == 0.5))])


def test_significance_table_matches_scipy_and_statsmodels():
    table = tables.significance_table(_per_mask(), "cnn3d", unit="mask")
    assert table.attrs == {"unit": "mask", "test": "mann-whitney"}
    assert table.shape == (3, 3)
    assert list(table.index) == ROW_LABELS
    assert list(table.columns) == COLUMN_LABELS
    assert list(table["0%"]) == ["-"] * 3
    details = tables.comparison_table(_per_mask(), "cnn3d", unit="mask")
    assert details.shape == (3 * 2, 9)
    for label, aug in zip(ROW_LABELS, ORDERED, strict=True):
        base = [_subject_mean(aug, 0.0, m) for m in range(N_MASKS)]
        p = [
            mannwhitneyu([_subject_mean(aug, r, m) for m in range(N_MASKS)], base, method="asymptotic").pvalue
            for r in RATES[1:]
        ]
        p_bonf = multipletests(p, method="bonferroni")[1]
        assert list(table.loc[label, ["25%", "50%"]]) == [marker(q) for q in p_bonf]
        np.testing.assert_allclose(details.loc[label, "p_bonferroni"], p_bonf)


def test_significance_table_of_a_30_mask_collapse_is_all_stars():
    # 30 masks, one subject: a clear collapse must reach "****" after Bonferroni.
    rng = np.random.default_rng(0)
    rows = [("cnn3d", "0", "s1", 0.0, m, 0.9, 10) for m in range(30)]
    rows += [("cnn3d", "0", "s1", 0.5, m, float(rng.uniform(0.1, 0.3)), 10) for m in range(30)]
    frame = pd.DataFrame(rows, columns=list(tables.PER_MASK_COLUMNS))
    table = tables.significance_table(frame, "cnn3d")
    assert table.loc["0% Augmentation", "50%"] == "****"


# ------------------------------------------------------------- the statistical unit


def _hand_table() -> pd.DataFrame:
    """3 subjects x 2 rates (0%, 50%) x 30 masks, one model and augmentation, by hand."""
    rng = np.random.default_rng(11)
    rows = []
    for subject, level in (("s1", 0.9), ("s2", 0.7), ("s3", 0.8)):
        for mask in range(30):
            rows.append(("cnn3d", "combined", subject, 0.0, mask, level, 20))
            rows.append(("cnn3d", "combined", subject, 0.5, mask, float(level - rng.uniform(0.0, 0.2)), 20))
    return pd.DataFrame(rows, columns=list(tables.PER_MASK_COLUMNS))


def test_subject_unit_tests_per_subject_means_against_scipy():
    frame = _hand_table()
    # The per-subject samples by a loop over the rows.
    means = {}
    for subject in ("s1", "s2", "s3"):
        for rate in (0.0, 0.5):
            picked = [a for s, r, a in zip(frame["subject"], frame["rate"], frame["accuracy"], strict=True) if s == subject and r == rate]
            assert len(picked) == 30
            means[subject, rate] = sum(picked) / len(picked)
    base = [means[s, 0.0] for s in ("s1", "s2", "s3")]
    drop = [means[s, 0.5] for s in ("s1", "s2", "s3")]
    samples = tables.rate_samples(frame, "cnn3d", "combined", unit="subject")
    np.testing.assert_allclose(samples[0.0], base)
    np.testing.assert_allclose(samples[0.5], drop)

    details = tables.comparison_table(frame, "cnn3d", unit="subject")
    assert details.attrs["unit"] == "subject"
    row = details.loc[("Combined", 0.5)]
    unpaired = mannwhitneyu(drop, base, alternative="two-sided", method="exact")
    assert (row["U"], row["n"], row["method"]) == (unpaired.statistic, 3, "exact")
    assert row["p"] == pytest.approx(unpaired.pvalue, rel=1e-12)
    paired = wilcoxon(drop, base, alternative="two-sided")
    assert row["wilcoxon_W"] == paired.statistic
    assert row["wilcoxon_p"] == pytest.approx(paired.pvalue, rel=1e-12)
    assert row["wilcoxon_p"] == pytest.approx(2 / 2**3)  # all three subjects dropped
    assert row["wilcoxon_mean_drop"] == pytest.approx(np.mean(np.array(base) - np.array(drop)))
    # One compared rate: Bonferroni leaves p as it is.
    assert row["wilcoxon_p_bonferroni"] == row["wilcoxon_p"]
    assert tables.significance_table(frame, "cnn3d", test="wilcoxon").loc["Combined", "50%"] == "ns"
    long = tables.paired_comparison_table(frame, "cnn3d")
    assert long.loc[("Combined", 0.5), "p"] == row["wilcoxon_p"]


def _level_and_drop(unit_of_noise: float = 0.002) -> pd.DataFrame:
    """8 subjects 0.1 apart in level; each rate 0.04 below 0%; small mask-to-mask noise."""
    rng = np.random.default_rng(5)
    rows = []
    for i in range(8):
        level = 0.25 + 0.1 * i
        for rate in (0.0, 0.1, 0.25, 0.5, 0.75):
            for mask in range(30):
                value = level if rate == 0.0 else level - 0.04 + rng.normal(0.0, unit_of_noise)
                rows.append(("capsnet3d", "combined", f"s{i + 1}", rate, mask, value, 100))
    return pd.DataFrame(rows, columns=list(tables.PER_MASK_COLUMNS))


def test_the_unit_decides_whether_a_small_drop_is_significant():
    frame = _level_and_drop()
    by_subject = tables.significance_table(frame, "capsnet3d", unit="subject")
    by_mask = tables.significance_table(frame, "capsnet3d", unit="mask")
    # Subjects spread by 0.7 in level: a 0.04 drop hides in that spread.
    assert list(by_subject.loc["Combined", ["10%", "25%", "50%", "75%"]]) == ["ns"] * 4
    # Against one 0% value repeated 30 times, every consistent drop is "****".
    assert list(by_mask.loc["Combined", ["10%", "25%", "50%", "75%"]]) == ["****"] * 4
    # The paired test sees that all 8 subjects dropped: 2/2^8 x 4 = 0.031, "*".
    by_pairs = tables.significance_table(frame, "capsnet3d", unit="subject", test="wilcoxon")
    assert list(by_pairs.loc["Combined", ["10%", "25%", "50%", "75%"]]) == ["*"] * 4


def test_significance_report_names_unit_and_test_and_explains_itself():
    frame = _level_and_drop()
    mask = significance.significance_report(frame, "capsnet3d", unit="mask")
    assert mask.caption == (
        "capsnet3d: significance against 0%, two-sided Mann-Whitney U, unit: test mask (each mask's "
        "accuracy averaged over 8 subjects; 30 masks per side), Bonferroni over 4 rates per row"
    )
    resolution, caveat = mask.notes
    assert resolution.startswith("Resolution: with 30 masks per side,")
    assert caveat.startswith("Caveat: 0% is one value repeated in every row")
    assert "any consistent drop is significant" in caveat
    subject = significance.significance_report(frame, "capsnet3d")
    assert subject.unit == "subject" and "unit: subject" in subject.caption
    assert "each subject's accuracy averaged over its 30 test masks; 8 subjects per side" in subject.caption
    (line,) = subject.notes  # subjects differ at 0%: no caveat
    assert line == (
        "Resolution: with 8 subjects per side, the smallest two-sided Mann-Whitney p is 2/C(16, 8) = "
        "0.000155 (exact test); after Bonferroni over 4 rates the smallest attainable p is 0.000622, so "
        "the strongest reachable marker is *** (for samples without ties)."
    )
    paired = significance.significance_report(frame, "capsnet3d", test="wilcoxon")
    assert "Wilcoxon signed-rank" in paired.caption
    assert paired.notes[0].startswith("Resolution: with 8 paired subjects, the smallest two-sided signed-rank p is 2/2^8 = 0.00781")
    text = subject.to_markdown()
    assert text.startswith("**capsnet3d: significance against 0%")
    assert "| Combined | - | ns | ns | ns | ns |" in text and text.rstrip().endswith("(for samples without ties).")


def test_constant_side_note_names_the_cause_at_each_unit():
    assert significance.constant_side_note([], n_rows=2) is None
    mask = significance.constant_side_note([("Combined", 0.0)], n_rows=2, unit="mask")
    assert mask == (
        "Caveat: 0% is one value repeated in Combined (every test mask at 0% is the empty mask): any "
        "consistent drop is significant, however small, so these markers say how consistent the drop "
        "is across masks, not how large it is."
    )
    subject = significance.constant_side_note([("Combined", 0.0), ("Combined", 0.5)], n_rows=1, unit="subject")
    assert "0% is one value repeated in every row (every subject has the same accuracy)" in subject
    assert subject.endswith("also in: Combined at 50%.")


@pytest.mark.parametrize(
    ("n", "marker_text"),
    [(3, "0.1 (exact test); after Bonferroni over 4 rates the smallest attainable p is 0.4, so the strongest reachable marker is ns"),
     (19, "is 1.48e-07 with the normal approximation used above 8 values per side (the exact bound 2/C(38, 19) is 5.66e-11)")],
)
def test_resolution_note_for_few_and_many_subjects(n, marker_text):
    assert marker_text in significance.resolution_note("mann-whitney", n, n, 4)


def test_paper_significance_comparison_shows_both_units_beside_the_paper():
    frame = _level_and_drop()
    table = significance.paper_significance_comparison(frame, "capsnet3d")
    assert list(table.columns[:3]) == [("0%", "paper"), ("0%", "subject"), ("0%", "mask")]
    row = table.loc["Combined"]
    assert (row[("25%", "paper")], row[("25%", "subject")], row[("25%", "mask")]) == ("ns", "ns", "****")
    # Paper rows we have no runs for keep the paper's markers and empty cells for ours.
    assert table.loc["0% Augmentation", ("10%", "paper")] == "****"
    assert table.loc["0% Augmentation", ("10%", "subject")] == ""
    one = frame[frame["subject"] == "s1"]
    assert {source for _, source in significance.paper_significance_comparison(one, "capsnet3d").columns} == {"paper", "mask"}


def test_incomplete_duplicated_or_invalid_results_are_rejected():
    frame = _per_mask()
    with pytest.raises(ValueError, match="incomplete"):
        tables.accuracy_table(frame.iloc[1:], "cnn3d")
    with pytest.raises(ValueError, match="sharing"):
        tables.accuracy_table(pd.concat([frame, frame.iloc[:1]]), "cnn3d")
    with pytest.raises(ValueError, match="lacks columns"):
        tables.accuracy_table(frame.drop(columns="mask"), "cnn3d")
    with pytest.raises(ValueError, match=r"finite and in \[0, 1\]"):
        tables.accuracy_table(frame.assign(accuracy=frame["accuracy"] + 1.0), "cnn3d")
    with pytest.raises(ValueError, match="model 'capsnet3d' not in per_mask"):
        tables.accuracy_table(frame, "capsnet3d")
    with pytest.raises(ValueError, match="augmentation '0.1' not in per_mask"):
        tables.rate_samples(frame, "cnn3d", "0.1")


def test_bootstrap_means_equal_a_loop_over_explicit_resamples():
    values = np.array([[0.1, 0.5, 0.9, 0.3], [0.2, 0.2, 0.4, 0.8]])
    fast = tables.bootstrap_means(values, 50, np.random.default_rng(7))
    # Same draws, turned into explicit resamples one replicate at a time.
    counts = np.random.default_rng(7).multinomial(4, np.full(4, 0.25), size=50)
    slow = np.array([[np.repeat(row, c).mean() for c in counts] for row in values])
    np.testing.assert_allclose(fast, slow)


def test_bootstrap_ci_is_the_percentile_interval_of_explicit_resamples():
    n_boot, seed = 400, 3
    ci = tables.bootstrap_ci_table(_per_mask(), "cnn3d", n_boot=n_boot, seed=seed, level=0.9, unit="mask")
    assert ci.attrs["unit"] == "mask"
    # Every cell has 4 masks, so all share one set of draws from default_rng(seed).
    counts = np.random.default_rng(seed).multinomial(N_MASKS, np.full(N_MASKS, 1 / N_MASKS), size=n_boot)
    for label, aug in zip(ROW_LABELS, ORDERED, strict=True):
        for column, rate in zip(COLUMN_LABELS, RATES, strict=True):
            sample = np.array([_subject_mean(aug, rate, m) for m in range(N_MASKS)])
            replicates = [np.repeat(sample, c).mean() for c in counts]
            low, high = np.quantile(replicates, [0.05, 0.95])
            assert ci.loc[label, (column, "low")] == pytest.approx(low)
            assert ci.loc[label, (column, "high")] == pytest.approx(high)


def test_bootstrap_ci_at_the_subject_unit_resamples_subjects():
    n_boot, seed = 300, 4
    ci = tables.bootstrap_ci_table(_per_mask(), "cnn3d", n_boot=n_boot, seed=seed, level=0.9)
    assert ci.attrs["unit"] == "subject"
    n = len(SUBJECTS)
    counts = np.random.default_rng(seed).multinomial(n, np.full(n, 1 / n), size=n_boot)
    for label, aug in zip(ROW_LABELS, ORDERED, strict=True):
        for column, rate in zip(COLUMN_LABELS, RATES, strict=True):
            # Subjects in natural order (s1, s2, s10), each its mean over masks.
            sample = np.array([np.mean([_accuracy(aug, i, rate, m) for m in range(N_MASKS)]) for i in (2, 1, 0)])
            replicates = [np.repeat(sample, c).mean() for c in counts]
            low, high = np.quantile(replicates, [0.05, 0.95])
            assert ci.loc[label, (column, "low")] == pytest.approx(low)
            assert ci.loc[label, (column, "high")] == pytest.approx(high)
    # Subjects differ at 0% too: unlike the mask unit, the 0% interval has a width.
    assert (ci[("0%", "high")] - ci[("0%", "low")] > 0.005).all()


def test_bootstrap_ci_contains_the_mean_and_shrinks_with_more_masks():
    ci = tables.bootstrap_ci_table(_per_mask(), "cnn3d", n_boot=500, seed=1, unit="mask")
    table = tables.accuracy_table(_per_mask(), "cnn3d")
    assert list(ci.index) == ROW_LABELS
    assert list(ci.columns.get_level_values(0).unique()) == COLUMN_LABELS
    for column in COLUMN_LABELS:
        np.testing.assert_allclose(ci[(column, "mean")], table[column])
        assert (ci[(column, "low")] <= ci[(column, "mean")]).all()
        assert (ci[(column, "mean")] <= ci[(column, "high")]).all()
    # At 0% every mask has the same accuracy: no mask variation at all.
    np.testing.assert_allclose(ci[("0%", "low")], ci[("0%", "high")])
    assert (ci[("50%", "high")] > ci[("50%", "low")]).all()

    def width(n_masks):
        rng = np.random.default_rng(5)
        rows = [
            ("cnn3d", "0", "s1", rate, m, 0.9 if rate == 0 else float(rng.uniform(0.2, 0.6)), 10)
            for rate in (0.0, 0.5)
            for m in range(n_masks)
        ]
        frame = pd.DataFrame(rows, columns=list(tables.PER_MASK_COLUMNS))
        cell = tables.bootstrap_ci_table(frame, "cnn3d", n_boot=1000, seed=0).iloc[0]
        return cell[("50%", "high")] - cell[("50%", "low")]

    assert width(300) < 0.5 * width(30)
    with pytest.raises(ValueError, match="level"):
        tables.bootstrap_ci_table(_per_mask(), "cnn3d", level=1.0)


def test_format_ci_table():
    ci = tables.bootstrap_ci_table(_per_mask(), "cnn3d", n_boot=200, seed=0)
    text = tables.format_ci_table(ci, digits=2)
    low, mean, high = (ci.loc["Combined", ("25%", s)] for s in ("low", "mean", "high"))
    assert text.loc["Combined", "25%"] == f"{mean:.2f} [{low:.2f}, {high:.2f}]"


def test_per_subject_table_in_natural_order():
    table = tables.per_subject_table(_per_mask(), "cnn3d", "0.5")
    assert list(table.index) == ["s1", "s2", "s10"]
    assert list(table.columns) == COLUMN_LABELS
    for subject in SUBJECTS:
        i = SUBJECTS.index(subject)
        for column, rate in zip(COLUMN_LABELS, RATES, strict=True):
            expected = sum(_accuracy("0.5", i, rate, m) for m in range(N_MASKS)) / N_MASKS
            assert table.loc[subject, column] == pytest.approx(expected)


# ------------------------------------------------------------------------- paper


def test_paper_tables_transcribed():
    cnn, caps = paper.paper_accuracy("cnn3d"), paper.paper_accuracy("capsnet3d")
    assert cnn.shape == caps.shape == (6, 5)
    # Spot checks against Tables I and III as printed.
    assert cnn.loc["0% Augmentation", "10%"] == 0.423
    assert cnn.loc["Combined", "75%"] == 0.307
    assert caps.loc["Combined", "50%"] == 0.730
    assert caps.loc["50% Augmentation", "25%"] == 0.805
    sig_cnn, sig_caps = paper.paper_significance("cnn3d"), paper.paper_significance("capsnet3d")
    assert sig_cnn.loc["10% Augmentation", "10%"] == "*"
    assert sig_cnn.loc["Combined", "50%"] == "***"
    assert sig_caps.loc["Combined", "25%"] == "ns"
    assert sig_caps.loc["10% Augmentation", "10%"] == "***"
    for sig in (sig_cnn, sig_caps):
        assert set(sig["0%"]) == {"-"}
        assert set(sig.drop(columns="0%").to_numpy().ravel()) <= {"ns", "*", "**", "***", "****"}
    with pytest.raises(ValueError, match="model must be one of"):
        paper.paper_accuracy("mlp")
    # A fresh copy each time: editing one does not change the next.
    cnn.iloc[0, 0] = 0.0
    assert paper.paper_accuracy("cnn3d").iloc[0, 0] == 0.794


def test_paper_labels_are_the_ones_our_tables_produce():
    rows = [
        ("capsnet3d", aug, "s1", rate, 0, 0.5, 10)
        for aug in ("0", "0.1", "0.25", "0.5", "0.75", "combined")
        for rate in (0.0, 0.1, 0.25, 0.5, 0.75)
    ]
    ours = tables.accuracy_table(pd.DataFrame(rows, columns=list(tables.PER_MASK_COLUMNS)), "capsnet3d")
    theirs = paper.paper_accuracy("capsnet3d")
    assert list(ours.index) == list(theirs.index)
    assert list(ours.columns) == list(theirs.columns)


def test_paper_comparison_side_by_side():
    ours = tables.accuracy_table(_per_mask(), "cnn3d")
    ours.loc["Online"] = [0.5, 0.4, 0.3]
    table = tables.paper_comparison(ours, "cnn3d")
    theirs = paper.paper_accuracy("cnn3d")
    # Our rows first, then the paper's rows we lack; all the paper's rates.
    assert list(table.index) == ROW_LABELS + ["Online", "10% Augmentation", "25% Augmentation", "75% Augmentation"]
    assert list(table.columns.get_level_values(0).unique()) == COLUMN_LABELS + ["10%", "75%"]
    assert list(table.columns.get_level_values(1)[:3]) == ["ours", "paper", "difference"]
    cell = table.loc["Combined"]
    assert cell[("25%", "ours")] == pytest.approx(_cell("combined", 0.25))
    assert cell[("25%", "paper")] == theirs.loc["Combined", "25%"]
    assert cell[("25%", "difference")] == pytest.approx(_cell("combined", 0.25) - 0.698)
    assert np.isnan(table.loc["Online", ("25%", "paper")])
    assert np.isnan(table.loc["10% Augmentation", ("0%", "ours")])
    assert table.loc["10% Augmentation", ("0%", "paper")] == 0.787


# ------------------------------------------------------------------------ export


def test_to_markdown_cells_and_escaping():
    sig = tables.significance_table(_per_mask(), "cnn3d")
    sig.loc["Combined", "50%"] = "****"
    text = tables.to_markdown(sig)
    lines = text.splitlines()
    assert len(lines) == 2 + 3
    assert lines[0] == "| augmentation | 0% | 25% | 50% |"
    assert lines[1] == "| :--- | ---: | ---: | ---: |"
    assert lines[-1].startswith("| Combined | - | ")
    assert lines[-1].endswith(" | \\*\\*\\*\\* |")
    acc = tables.accuracy_table(_per_mask(), "cnn3d")
    acc.iloc[0, 1] = np.nan
    acc_text = tables.to_markdown(acc, digits=2, na_rep="n/a")
    assert f"| 0% Augmentation | {_cell('0', 0.0):.2f} | n/a |" in acc_text
    piped = tables.to_markdown(pd.DataFrame({"a|b": ["x|y"]}, index=["r"]))
    assert "a\\|b" in piped and "x\\|y" in piped


def test_to_markdown_flattens_multiindex_columns():
    table = tables.paper_comparison(tables.accuracy_table(_per_mask(), "cnn3d"), "cnn3d")
    header = tables.to_markdown(table).splitlines()[0]
    assert header.startswith("| augmentation | 0% ours | 0% paper | 0% difference | 25% ours |")


def test_to_latex_and_to_html_contain_the_cells():
    acc = tables.accuracy_table(_per_mask(), "cnn3d")
    value = f"{_cell('combined', 0.25):.3f}"
    latex = tables.to_latex(acc, caption="Accuracy", label="tab:acc")
    assert "\\toprule" in latex and "0\\%" in latex and "50\\% Augmentation" in latex
    assert f"Combined & {_cell('combined', 0.0):.3f} & {value} &" in latex
    assert "\\caption{Accuracy}" in latex and "{lrrr}" in latex
    html = tables.to_html(acc)
    assert "<th>25%</th>" in html and f"<td>{value}</td>" in html
    assert "<th>Combined</th>" in html


# ------------------------------------------------------------------------- plots


def _two_models() -> pd.DataFrame:
    return pd.concat([_per_mask("cnn3d"), _per_mask("capsnet3d")], ignore_index=True)


def test_plot_accuracy_lines_one_line_and_band_per_augmentation():
    fig = plots.plot_accuracy_lines(_two_models(), "capsnet3d", n_boot=100)
    assert isinstance(fig, Figure)
    (ax,) = fig.axes
    assert "over subjects" in ax.get_ylabel()
    assert [line.get_label() for line in ax.lines] == ROW_LABELS
    assert len(ax.collections) == 3
    np.testing.assert_allclose(ax.lines[2].get_ydata(), [_cell("combined", r) for r in RATES])
    np.testing.assert_allclose(ax.lines[2].get_xdata(), [0.0, 25.0, 50.0])


def _box_quartiles(ax) -> list[tuple[float, float]]:
    # Each box patch spans the first to the third quartile of its values.
    boxes = [p for p in ax.patches if isinstance(p, PathPatch)]
    return [(float(p.get_path().vertices[:, 1].min()), float(p.get_path().vertices[:, 1].max())) for p in boxes]


@pytest.mark.parametrize(("unit", "test"), [("mask", "mann-whitney"), ("subject", "mann-whitney"), ("subject", "wilcoxon")])
def test_plot_rate_boxes_draws_the_units_values_and_the_tests_markers(unit, test):
    frame = _two_models()
    fig = plots.plot_rate_boxes(frame, "cnn3d", "combined", unit=unit, test=test)
    (ax,) = fig.axes
    assert sum(isinstance(p, PathPatch) for p in ax.patches) == len(RATES)
    expected = tables.significance_table(frame, "cnn3d", unit=unit, test=test).loc["Combined", ["25%", "50%"]]
    assert [t.get_text() for t in ax.texts] == list(expected)
    samples = tables.rate_samples(frame, "cnn3d", "combined", unit=unit)
    np.testing.assert_allclose(_box_quartiles(ax), [np.percentile(samples[r], [25, 75]) for r in RATES])
    assert f"unit {unit}" in ax.get_title()
    assert ("per subject" if unit == "subject" else "per test mask") in ax.get_ylabel()


def test_plot_dropout_masks_marks_the_dropped_electrodes():
    rng = np.random.default_rng(0)
    masks = {0.0: np.zeros((6, 6), bool), 0.5: rng.random((6, 6)) < 0.5, 0.75: rng.random((6, 6)) < 0.75}
    fig = plots.plot_dropout_masks(masks)
    assert len(fig.axes) == 3
    for ax, mask in zip(fig.axes, masks.values(), strict=True):
        circles = [p for p in ax.patches if isinstance(p, Circle)]
        assert len(circles) == 36
        red = [c for c in circles if c.get_facecolor()[:3] == matplotlib.colors.to_rgb(plots.DROPPED_COLOR)]
        assert len(red) == int(mask.sum())
    # Electrode (row 0, column 5) is drawn top right: x = column, y = size - 1 - row.
    one = np.zeros((6, 6), bool)
    one[0, 5] = True
    (ax,) = plots.plot_dropout_masks({0.1: one}).axes
    (red,) = [p for p in ax.patches if p.get_facecolor()[:3] == matplotlib.colors.to_rgb(plots.DROPPED_COLOR)]
    assert red.center == (5, 5)
    with pytest.raises(ValueError, match=r"must be a 2-D bool array \(rows, cols\)"):
        plots.plot_dropout_masks({0.1: np.zeros((2, 6, 6), bool)})


def test_plot_confusion_normalises_rows():
    cm = np.array([[3, 1, 0], [0, 0, 0], [2, 2, 4]])
    fig = plots.plot_confusion(cm, labels=["a", "b", "c"])
    assert len(fig.axes) == 2  # the matrix and its colour bar
    image = fig.axes[0].images[0].get_array()
    np.testing.assert_allclose(image, [[0.75, 0.25, 0.0], [0.0, 0.0, 0.0], [0.25, 0.25, 0.5]])
    assert "0.583" in fig.axes[0].get_title()  # (3 + 0 + 4) / 12
    with pytest.raises(ValueError, match="labels must have 3"):
        plots.plot_confusion(cm, labels=["a"])


def test_plot_training_curves_with_and_without_validation():
    history = pd.DataFrame(
        {"epoch": [1, 2, 3], "train_loss": [2.0, 1.0, 0.5], "train_acc": [0.2, 0.5, 0.8],
         "val_acc": [None, None, None], "lr": [1e-3, 1e-3, 5e-4]}
    )
    fig = plots.plot_training_curves(history)
    assert len(fig.axes) == 3
    assert [len(ax.lines) for ax in fig.axes] == [1, 1, 1]
    fig = plots.plot_training_curves(history.assign(val_acc=[0.1, 0.4, 0.6]))
    assert [len(ax.lines) for ax in fig.axes] == [1, 2, 1]
    with pytest.raises(ValueError, match="lacks columns"):
        plots.plot_training_curves(history.drop(columns="lr"))


def test_gesture_rms_matches_a_loop_and_heatmaps_draw_each_grid():
    rng = np.random.default_rng(1)
    emg = rng.normal(size=(5, 2, 12, 8, 8)).astype(np.float32)
    gesture = np.array([0, 2, 0, 1, 2])
    segments = Segments(emg=emg, gesture=gesture, repetition=np.arange(1, 6), fs=100.0, subject="t", context_samples=2)
    rms = plots.gesture_rms(segments)
    assert rms.shape == (3, 2, 8, 8)
    for g in range(3):
        chosen = [emg[i, :, 2:10].astype(np.float64) for i in range(5) if gesture[i] == g]
        expected = np.sqrt(np.mean(np.stack(chosen) ** 2, axis=(0, 2)))
        np.testing.assert_allclose(rms[g], expected, rtol=1e-6)
    fig = plots.plot_rms_heatmaps(rms, gestures=[0, 2])
    image_axes = [ax for ax in fig.axes if ax.images]
    assert len(image_axes) == 2 * 2 + 0  # 2 gestures x 2 grids
    assert len(fig.axes) == 5  # plus the colour bar
    assert image_axes[1].get_title() == "gesture 1, flexors"
    with pytest.raises(ValueError, match="gestures must be"):
        plots.plot_rms_heatmaps(rms, gestures=[3])


def test_plot_traces_one_line_per_channel_and_panel():
    rng = np.random.default_rng(2)
    fig = plots.plot_traces(rng.normal(size=(200, 3)), rng.normal(size=(150, 3)), 100.0)
    assert len(fig.axes) == 2
    assert [len(ax.lines) for ax in fig.axes] == [3, 3]
    assert fig.axes[1].lines[0].get_xdata()[-1] == pytest.approx(149 / 100.0)
    fig = plots.plot_traces(rng.normal(size=200), None, 100.0)
    assert len(fig.axes) == 1 and len(fig.axes[0].lines) == 1
    with pytest.raises(ValueError, match="same channels"):
        plots.plot_traces(rng.normal(size=(200, 3)), rng.normal(size=(200, 2)), 100.0)


def test_plot_traces_picks_electrodes_of_a_segment():
    rng = np.random.default_rng(3)
    segment = rng.normal(size=(2, 120, 8, 8))  # (n_grids, n_samples, 8, 8)
    fig = plots.plot_traces(segment, 2 * segment, 100.0, electrodes=[(0, 1, 2), (1, 7, 0)])
    raw_ax, filtered_ax = fig.axes
    spacing = 4.0 * max(segment[0, :, 1, 2].std(), segment[1, :, 7, 0].std())
    np.testing.assert_allclose(raw_ax.lines[0].get_ydata(), segment[0, :, 1, 2])
    np.testing.assert_allclose(raw_ax.lines[1].get_ydata(), segment[1, :, 7, 0] - spacing)
    assert [t.get_text() for t in raw_ax.get_yticklabels()] == ["extensors r1 c2", "flexors r7 c0"]
    assert len(plots.plot_traces(segment, None, 100.0).axes[0].lines) == 2  # (3, 3) of each grid
    with pytest.raises(ValueError, match="electrodes must be"):
        plots.plot_traces(segment, None, 100.0, electrodes=[(2, 0, 0)])


def test_plot_label_timeline_shades_the_transient_window_of_each_movement():
    fs = 10.0
    cls = np.zeros(100, dtype=int)
    cls[10:30] = 3
    cls[50:70] = 3  # the next repetition, after rest
    cls[80:95] = 7
    cue = np.roll(cls, -2)
    fig = plots.plot_label_timeline({"class": cue, "adjusted_class": cls}, fs, duration_s=1.2)
    (ax,) = fig.axes
    assert [line.get_label() for line in ax.lines] == ["class", "adjusted_class"]
    # Step lines hold the change points only, and reproduce the vector.
    line = ax.lines[1]
    np.testing.assert_array_equal(line.get_xdata(), np.array([0, 10, 30, 50, 70, 80, 95, 99]) / fs)
    spans = [p for p in ax.patches if isinstance(p, Rectangle)]
    assert len(spans) == 3
    starts = sorted(p.get_x() for p in spans)
    np.testing.assert_allclose(starts, [1.0, 5.0, 8.0])
    np.testing.assert_allclose([p.get_width() for p in spans], 1.2)  # round(1.2 * 10) samples
    zoomed = plots.plot_label_timeline(cls, fs, time_range_s=(4.0, 10.0)).axes[0]
    assert len([p for p in zoomed.patches if isinstance(p, Rectangle)]) == 2
    with pytest.raises(ValueError, match="equally long"):
        plots.plot_label_timeline({"a": cls, "b": cls[:50]}, fs)


def test_plot_shift_patches_one_panel_and_rectangle_per_offset():
    fig = plots.plot_shift_patches()
    assert len(fig.axes) == 9
    for ax in fig.axes:
        assert sum(isinstance(p, Rectangle) for p in ax.patches) == 1
    assert fig.axes[5].get_title() == "offset (1, 2)"
    assert len(plots.plot_shift_patches(8, 7).axes) == 4


def test_plots_draw_into_given_axes():
    fig = Figure()
    axes = fig.subplots(1, 3)
    assert plots.plot_dropout_masks({0.0: np.zeros((6, 6), bool), 0.1: np.eye(6, dtype=bool), 0.5: np.ones((6, 6), bool)}, ax=axes) is fig
    single = Figure().add_subplot()
    assert plots.plot_rate_boxes(_per_mask(), "cnn3d", "0", ax=single) is single.figure
    with pytest.raises(ValueError, match="ax must hold 3 Axes"):
        plots.plot_training_curves(pd.DataFrame({"epoch": [1], "train_loss": [1.0], "train_acc": [0.1], "lr": [1e-3]}), ax=axes[:2])


def test_mask_and_shift_figures_take_rectangular_patches():
    mask = np.zeros((14, 4), dtype=bool)
    mask[[0, 5], [0, 3]] = True
    fig = plots.plot_dropout_masks({0.1: mask})
    assert len(fig.axes[0].patches) == 56 and "2 dropped" in fig.axes[0].get_title()
    fig = plots.plot_shift_patches((16, 4), (14, 4))  # rows shift by +/-1, the 4 columns do not
    assert [a.get_title() for a in fig.axes] == ["offset (0, 0)", "offset (1, 0)", "offset (2, 0)"]
    assert plots.plot_rms_heatmaps(np.ones((2, 1, 16, 4))).axes[0].get_title() == "gesture 1, grid 1"


def test_a_summary_section_shows_its_items_in_order_and_closes_each_figure(monkeypatch, capsys):
    import IPython.display
    import matplotlib.pyplot as plt

    from robustemg.report.summary_sections import Shown

    shown_items = []
    monkeypatch.setattr(IPython.display, "display", lambda value: shown_items.append(value))
    fig = plt.figure()
    frame = pd.DataFrame({"a": [1]})
    shown = Shown()
    shown.markdown("### heading")
    shown.text("printed line")
    shown.table(frame)
    shown.figure(fig)
    shown._ipython_display_()
    assert [type(v).__name__ for v in shown_items] == ["Markdown", "DataFrame", "Figure"]
    assert shown_items[0].data == "### heading" and shown_items[2] is fig
    assert capsys.readouterr().out == "printed line\n"
    assert fig.number not in plt.get_fignums()  # closed: the inline backend will not show it again
    assert "### heading" in str(shown) and "printed line" in str(shown)
