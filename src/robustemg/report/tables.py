"""The paper's Tables I-IV (and a few beyond) from a tidy table of per-mask accuracies.

Input everywhere is ``per_mask``: one row per (model, augmentation, subject, test
rate, test mask) with columns ``model`` (``"cnn3d"``/``"capsnet3d"``),
``augmentation`` (``"0"``, ``"0.1"``, ``"0.25"``, ``"0.5"``, ``"0.75"``,
``"combined"``, ``"online"``, ...), ``subject``, ``rate`` (0.0 ... 0.75), ``mask``
(0..29), ``accuracy`` and ``n_windows``. Values read back from CSV (``augmentation``
0 or 0.1 as numbers, ``subject`` as int) are normalised by :func:`check_per_mask`.

A table cell is the mean over subjects and test masks (every subject weighted
equally). The significance tests, box plots and bootstrap intervals work on one
statistical unit (``unit``, :data:`robustemg.evaluation.stats.UNITS`):

- ``"subject"`` (the paper's, the default with 2 or more subjects): one value per
  subject, the mean over its test masks at that rate (:func:`subject_means`); the 0%
  sample is each subject's 0% accuracy, and subjects pair across rates;
- ``"mask"`` (single-subject grids): one value per test mask averaged over subjects
  (:func:`subject_average`). At 0% every mask is the empty mask, so that sample is
  one value repeated.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable

import numpy as np
import pandas as pd

from robustemg.evaluation.stats import (
    COMPARISON_COLUMNS,
    PAIRED_COLUMNS,
    TEST_MANN_WHITNEY,
    TEST_WILCOXON,
    TESTS,
    UNIT_MASK,
    UNIT_SUBJECT,
    UNITS,
    compare_rates,
    compare_rates_paired,
)
from robustemg.report.paper import paper_accuracy

__all__ = [
    "PER_MASK_COLUMNS",
    "WILCOXON_PREFIX",
    "BASELINE_MARK",
    "augmentation_key",
    "augmentation_label",
    "augmentation_order",
    "rate_label",
    "check_per_mask",
    "resolve_unit",
    "subject_average",
    "subject_means",
    "unit_values",
    "rate_samples",
    "accuracy_table",
    "comparison_table",
    "paired_comparison_table",
    "significance_table",
    "bootstrap_means",
    "bootstrap_ci_table",
    "format_ci_table",
    "per_subject_table",
    "model_comparison_table",
    "paper_comparison",
    "to_markdown",
    "to_latex",
    "to_html",
]

#: Columns a per-mask results table must have.
PER_MASK_COLUMNS = ("model", "augmentation", "subject", "rate", "mask", "accuracy", "n_windows")
#: Cell of the significance table at the baseline rate (nothing is compared there).
BASELINE_MARK = "-"
#: Prefix of the signed-rank columns :func:`comparison_table` adds at the subject unit.
WILCOXON_PREFIX = "wilcoxon_"
# Rates are keys: rounding makes 0.1 read back from CSV equal to 0.1 computed.
_RATE_DECIMALS = 9


# --------------------------------------------------------------------------- labels


def augmentation_key(value: object) -> str:
    """Canonical string of an augmentation setting.

    Numbers and numeric strings become the shortest float text (``0`` and ``"0.0"``
    -> ``"0"``, ``0.10`` -> ``"0.1"``) so that values read back from CSV match;
    other settings are lower-cased (``"Combined"`` -> ``"combined"``).
    """
    text = str(value).strip()
    try:
        return f"{float(text):g}"
    except ValueError:
        if not text:
            raise ValueError("augmentation must be a rate or a name, got an empty string") from None
        return text.lower()


def _numeric(key: str) -> float | None:
    try:
        return float(key)
    except ValueError:
        return None


def augmentation_label(value: object) -> str:
    """Row label as in the paper: ``"0.1"`` -> ``"10% Augmentation"``, ``"combined"`` -> ``"Combined"``."""
    key = augmentation_key(value)
    rate = _numeric(key)
    if rate is not None:
        return f"{rate * 100:g}% Augmentation"
    return key.capitalize()


def augmentation_order(values: Iterable[object]) -> list[str]:
    """Canonical keys in table order: rates ascending, then ``"combined"``, then the rest sorted."""
    keys = {augmentation_key(v) for v in values}
    rates = sorted((k for k in keys if _numeric(k) is not None), key=float)
    named = sorted(k for k in keys if _numeric(k) is None and k != "combined")
    return rates + (["combined"] if "combined" in keys else []) + named


def rate_label(rate: float) -> str:
    """Column label of a test dropout rate: ``0.1`` -> ``"10%"``."""
    return f"{round(float(rate) * 100, 6):g}%"


def _subject_sort_key(subject: str) -> list:
    # Natural order: "s2" before "s10", numbers before text within a position.
    return [(0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", subject)]


# ------------------------------------------------------------------ the per-mask frame


def check_per_mask(per_mask: pd.DataFrame) -> pd.DataFrame:
    """Validated copy of a per-mask results table with canonical dtypes.

    Parameters
    ----------
    per_mask : pandas.DataFrame
        Columns :data:`PER_MASK_COLUMNS` (extra columns are kept).

    Returns
    -------
    pandas.DataFrame
        ``model``, ``augmentation`` (via :func:`augmentation_key`), ``subject`` as
        str; ``rate`` float rounded to 9 decimals; ``mask`` int64; ``accuracy``
        float64.

    Raises
    ------
    ValueError
        If a column is missing, the table is empty, an accuracy is not finite or
        outside [0, 1], or a (model, augmentation, subject, rate, mask) occurs twice
        (two runs of one subject would be averaged with double weight).
    """
    missing = [c for c in PER_MASK_COLUMNS if c not in per_mask.columns]
    if missing:
        raise ValueError(
            f"per_mask lacks columns {missing}; expected {list(PER_MASK_COLUMNS)}, "
            f"got {list(per_mask.columns)}"
        )
    if len(per_mask) == 0:
        raise ValueError("per_mask has no rows")
    frame = per_mask.copy()
    frame["model"] = frame["model"].astype(str)
    frame["augmentation"] = [augmentation_key(v) for v in frame["augmentation"]]
    frame["subject"] = frame["subject"].astype(str)
    frame["rate"] = frame["rate"].astype(np.float64).round(_RATE_DECIMALS)
    frame["mask"] = frame["mask"].astype(np.int64)
    frame["accuracy"] = frame["accuracy"].astype(np.float64)
    accuracy = frame["accuracy"].to_numpy()
    bad = ~(np.isfinite(accuracy) & (accuracy >= 0.0) & (accuracy <= 1.0))
    if bad.any():
        raise ValueError(
            f"per_mask accuracy must be finite and in [0, 1]; {int(bad.sum())} rows are not, "
            f"e.g. {frame.loc[bad, list(PER_MASK_COLUMNS)].head(3).to_dict('records')}"
        )
    keys = ["model", "augmentation", "subject", "rate", "mask"]
    duplicated = frame.duplicated(keys, keep=False)
    if duplicated.any():
        raise ValueError(
            f"per_mask has {int(duplicated.sum())} rows sharing (model, augmentation, subject, "
            f"rate, mask), e.g. {frame.loc[duplicated, keys].head(3).to_dict('records')}"
        )
    return frame


def _select_model(frame: pd.DataFrame, model: str) -> pd.DataFrame:
    selected = frame[frame["model"] == model]
    if selected.empty:
        raise ValueError(f"model {model!r} not in per_mask; models: {sorted(frame['model'].unique())}")
    return selected


def subject_average(per_mask: pd.DataFrame, model: str | None = None) -> pd.DataFrame:
    """Accuracy of each test mask averaged over subjects (the sample of the ``"mask"`` unit).

    Parameters
    ----------
    per_mask : pandas.DataFrame
        See the module docstring.
    model : str, optional
        Keep only this model.

    Returns
    -------
    pandas.DataFrame
        Columns ``model``, ``augmentation``, ``rate``, ``mask``, ``accuracy`` (mean
        over subjects, each subject weighted equally whatever its window count, as in
        the paper) and ``n_subjects``; sorted by those keys.

    Raises
    ------
    ValueError
        If, within one (model, augmentation), some (rate, mask) lacks a subject that
        others have: averages over different subjects are not comparable.
    """
    frame = check_per_mask(per_mask)
    if model is not None:
        frame = _select_model(frame, model)
    keys = ["model", "augmentation", "rate", "mask"]
    averaged = (
        frame.groupby(keys, sort=True)
        .agg(accuracy=("accuracy", "mean"), n_subjects=("subject", "nunique"))
        .reset_index()
    )
    expected = frame.groupby(["model", "augmentation"])["subject"].nunique().rename("expected")
    merged = averaged.join(expected, on=["model", "augmentation"])
    incomplete = merged[merged["n_subjects"] != merged["expected"]]
    if not incomplete.empty:
        raise ValueError(
            f"per_mask is incomplete: {len(incomplete)} (model, augmentation, rate, mask) cells "
            f"lack some subjects of their (model, augmentation), e.g. "
            f"{incomplete[keys + ['n_subjects', 'expected']].head(3).to_dict('records')}"
        )
    return averaged


def resolve_unit(per_mask: pd.DataFrame, model: str | None, unit: str | None) -> str:
    """The statistical unit to use: ``unit`` checked, or the default for the data.

    Parameters
    ----------
    per_mask : pandas.DataFrame
    model : str, optional
        Count the subjects of this model only.
    unit : {"subject", "mask"} or None
        None: ``"subject"`` when there are 2 or more subjects, else ``"mask"``.

    Raises
    ------
    ValueError
        For an unknown unit, or ``"subject"`` with fewer than 2 subjects (one value
        per side cannot show a difference).
    """
    frame = check_per_mask(per_mask)
    if model is not None:
        frame = _select_model(frame, model)
    n_subjects = frame["subject"].nunique()
    if unit is None:
        return UNIT_SUBJECT if n_subjects >= 2 else UNIT_MASK
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {list(UNITS)}, got {unit!r}")
    if unit == UNIT_SUBJECT and n_subjects < 2:
        raise ValueError(
            f"unit 'subject' needs at least 2 subjects, but per_mask has {n_subjects}"
            + (f" for model {model!r}" if model is not None else "")
            + "; use unit 'mask'"
        )
    return unit


def subject_means(per_mask: pd.DataFrame, model: str | None = None) -> pd.DataFrame:
    """Accuracy of each subject at each rate, averaged over its test masks.

    The sample of the ``"subject"`` unit: at 0% it is each subject's 0% accuracy
    (all its masks are the empty mask).

    Returns
    -------
    pandas.DataFrame
        Columns ``model``, ``augmentation``, ``subject``, ``rate``, ``accuracy``
        (mean over masks) and ``n_masks``; sorted by model, augmentation, rate, then
        subject in natural order ("s2" before "s10"), the order that pairs subjects
        across rates.

    Raises
    ------
    ValueError
        If, within one (model, augmentation), a rate lacks a subject that another
        rate has: its subjects could not be paired.
    """
    frame = check_per_mask(per_mask)
    if model is not None:
        frame = _select_model(frame, model)
    means = (
        frame.groupby(["model", "augmentation", "subject", "rate"], sort=False)
        .agg(accuracy=("accuracy", "mean"), n_masks=("mask", "nunique"))
        .reset_index()
    )
    counts = means.groupby(["model", "augmentation", "rate"])["subject"].nunique().rename("n")
    expected = means.groupby(["model", "augmentation"])["subject"].nunique().rename("expected")
    check = counts.reset_index().join(expected, on=["model", "augmentation"])
    incomplete = check[check["n"] != check["expected"]]
    if not incomplete.empty:
        raise ValueError(
            f"per_mask is incomplete: {len(incomplete)} (model, augmentation, rate) cells lack "
            f"some subjects of their (model, augmentation), e.g. "
            f"{incomplete.head(3).to_dict('records')}"
        )
    order = {s: i for i, s in enumerate(sorted(means["subject"].unique(), key=_subject_sort_key))}
    means = means.assign(_order=means["subject"].map(order))
    means = means.sort_values(["model", "augmentation", "rate", "_order"]).drop(columns="_order")
    return means.reset_index(drop=True)


def unit_values(per_mask: pd.DataFrame, model: str, unit: str | None = None) -> pd.DataFrame:
    """The values the tests, boxes and bootstrap intervals use, for one model.

    Returns
    -------
    pandas.DataFrame
        Columns ``augmentation``, ``rate``, ``item`` (the subject at the subject
        unit, the mask index at the mask unit) and ``accuracy``; within each
        (augmentation, rate) the items are in the same order (subjects in natural
        order, masks ascending). ``attrs["unit"]`` holds the unit used.
    """
    unit = resolve_unit(per_mask, model, unit)
    if unit == UNIT_SUBJECT:
        values = subject_means(per_mask, model).rename(columns={"subject": "item"})
    else:
        values = subject_average(per_mask, model).rename(columns={"mask": "item"})
    values = values.loc[:, ["augmentation", "rate", "item", "accuracy"]].reset_index(drop=True)
    values.attrs["unit"] = unit
    return values


def _by_rate(rows: pd.DataFrame) -> dict[float, np.ndarray]:
    """rate -> accuracies (float64, shape (n_items,)) of one augmentation, items in order."""
    return {float(rate): group["accuracy"].to_numpy() for rate, group in rows.groupby("rate", sort=True)}


def rate_samples(
    per_mask: pd.DataFrame, model: str, augmentation: object, unit: str | None = None
) -> dict[float, np.ndarray]:
    """The sample of each rate for one (model, augmentation) at one statistical unit.

    Parameters
    ----------
    unit : {"subject", "mask"} or None
        See :func:`resolve_unit`.

    Returns
    -------
    dict float -> ndarray of float64, shape (n_items,)
        Rates ascending; values one per subject (natural order, the same at every
        rate) or one per test mask (mask order). The input of
        :func:`robustemg.evaluation.stats.compare_rates` and
        :func:`robustemg.evaluation.stats.compare_rates_paired`.
    """
    values = unit_values(per_mask, model, unit)
    key = augmentation_key(augmentation)
    rows = values[values["augmentation"] == key]
    if rows.empty:
        raise ValueError(
            f"augmentation {augmentation!r} not in per_mask for model {model!r}; "
            f"augmentations: {augmentation_order(values['augmentation'])}"
        )
    return _by_rate(rows)


def _cells(averaged: pd.DataFrame, values: str = "accuracy", aggfunc: str = "mean") -> pd.DataFrame:
    """Pivot (augmentation x rate) in table order with the paper's labels."""
    table = averaged.pivot_table(index="augmentation", columns="rate", values=values, aggfunc=aggfunc)
    return _label(table)


def _label(table: pd.DataFrame) -> pd.DataFrame:
    """Reorder rows (augmentation keys) and columns (rates) and give them the paper's labels."""
    table = table.loc[augmentation_order(table.index), sorted(table.columns)]
    table.index = pd.Index([augmentation_label(k) for k in table.index], name="augmentation")
    table.columns = pd.Index([rate_label(r) for r in table.columns], name="test dropout rate")
    return table


# ------------------------------------------------------------------------- the tables


def accuracy_table(per_mask: pd.DataFrame, model: str) -> pd.DataFrame:
    """Tables I and III: mean over masks of the subject-averaged accuracy.

    With every subject tested on the same masks this is also the mean over subjects
    of :func:`subject_means`, so it is the same at either statistical unit.

    Returns
    -------
    pandas.DataFrame, shape (n_augmentations, n_rates)
        Rows "0% Augmentation", ..., "Combined" (then other settings), columns
        "0%", "10%", ...; float. A cell with no results is NaN.
    """
    return _cells(subject_average(per_mask, model))


def _check_test(test: str, unit: str) -> None:
    if test not in TESTS:
        raise ValueError(f"test must be one of {list(TESTS)}, got {test!r}")
    if test == TEST_WILCOXON and unit != UNIT_SUBJECT:
        raise ValueError(
            f"the paired signed-rank test needs unit 'subject' (subjects pair across rates), got unit {unit!r}"
        )


def _comparisons(
    values: pd.DataFrame, model: str, baseline: float, test: str
) -> list[tuple[str, pd.DataFrame]]:
    """One test per augmentation of a :func:`unit_values` frame, in table order."""
    compare = compare_rates_paired if test == TEST_WILCOXON else compare_rates
    results = []
    for key in augmentation_order(values["augmentation"]):
        samples = _by_rate(values[values["augmentation"] == key])
        try:
            results.append((key, compare(samples, baseline=baseline)))
        except ValueError as error:
            raise ValueError(f"model {model!r}, augmentation {key!r}: {error}") from error
    return results


def _long_form(results: list[tuple[str, pd.DataFrame]], columns: tuple[str, ...]) -> pd.DataFrame:
    parts = []
    for key, result in results:
        result.index = pd.MultiIndex.from_arrays(
            [[augmentation_label(key)] * len(result), result.index],
            names=["augmentation", "rate"],
        )
        parts.append(result)
    return pd.concat(parts).loc[:, list(columns)]


def comparison_table(
    per_mask: pd.DataFrame, model: str, baseline: float = 0.0, unit: str | None = None
) -> pd.DataFrame:
    """Every comparison behind the significance tables, in long form.

    Parameters
    ----------
    unit : {"subject", "mask"} or None
        See :func:`resolve_unit`; stored in ``attrs["unit"]``.

    Returns
    -------
    pandas.DataFrame
        Index (augmentation label, rate), columns
        :data:`robustemg.evaluation.stats.COMPARISON_COLUMNS` (the Mann-Whitney test); at the
        subject unit also the paired signed-rank test's own columns, each
        :data:`robustemg.evaluation.stats.PAIRED_COLUMNS` name but ``n`` prefixed with
        ``"wilcoxon_"`` (``wilcoxon_p_bonferroni``, ``wilcoxon_marker``, ...). One row
        per augmentation and compared rate, Bonferroni within each augmentation (the
        paper's 4 tests per row).
    """
    values = unit_values(per_mask, model, unit)
    unit = values.attrs["unit"]
    table = _long_form(_comparisons(values, model, baseline, TEST_MANN_WHITNEY), COMPARISON_COLUMNS)
    if unit == UNIT_SUBJECT:
        paired = _long_form(_comparisons(values, model, baseline, TEST_WILCOXON), PAIRED_COLUMNS)
        paired = paired.drop(columns="n").add_prefix(WILCOXON_PREFIX)
        table = table.join(paired)
    table.attrs["unit"] = unit
    return table


def paired_comparison_table(per_mask: pd.DataFrame, model: str, baseline: float = 0.0) -> pd.DataFrame:
    """The paired signed-rank test of each subject's drop, in long form (subject unit).

    Returns
    -------
    pandas.DataFrame
        Index (augmentation label, rate), columns :data:`robustemg.evaluation.stats.PAIRED_COLUMNS`.

    Raises
    ------
    ValueError
        With fewer than 2 subjects.
    """
    values = unit_values(per_mask, model, UNIT_SUBJECT)
    table = _long_form(_comparisons(values, model, baseline, TEST_WILCOXON), PAIRED_COLUMNS)
    table.attrs["unit"] = UNIT_SUBJECT
    return table


def significance_table(
    per_mask: pd.DataFrame,
    model: str,
    baseline: float = 0.0,
    unit: str | None = None,
    test: str = TEST_MANN_WHITNEY,
) -> pd.DataFrame:
    """Tables II and IV: Bonferroni-corrected markers of each rate against 0%.

    Parameters
    ----------
    unit : {"subject", "mask"} or None
        See :func:`resolve_unit`.
    test : {"mann-whitney", "wilcoxon"}
        The paper's unpaired Mann-Whitney U, or the paired signed-rank test (subject
        unit only).

    Returns
    -------
    pandas.DataFrame, shape (n_augmentations, n_rates)
        Same labels as :func:`accuracy_table`; str cells: ``"-"`` at the baseline
        rate, else :func:`robustemg.evaluation.stats.marker` of the corrected p-value; ``""``
        for a rate an augmentation has no results at. ``attrs`` holds ``unit`` and
        ``test``.
    """
    values = unit_values(per_mask, model, unit)
    unit = values.attrs["unit"]
    _check_test(test, unit)
    rates = sorted(values["rate"].unique())
    table = pd.DataFrame("", index=augmentation_order(values["augmentation"]), columns=rates, dtype=object)
    base = [r for r in rates if math.isclose(r, baseline, rel_tol=0.0, abs_tol=1e-9)]
    for key, result in _comparisons(values, model, baseline, test):
        table.loc[key, base] = BASELINE_MARK
        for rate, mark in result["marker"].items():
            table.loc[key, rate] = mark
    table = _label(table)
    table.attrs.update(unit=unit, test=test)
    return table


def bootstrap_means(values: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """Bootstrap replicates of the mean of each row, resampling columns with replacement.

    A resample of ``n`` values is a multinomial count vector over the ``n`` indices;
    drawing those counts and taking one matrix product gives every replicate of every
    row at once, in memory (n_boot, n) instead of (n_rows, n_boot, n).

    Parameters
    ----------
    values : ndarray, shape (n_rows, n)
        One sample per row (for the tables: a cell's values at one unit).
    n_boot : int
        Number of replicates.
    rng : numpy.random.Generator
        Source of the resamples; the same resamples are used for every row.

    Returns
    -------
    ndarray of float64, shape (n_rows, n_boot)
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] == 0:
        raise ValueError(f"values must have shape (n_rows, n) with n >= 1, got {values.shape}")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    n = values.shape[1]
    counts = rng.multinomial(n, np.full(n, 1.0 / n), size=n_boot)  # (n_boot, n)
    return values @ counts.T / n  # (n_rows, n) @ (n, n_boot) -> (n_rows, n_boot)


def bootstrap_ci_table(
    per_mask: pd.DataFrame,
    model: str,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
    unit: str | None = None,
) -> pd.DataFrame:
    """Percentile bootstrap interval of each accuracy-table cell, resampling one unit.

    At the subject unit each cell's sample is its subjects' mean accuracies and the
    interval covers the variation between subjects; cells of one model share the
    resampled subjects, so a resample keeps each subject's values at every rate
    together. At the mask unit the sample is the subject-averaged accuracy of each
    test mask and the interval covers only which masks were drawn: at 0% every mask
    is the empty mask, so the interval has zero width there.

    Parameters
    ----------
    per_mask : pandas.DataFrame
    model : str
    n_boot : int, default 2000
        Bootstrap replicates per cell.
    seed : int, default 0
        Seed of ``numpy.random.default_rng``; cells with the same number of values
        share the resamples (drawn once per sample size, ascending).
    level : float, default 0.95
        Coverage of the interval, in (0, 1).
    unit : {"subject", "mask"} or None
        See :func:`resolve_unit`; stored in ``attrs["unit"]``.

    Returns
    -------
    pandas.DataFrame
        Rows as :func:`accuracy_table`; columns MultiIndex (rate label, stat) with
        stat ``"mean"`` (equal to the accuracy table), ``"low"``, ``"high"``.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    values = unit_values(per_mask, model, unit)
    cells = [
        (aug, rate, group["accuracy"].to_numpy())
        for (aug, rate), group in values.groupby(["augmentation", "rate"], sort=True)
    ]
    rng = np.random.default_rng(seed)
    alpha = 1.0 - level
    records = []
    for n in sorted({len(sample) for _, _, sample in cells}):
        group = [cell for cell in cells if len(cell[2]) == n]
        stacked = np.stack([sample for _, _, sample in group])  # (n_cells, n)
        replicates = bootstrap_means(stacked, n_boot, rng)  # (n_cells, n_boot)
        low, high = np.quantile(replicates, [alpha / 2, 1 - alpha / 2], axis=1)
        for i, (aug, rate, sample) in enumerate(group):
            records.append((aug, rate, float(sample.mean()), float(low[i]), float(high[i])))
    long = pd.DataFrame(records, columns=["augmentation", "rate", "mean", "low", "high"])
    parts = {stat: _label(long.pivot(index="augmentation", columns="rate", values=stat)) for stat in ("mean", "low", "high")}
    table = pd.concat(parts, axis=1)  # columns (stat, rate label)
    table = table.swaplevel(axis=1)
    order = [(rate, stat) for rate in parts["mean"].columns for stat in ("mean", "low", "high")]
    table = table.loc[:, order]
    table.columns = pd.MultiIndex.from_tuples(order, names=["test dropout rate", "stat"])
    table.attrs["unit"] = values.attrs["unit"]
    return table


def format_ci_table(ci: pd.DataFrame, digits: int = 3) -> pd.DataFrame:
    """One string per cell, ``"0.794 [0.781, 0.806]"``, from :func:`bootstrap_ci_table`."""
    rates = list(dict.fromkeys(ci.columns.get_level_values(0)))
    out = pd.DataFrame(index=ci.index, columns=pd.Index(rates, name=ci.columns.names[0]), dtype=object)
    for rate in rates:
        for row in ci.index:
            mean, low, high = (ci.loc[row, (rate, stat)] for stat in ("mean", "low", "high"))
            out.loc[row, rate] = "" if math.isnan(mean) else f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"
    return out


def per_subject_table(per_mask: pd.DataFrame, model: str, augmentation: object) -> pd.DataFrame:
    """Mean over masks of each subject's accuracy, for one (model, augmentation).

    Returns
    -------
    pandas.DataFrame, shape (n_subjects, n_rates)
        Index ``subject`` in natural order ("s2" before "s10"), columns "0%", ...
    """
    frame = _select_model(check_per_mask(per_mask), model)
    key = augmentation_key(augmentation)
    rows = frame[frame["augmentation"] == key]
    if rows.empty:
        raise ValueError(
            f"augmentation {augmentation!r} not in per_mask for model {model!r}; "
            f"augmentations: {augmentation_order(frame['augmentation'])}"
        )
    table = rows.pivot_table(index="subject", columns="rate", values="accuracy", aggfunc="mean")
    table = table.loc[sorted(table.index, key=_subject_sort_key), sorted(table.columns)]
    table.index.name = "subject"
    table.columns = pd.Index([rate_label(r) for r in table.columns], name="test dropout rate")
    return table


def paper_comparison(ours: pd.DataFrame, model: str) -> pd.DataFrame:
    """Our accuracy table beside the paper's (Table I or III) and the difference.

    Parameters
    ----------
    ours : pandas.DataFrame
        An :func:`accuracy_table` (rows "0% Augmentation", ..., columns "0%", ...).
    model : str
        ``"cnn3d"`` or ``"capsnet3d"``.

    Returns
    -------
    pandas.DataFrame
        Rows: ours in order, then paper rows we lack; columns MultiIndex (rate label,
        ``"ours"`` / ``"paper"`` / ``"difference"``) with difference = ours - paper;
        NaN where either side has no value.
    """
    paper = paper_accuracy(model)
    rows = list(ours.index) + [r for r in paper.index if r not in ours.index]
    rates = list(ours.columns) + [c for c in paper.columns if c not in ours.columns]
    ours_full = ours.reindex(index=rows, columns=rates).astype(float)
    paper_full = paper.reindex(index=rows, columns=rates)
    columns = {}
    for rate in rates:
        columns[(rate, "ours")] = ours_full[rate]
        columns[(rate, "paper")] = paper_full[rate]
        columns[(rate, "difference")] = ours_full[rate] - paper_full[rate]
    table = pd.DataFrame(columns, index=pd.Index(rows, name="augmentation"))
    table.columns = pd.MultiIndex.from_tuples(list(columns), names=["test dropout rate", "source"])
    return table


# ---------------------------------------------------------------------------- export


def _as_text(df: pd.DataFrame, digits: int, na_rep: str) -> pd.DataFrame:
    """Every cell as a string: floats with ``digits`` decimals, missing as ``na_rep``."""

    def cell(value: object) -> str:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return na_rep
        if isinstance(value, float | np.floating):
            return f"{value:.{digits}f}"
        return str(value)

    return df.map(cell)


def _escape_markdown(text: str) -> str:
    # "|" would end the cell; "*" would turn "****" into emphasis.
    return text.replace("\\", "\\\\").replace("|", "\\|").replace("*", "\\*")


def to_markdown(df: pd.DataFrame, digits: int = 3, na_rep: str = "") -> str:
    """A GitHub-flavoured Markdown pipe table (no ``tabulate`` needed).

    MultiIndex column labels are joined with a space ("10% ours"); the index becomes
    the first column, headed by its name. ``|``, ``*`` and ``\\`` are escaped, so
    markers print as ``\\*\\*\\*\\*`` in the source and ``****`` when rendered.

    Returns
    -------
    str
        Header, alignment row (index left, values right) and one line per row,
        ending with a newline.
    """
    text = _as_text(df, digits, na_rep)
    columns = [" ".join(str(p) for p in c) if isinstance(c, tuple) else str(c) for c in df.columns]
    index_name = " ".join(str(n) for n in df.index.names if n is not None)
    header = [index_name] + columns
    lines = [
        "| " + " | ".join(_escape_markdown(h) for h in header) + " |",
        "| :--- | " + " | ".join("---:" for _ in columns) + " |",
    ]
    for label, row in zip(df.index, text.itertuples(index=False), strict=True):
        label_text = " ".join(str(p) for p in label) if isinstance(label, tuple) else str(label)
        cells = [label_text] + list(row)
        lines.append("| " + " | ".join(_escape_markdown(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


# Characters LaTeX reads as commands, and their escaped forms.
_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}", "%": r"\%", "&": r"\&", "_": r"\_", "#": r"\#", "$": r"\$",
    "{": r"\{", "}": r"\}", "^": r"\^{}", "~": r"\textasciitilde{}",
}


def to_latex(
    df: pd.DataFrame,
    digits: int = 3,
    na_rep: str = "",
    caption: str | None = None,
    label: str | None = None,
) -> str:
    """A booktabs LaTeX tabular (``DataFrame.to_latex``, special characters escaped: ``0\\%``).

    Index columns are left-aligned, value columns right-aligned; ``caption`` and
    ``label`` wrap it in a ``table`` environment. The caption is escaped too (pandas
    passes it through, and "0%" would comment out the rest of the line).
    """
    column_format = "l" * df.index.nlevels + "r" * df.shape[1]
    if caption is not None:
        caption = "".join(_LATEX_SPECIAL.get(ch, ch) for ch in caption)
    return _as_text(df, digits, na_rep).to_latex(
        escape=True, column_format=column_format, caption=caption, label=label
    )


def to_html(df: pd.DataFrame, digits: int = 3, na_rep: str = "") -> str:
    """An HTML ``<table>`` (``DataFrame.to_html``, cells escaped) for notebooks and MLflow artifacts."""
    return _as_text(df, digits, na_rep).to_html(escape=True)


# ------------------------------------------------------------------ models side by side


def model_comparison_table(
    per_mask: pd.DataFrame,
    augmentation: object,
    models: list[str] | None = None,
    *,
    significance: bool = False,
    unit: str | None = None,
) -> pd.DataFrame:
    """One Table I/II row per model for one training augmentation: the models side by side.

    Parameters
    ----------
    per_mask : pandas.DataFrame
        See the module docstring.
    augmentation : object
        The training augmentation whose rows are compared ("0", "combined", ...).
    models : list of str, optional
        Row order; default every model of ``per_mask`` that has ``augmentation``, sorted.
    significance : bool
        Markers of :func:`significance_table` instead of :func:`accuracy_table` values.
    unit : str, optional
        The statistical unit of the markers (see :func:`significance_table`).

    Returns
    -------
    pandas.DataFrame, shape (n_models, n_rates)
        Index ``model``; columns "0%", "10%", ... as the per-model tables; each row is
        that model's row of its own table.
    """
    frame = check_per_mask(per_mask)
    key = augmentation_key(augmentation)
    having = sorted(frame.loc[frame["augmentation"] == key, "model"].unique())
    models = having if models is None else list(models)
    missing = [m for m in models if m not in having]
    if missing or not models:
        raise ValueError(
            f"augmentation {augmentation!r}: no results for models {missing or models}; "
            f"models with it: {having}"
        )
    def table_of(model: str) -> pd.DataFrame:
        if significance:
            return significance_table(frame, model, unit=unit)
        return accuracy_table(frame, model)

    rows = [table_of(m).loc[augmentation_label(key)].rename(m) for m in models]
    table = pd.DataFrame(rows)
    table.index.name = "model"
    table.columns.name = "test dropout rate"
    return table
