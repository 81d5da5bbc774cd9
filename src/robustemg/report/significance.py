"""Significance tables with the words a reader needs: caption, resolution and caveats.

A marker table alone hides three things that decide how to read it: which values were
compared (the statistical unit) and with which test; the strongest marker the sample
sizes allow at all (with 3 subjects per side no test reaches significance after
Bonferroni, so ``ns`` everywhere says nothing about the model); and whether one side
is a single value repeated (at 0% every test mask is the empty mask, so at the mask
unit any consistent drop is significant, however small). :func:`significance_report`
returns the table with a caption and those notes; :func:`paper_significance_comparison`
puts our markers at each unit beside the paper's Tables II and IV.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from robustemg.evaluation.stats import (
    EXACT_MAX_N,
    METHOD_EXACT,
    TEST_MANN_WHITNEY,
    TEST_WILCOXON,
    TESTS,
    UNIT_MASK,
    UNIT_SUBJECT,
    UNITS,
    mann_whitney_min_p,
    marker,
    min_p,
    wilcoxon_min_p,
)
from robustemg.report.paper import paper_significance
from robustemg.report.tables import (
    augmentation_label,
    comparison_table,
    paired_comparison_table,
    rate_label,
    resolve_unit,
    significance_table,
    to_markdown,
    unit_values,
)

__all__ = [
    "WHICH_TEST",
    "SignificanceReport",
    "significance_report",
    "significance_caption",
    "resolution_note",
    "constant_side_note",
    "paper_significance_comparison",
]


#: Which of the two subject-unit tests to read, for the summary.
WHICH_TEST = (
    "The paper used the unpaired two-sided Mann-Whitney U test (the first significance table, "
    "comparable with its Tables II and IV). Every subject is tested at every rate, so the samples "
    "are paired by design: the Wilcoxon signed-rank test of each subject's own drop (the second "
    "table) is the one to trust, because the spread of accuracy between subjects, which the "
    "unpaired test must overcome, does not enter it."
)


@dataclass(frozen=True)
class SignificanceReport:
    """A significance table and the text printed with it.

    Attributes
    ----------
    model, unit, test : str
    table : pandas.DataFrame
        :func:`robustemg.report.tables.significance_table`.
    comparisons : pandas.DataFrame
        The tests behind it in long form (p-values, methods).
    caption : str
        What was compared, with which test and correction.
    notes : tuple of str
        The resolution line, then the constant-side caveat when it applies.
    """

    model: str
    unit: str
    test: str
    table: pd.DataFrame
    comparisons: pd.DataFrame
    caption: str
    notes: tuple[str, ...]

    def to_markdown(self) -> str:
        """Caption in bold, the Markdown table, then each note as its own paragraph."""
        notes = "".join(f"\n{note}\n" for note in self.notes)
        return f"**{self.caption}**\n\n{to_markdown(self.table)}{notes}"


def _unit_phrase(unit: str, n_items: int, n_other: int) -> str:
    if unit == UNIT_SUBJECT:
        return (
            f"unit: subject (each subject's accuracy averaged over its {n_other} test masks; "
            f"{n_items} subjects per side)"
        )
    subjects = "1 subject" if n_other == 1 else f"{n_other} subjects"
    return f"unit: test mask (each mask's accuracy averaged over {subjects}; {n_items} masks per side)"


def significance_caption(
    model: str, unit: str, test: str, n_items: int, n_other: int, n_comparisons: int
) -> str:
    """The caption of a significance table.

    Parameters
    ----------
    model, unit, test : str
    n_items : int
        Values per side (subjects, or test masks).
    n_other : int
        What each value averages over: test masks per subject at the subject unit,
        subjects at the mask unit.
    n_comparisons : int
        Compared rates per row (the Bonferroni factor).

    Returns
    -------
    str
        E.g. "cnn3d: significance against 0%, two-sided Mann-Whitney U, unit: subject
        (...; 19 subjects per side), Bonferroni over 4 rates per row".
    """
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {list(UNITS)}, got {unit!r}")
    if test not in TESTS:
        raise ValueError(f"test must be one of {list(TESTS)}, got {test!r}")
    return (
        f"{model}: significance against 0%, {TESTS[test]}, {_unit_phrase(unit, n_items, n_other)}, "
        f"Bonferroni over {n_comparisons} rates per row"
    )


def _format_p(p: float) -> str:
    return f"{p:.3g}"


def resolution_note(test: str, n_x: int, n_y: int, n_comparisons: int, unit: str = UNIT_SUBJECT) -> str:
    """The smallest corrected p-value the test can reach with these sample sizes, in words.

    Parameters
    ----------
    test : {"mann-whitney", "wilcoxon"}
    n_x, n_y : int
        Values of the compared rate and of the baseline (pairs twice, for the
        signed-rank test).
    n_comparisons : int
        The Bonferroni factor (>= 1).
    unit : {"subject", "mask"}
        Names the values ("subjects", "masks").

    Returns
    -------
    str
        The exact bound (Mann-Whitney 2/C(n_x + n_y, n_x), signed-rank 2/2**n), the
        bound of the normal approximation where that is the method used, the
        corrected value and the strongest reachable marker.
    """
    if n_comparisons < 1:
        raise ValueError(f"n_comparisons must be >= 1, got {n_comparisons}")
    things = "subjects" if unit == UNIT_SUBJECT else "masks"
    floor, method = min_p(test, n_x, n_y)
    if test == TEST_MANN_WHITNEY:
        exact = f"2/C({n_x + n_y}, {n_x})"
        sizes = f"{n_x} {things} per side" if n_x == n_y else f"{n_x} and {n_y} {things}"
        name = "two-sided Mann-Whitney p"
        switch = f"above {EXACT_MAX_N} values per side"
        exact_value = mann_whitney_min_p(n_x, n_y, METHOD_EXACT)
    else:
        exact = f"2/2^{n_x}"
        sizes = f"{n_x} paired {things}"
        name = "two-sided signed-rank p"
        switch = "for this many pairs"
        exact_value = wilcoxon_min_p(n_x, METHOD_EXACT)
    if method == METHOD_EXACT:
        bound = f"the smallest {name} is {exact} = {_format_p(exact_value)} (exact test)"
    else:
        bound = (
            f"the smallest {name} is {_format_p(floor)} with the normal approximation used {switch} "
            f"(the exact bound {exact} is {_format_p(exact_value)})"
        )
    corrected = min(1.0, floor * n_comparisons)
    return (
        f"Resolution: with {sizes}, {bound}; after Bonferroni over {n_comparisons} rates the smallest "
        f"attainable p is {_format_p(corrected)}, so the strongest reachable marker is {marker(corrected)} "
        "(for samples without ties)."
    )


def constant_side_note(
    constant: list[tuple[str, float]], n_rows: int, unit: str = UNIT_MASK, baseline: float = 0.0
) -> str | None:
    """The caveat for samples that are one value repeated, or None when there are none.

    Parameters
    ----------
    constant : list of (augmentation label, rate)
        The samples (with more than one value) whose values are all equal.
    n_rows : int
        Rows of the table, to say "every row" when the baseline is constant in all.
    unit : {"subject", "mask"}
        Why a sample can be constant: at the mask unit the 0% masks are all the
        empty mask; at the subject unit every subject scored the same.
    baseline : float
    """
    if not constant:
        return None
    base = rate_label(baseline)
    at_baseline = [label for label, rate in constant if math.isclose(rate, baseline, abs_tol=1e-9)]
    others = [(label, rate) for label, rate in constant if not math.isclose(rate, baseline, abs_tol=1e-9)]
    parts = []
    if at_baseline:
        where = "in every row" if len(at_baseline) == n_rows else "in " + ", ".join(at_baseline)
        why = (
            f"every test mask at {base} is the empty mask"
            if unit == UNIT_MASK
            else "every subject has the same accuracy"
        )
        across = "masks" if unit == UNIT_MASK else "subjects"
        parts.append(
            f"{base} is one value repeated {where} ({why}): any consistent drop is significant, "
            f"however small, so these markers say how consistent the drop is across {across}, "
            "not how large it is."
        )
    if others:
        cells = ", ".join(f"{label} at {rate_label(rate)}" for label, rate in others)
        who = "every mask" if unit == UNIT_MASK else "every subject"
        parts.append(f"One value repeated ({who} scored the same, e.g. at chance) also in: {cells}.")
    return "Caveat: " + " ".join(parts)


def _constant_samples(values: pd.DataFrame) -> list[tuple[str, float]]:
    constant = []
    for (aug, rate), group in values.groupby(["augmentation", "rate"], sort=True):
        sample = group["accuracy"].to_numpy()
        if sample.size > 1 and np.all(sample == sample[0]):
            constant.append((augmentation_label(aug), float(rate)))
    return constant


def significance_report(
    per_mask: pd.DataFrame,
    model: str,
    *,
    unit: str | None = None,
    test: str = TEST_MANN_WHITNEY,
    baseline: float = 0.0,
) -> SignificanceReport:
    """The significance table of one model with its caption and notes.

    Parameters
    ----------
    per_mask : pandas.DataFrame
        See :mod:`robustemg.report.tables`.
    model : str
    unit : {"subject", "mask"} or None
        See :func:`robustemg.report.tables.resolve_unit`.
    test : {"mann-whitney", "wilcoxon"}
        The signed-rank test needs the subject unit.
    baseline : float, default 0.0

    Returns
    -------
    SignificanceReport
    """
    unit = resolve_unit(per_mask, model, unit)
    table = significance_table(per_mask, model, baseline=baseline, unit=unit, test=test)
    if test == TEST_WILCOXON:
        comparisons = paired_comparison_table(per_mask, model, baseline=baseline)
    else:
        comparisons = comparison_table(per_mask, model, baseline=baseline, unit=unit)
    values = unit_values(per_mask, model, unit)
    sizes = values.groupby(["augmentation", "rate"])["item"].nunique()
    n_items = int(sizes.min())
    selected = per_mask[per_mask["model"].astype(str) == model]
    n_other = int(selected["mask"].nunique() if unit == UNIT_SUBJECT else selected["subject"].nunique())
    per_row = comparisons.groupby(level="augmentation", sort=False).size()
    n_comparisons = int(per_row.max()) if len(per_row) else 0
    notes = []
    if n_comparisons:
        notes.append(resolution_note(test, n_items, n_items, n_comparisons, unit=unit))
    caveat = constant_side_note(_constant_samples(values), n_rows=len(table), unit=unit, baseline=baseline)
    if caveat is not None:
        notes.append(caveat)
    return SignificanceReport(
        model=model,
        unit=unit,
        test=test,
        table=table,
        comparisons=comparisons,
        caption=significance_caption(model, unit, test, n_items, n_other, n_comparisons),
        notes=tuple(notes),
    )


def paper_significance_comparison(
    per_mask: pd.DataFrame, model: str, units: tuple[str, ...] = (UNIT_SUBJECT, UNIT_MASK)
) -> pd.DataFrame:
    """Our Mann-Whitney markers at each unit beside the paper's (Table II or IV).

    Parameters
    ----------
    per_mask : pandas.DataFrame
    model : str
        ``"cnn3d"`` or ``"capsnet3d"``.
    units : tuple of str
        Units to show; ``"subject"`` is left out when the model has one subject.

    Returns
    -------
    pandas.DataFrame
        Rows: ours in table order, then paper rows we lack; columns MultiIndex (rate
        label, source) with source ``"paper"``, then ``"subject"`` / ``"mask"``;
        ``""`` where a side has no value.
    """
    paper = paper_significance(model)
    ours = {}
    for unit in units:
        if unit == UNIT_SUBJECT and resolve_unit(per_mask, model, None) != UNIT_SUBJECT:
            continue
        ours[unit] = significance_table(per_mask, model, unit=unit)
    first = next(iter(ours.values()))
    rows = list(first.index) + [r for r in paper.index if r not in first.index]
    rates = list(first.columns) + [c for c in paper.columns if c not in first.columns]
    columns = {}
    for rate in rates:
        columns[(rate, "paper")] = paper.reindex(index=rows, columns=rates)[rate]
        for unit, table in ours.items():
            columns[(rate, unit)] = table.reindex(index=rows, columns=rates)[rate]
    frame = pd.DataFrame(columns, index=pd.Index(rows, name="augmentation")).fillna("")
    frame.columns = pd.MultiIndex.from_tuples(list(columns), names=["test dropout rate", "source"])
    return frame
