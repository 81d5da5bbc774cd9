"""The paper's published Tables I-IV, transcribed as data.

Source: Tyacke et al., "From Unstable Contacts to Stable Control", section IV
(/work/shared/000_e52f4274f11f0e2b.txt): Table I (3D CNN accuracy), Table II (3D CNN
significance), Table III (3D CapsNet accuracy), Table IV (3D CapsNet significance).
Accuracy is the mean over 30 test masks of the accuracy averaged over 19 subjects;
markers are Bonferroni-corrected two-sided Mann-Whitney U tests against 0% dropout,
consistent only with the subject as the statistical unit (n = 19 per side; see
:mod:`robustemg.report.significance`).
Row and column labels are those :mod:`robustemg.report.tables` produces, so the
frames line up with ours.
"""

from __future__ import annotations

import pandas as pd

__all__ = ["PAPER_MODELS", "PAPER_TABLE_NUMBERS", "paper_accuracy", "paper_significance"]

#: Models of the paper under this package's names.
PAPER_MODELS = ("cnn3d", "capsnet3d")
#: Which table of the paper holds which (kind, model).
PAPER_TABLE_NUMBERS = {
    ("accuracy", "cnn3d"): "I",
    ("significance", "cnn3d"): "II",
    ("accuracy", "capsnet3d"): "III",
    ("significance", "capsnet3d"): "IV",
}

_ROWS = (
    "0% Augmentation",
    "10% Augmentation",
    "25% Augmentation",
    "50% Augmentation",
    "75% Augmentation",
    "Combined",
)
_COLUMNS = ("0%", "10%", "25%", "50%", "75%")

# Table I and Table III, row by row as printed.
_ACCURACY = {
    "cnn3d": (
        (0.794, 0.423, 0.204, 0.081, 0.040),
        (0.787, 0.733, 0.541, 0.192, 0.062),
        (0.763, 0.729, 0.602, 0.251, 0.076),
        (0.714, 0.695, 0.655, 0.442, 0.137),
        (0.607, 0.565, 0.505, 0.397, 0.244),
        (0.747, 0.732, 0.698, 0.565, 0.307),
    ),
    "capsnet3d": (
        (0.876, 0.498, 0.188, 0.063, 0.030),
        (0.884, 0.792, 0.559, 0.149, 0.038),
        (0.884, 0.844, 0.670, 0.179, 0.039),
        (0.868, 0.852, 0.805, 0.506, 0.107),
        (0.819, 0.791, 0.749, 0.646, 0.405),
        (0.869, 0.856, 0.830, 0.730, 0.450),
    ),
}

# Table II and Table IV, row by row as printed.
_SIGNIFICANCE = {
    "cnn3d": (
        ("-", "****", "****", "****", "****"),
        ("-", "*", "****", "****", "****"),
        ("-", "ns", "****", "****", "****"),
        ("-", "ns", "ns", "****", "****"),
        ("-", "ns", "**", "****", "****"),
        ("-", "ns", "*", "***", "****"),
    ),
    "capsnet3d": (
        ("-", "****", "****", "****", "****"),
        ("-", "***", "****", "****", "****"),
        ("-", "ns", "****", "****", "****"),
        ("-", "ns", "**", "****", "****"),
        ("-", "ns", "*", "****", "****"),
        ("-", "ns", "ns", "****", "****"),
    ),
}


def _frame(values: tuple, model: str, kind: str) -> pd.DataFrame:
    frame = pd.DataFrame(list(values), index=list(_ROWS), columns=list(_COLUMNS))
    frame.index.name = "augmentation"
    frame.columns.name = "test dropout rate"
    frame.attrs["source"] = f"paper Table {PAPER_TABLE_NUMBERS[(kind, model)]}"
    return frame


def _check_model(model: str) -> None:
    if model not in PAPER_MODELS:
        raise ValueError(f"model must be one of {PAPER_MODELS} (the paper's models), got {model!r}")


def paper_accuracy(model: str) -> pd.DataFrame:
    """The paper's accuracy table for ``model`` (Table I for cnn3d, III for capsnet3d).

    Returns
    -------
    pandas.DataFrame, shape (6, 5)
        Rows "0% Augmentation" ... "75% Augmentation", "Combined"; columns "0%" ...
        "75%" (test dropout rate); float accuracies in [0, 1]. A fresh copy.
    """
    _check_model(model)
    return _frame(_ACCURACY[model], model, "accuracy").astype(float)


def paper_significance(model: str) -> pd.DataFrame:
    """The paper's significance table for ``model`` (Table II for cnn3d, IV for capsnet3d).

    Returns
    -------
    pandas.DataFrame, shape (6, 5)
        Same labels as :func:`paper_accuracy`; string markers, "-" in the 0% column.
    """
    _check_model(model)
    return _frame(_SIGNIFICANCE[model], model, "significance")
