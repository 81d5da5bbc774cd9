"""The paper's Tables I-IV (and a few beyond) from a tidy table of per-mask accuracies.

Input everywhere is ``per_mask``: one row per (model, augmentation, subject, test
rate, test mask) with columns ``model`` (``"cnn3d"``/``"capsnet3d"``),
``augmentation`` (``"0"``, ``"0.1"``, ``"0.25"``, ``"0.5"``, ``"0.75"``,
``"combined"``, ``"online"``, ...), ``subject``, ``rate`` (0.0 ... 0.75), ``mask``
(0..29), ``accuracy`` and ``n_windows``. Values read back from CSV (``augmentation``
0 or 0.1 as numbers, ``subject`` as int) are normalised by :func:`check_per_mask`.

The statistical unit is the paper's: for one (model, augmentation), the accuracy of
each test mask averaged over subjects (:func:`subject_average`); a table cell is the
mean of those over the masks, and the significance test compares their distribution
at each rate with the one at 0%.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pandas as pd

from robustemg.report.paper import paper_accuracy
from robustemg.stats import COMPARISON_COLUMNS, compare_rates

__all__ = [
    "PER_MASK_COLUMNS",
    "BASELINE_MARK",
    "augmentation_key",
    "augmentation_label",
    "augmentation_order",
    "rate_label",
    "check_per_mask",
    "subject_average",
    "rate_samples",
    "accuracy_table",
    "comparison_table",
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


def augmentation_order(values: object) -> list[str]:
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
    """Accuracy of each test mask averaged over subjects.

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


def rate_samples(per_mask: pd.DataFrame, model: str, augmentation: object) -> dict[float, np.ndarray]:
    """The subject-averaged per-mask accuracies of one (model, augmentation) by rate.

    Returns
    -------
    dict float -> ndarray of float64, shape (n_masks,)
        Rates ascending; values ordered by mask index. The input of
        :func:`robustemg.stats.compare_rates`.
    """
    averaged = subject_average(per_mask, model)
    key = augmentation_key(augmentation)
    rows = averaged[averaged["augmentation"] == key]
    if rows.empty:
        raise ValueError(
            f"augmentation {augmentation!r} not in per_mask for model {model!r}; "
            f"augmentations: {augmentation_order(averaged['augmentation'])}"
        )
    return {
        float(rate): group.sort_values("mask")["accuracy"].to_numpy()
        for rate, group in rows.groupby("rate", sort=True)
    }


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

    Returns
    -------
    pandas.DataFrame, shape (n_augmentations, n_rates)
        Rows "0% Augmentation", ..., "Combined" (then other settings), columns
        "0%", "10%", ...; float. A cell with no results is NaN.
    """
    return _cells(subject_average(per_mask, model))


def _comparisons(
    averaged: pd.DataFrame, model: str, baseline: float
) -> list[tuple[str, pd.DataFrame]]:
    """:func:`compare_rates` for each augmentation of a subject-averaged frame, in table order."""
    results = []
    for key in augmentation_order(averaged["augmentation"]):
        rows = averaged[averaged["augmentation"] == key]
        samples = {
            float(rate): group.sort_values("mask")["accuracy"].to_numpy()
            for rate, group in rows.groupby("rate", sort=True)
        }
        try:
            results.append((key, compare_rates(samples, baseline=baseline)))
        except ValueError as error:
            raise ValueError(f"model {model!r}, augmentation {key!r}: {error}") from error
    return results


def comparison_table(per_mask: pd.DataFrame, model: str, baseline: float = 0.0) -> pd.DataFrame:
    """Every Mann-Whitney comparison behind the significance table, in long form.

    Returns
    -------
    pandas.DataFrame
        Index (augmentation label, rate), columns
        :data:`robustemg.stats.COMPARISON_COLUMNS`; one row per augmentation and
        compared rate, Bonferroni within each augmentation (the paper's 4 tests per
        row).
    """
    parts = []
    for key, result in _comparisons(subject_average(per_mask, model), model, baseline):
        result.index = pd.MultiIndex.from_arrays(
            [[augmentation_label(key)] * len(result), result.index],
            names=["augmentation", "rate"],
        )
        parts.append(result)
    return pd.concat(parts).loc[:, list(COMPARISON_COLUMNS)]


def significance_table(per_mask: pd.DataFrame, model: str, baseline: float = 0.0) -> pd.DataFrame:
    """Tables II and IV: Bonferroni-corrected Mann-Whitney markers against 0%.

    Returns
    -------
    pandas.DataFrame, shape (n_augmentations, n_rates)
        Same labels as :func:`accuracy_table`; str cells: ``"-"`` at the baseline
        rate, else :func:`robustemg.stats.marker` of the corrected p-value; ``""``
        for a rate an augmentation has no results at.
    """
    averaged = subject_average(per_mask, model)
    rates = sorted(averaged["rate"].unique())
    table = pd.DataFrame("", index=augmentation_order(averaged["augmentation"]), columns=rates, dtype=object)
    for key, result in _comparisons(averaged, model, baseline):
        base = [r for r in rates if math.isclose(r, baseline, rel_tol=0.0, abs_tol=1e-9)]
        table.loc[key, base] = BASELINE_MARK
        for rate, mark in result["marker"].items():
            table.loc[key, rate] = mark
    return _label(table)


def bootstrap_means(values: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """Bootstrap replicates of the mean of each row, resampling columns with replacement.

    A resample of ``n`` values is a multinomial count vector over the ``n`` indices;
    drawing those counts and taking one matrix product gives every replicate of every
    row at once, in memory (n_boot, n) instead of (n_rows, n_boot, n).

    Parameters
    ----------
    values : ndarray, shape (n_rows, n)
        One sample per row (for the tables: the per-mask accuracies of a cell).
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
) -> pd.DataFrame:
    """Percentile bootstrap interval of each accuracy-table cell, over test masks.

    Each cell's sample is its subject-averaged per-mask accuracies (30 in the paper);
    the interval covers the variation due to which masks were drawn, not the
    variation between subjects. At 0% every mask is the empty mask, so the interval
    has zero width there.

    Parameters
    ----------
    per_mask : pandas.DataFrame
    model : str
    n_boot : int, default 2000
        Bootstrap replicates per cell.
    seed : int, default 0
        Seed of ``numpy.random.default_rng``; cells with the same number of masks
        share the resamples (drawn once per mask count, ascending).
    level : float, default 0.95
        Coverage of the interval, in (0, 1).

    Returns
    -------
    pandas.DataFrame
        Rows as :func:`accuracy_table`; columns MultiIndex (rate label, stat) with
        stat ``"mean"`` (equal to the accuracy table), ``"low"``, ``"high"``.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    averaged = subject_average(per_mask, model)
    cells = [
        (aug, rate, group.sort_values("mask")["accuracy"].to_numpy())
        for (aug, rate), group in averaged.groupby(["augmentation", "rate"], sort=True)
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


def to_latex(
    df: pd.DataFrame,
    digits: int = 3,
    na_rep: str = "",
    caption: str | None = None,
    label: str | None = None,
) -> str:
    """A booktabs LaTeX tabular (``DataFrame.to_latex``, special characters escaped: ``0\\%``).

    Index columns are left-aligned, value columns right-aligned; ``caption`` and
    ``label`` wrap it in a ``table`` environment.
    """
    column_format = "l" * df.index.nlevels + "r" * df.shape[1]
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
    table_of = significance_table if significance else accuracy_table
    rows = [table_of(frame, m).loc[augmentation_label(key)].rename(m) for m in models]
    table = pd.DataFrame(rows)
    table.index.name = "model"
    table.columns.name = "test dropout rate"
    return table
