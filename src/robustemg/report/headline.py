"""The grid's headline figures: what ``grid`` and ``summary`` print at the end, and the summary run's metrics.

One table, models x training augmentations x test dropout rates: each cell is the
accuracy (mean over subjects and test masks, as :func:`robustemg.report.tables.accuracy_table`)
with the Bonferroni-corrected Mann-Whitney marker of that rate against 0% beside it
(:func:`robustemg.report.tables.significance_table`, at the grid's statistical unit).
:func:`format_headline` returns the text, :func:`headline_metrics` the same figures as
MLflow metric names ``acc_<model>_aug<augmentation>_<rate %>`` (``acc_cnn3d_augcombined_10``:
the run names' spelling), which the summary run logs so the UI shows them.
"""

from __future__ import annotations

import math

import pandas as pd

from robustemg.report.tables import (
    BASELINE_MARK,
    accuracy_table,
    augmentation_key,
    augmentation_label,
    augmentation_order,
    check_per_mask,
    significance_table,
)

__all__ = ["MODEL_LABELS", "model_label", "headline_view", "headline_table", "format_headline", "headline_metrics",
           "metric_name"]

#: How the paper (and the README) spell the models.
MODEL_LABELS = {"cnn3d": "CNN3D", "capsnet3d": "CapsNet3D", "lda": "LDA"}


def headline_view(per_mask: pd.DataFrame) -> pd.DataFrame:
    """The rows the headline reads: one score per (model, augmentation, subject, rate, mask).

    A grid recorded in sessions (``train_session`` / ``test_session`` columns, e.g.
    FlexEMG) is headlined by its first training session tested on itself (within
    session); the summary's per-session tables show every other pairing.
    """
    if "test_session" not in per_mask.columns:
        return per_mask
    first = per_mask["train_session"].min() if "train_session" in per_mask.columns else per_mask["test_session"].min()
    keep = per_mask["test_session"] == first
    if "train_session" in per_mask.columns:
        keep &= per_mask["train_session"] == first
    return per_mask[keep].drop(columns=[c for c in ("train_session", "test_session") if c in per_mask.columns])


def model_label(model: str) -> str:
    """``"capsnet3d"`` -> ``"CapsNet3D"``; an unknown model keeps its name."""
    return MODEL_LABELS.get(model, model)


def _models(frame: pd.DataFrame, models: list[str] | None) -> list[str]:
    present = list(dict.fromkeys(frame["model"]))
    if models is None:
        order = [m for m in MODEL_LABELS if m in present]
        return order + sorted(m for m in present if m not in MODEL_LABELS)
    return [m for m in models if m in present]


def headline_table(per_mask: pd.DataFrame, *, unit: str | None = None, models: list[str] | None = None,
                   digits: int = 3) -> pd.DataFrame:
    """Accuracy with its marker, one row per (model, augmentation), one column per rate.

    Parameters
    ----------
    per_mask : pandas.DataFrame
        Columns :data:`robustemg.report.tables.PER_MASK_COLUMNS`, one row per
        (model, augmentation, subject, rate, mask).
    unit : {"subject", "mask"}, optional
        Statistical unit of the markers (:func:`robustemg.report.tables.resolve_unit`).
    models : list of str, optional
        Row order of the models (default: CNN3D, CapsNet3D, LDA, then others).
    digits : int
        Decimals of the accuracies.

    Returns
    -------
    pandas.DataFrame, shape (n_models * n_augmentations, 2 + n_rates)
        Columns ``model``, ``augmentation`` (the paper's labels), then "0%", "10%", ...;
        str cells ``"0.789 ns"`` (the 0% column: the accuracy alone).
    """
    frame = check_per_mask(headline_view(per_mask))
    rows = []
    for model in _models(frame, models):
        acc = accuracy_table(frame, model)
        sig = significance_table(frame, model, unit=unit)
        for label in acc.index:
            row = {"model": model_label(model), "augmentation": label}
            for rate in acc.columns:
                value = acc.loc[label, rate]
                mark = sig.loc[label, rate] if (label in sig.index and rate in sig.columns) else ""
                if value is None or (isinstance(value, float) and math.isnan(value)):
                    row[rate] = ""
                else:
                    row[rate] = f"{value:.{digits}f}" + ("" if mark in ("", BASELINE_MARK) else f" {mark}")
            rows.append(row)
    table = pd.DataFrame(rows)
    return table.fillna("")


def format_headline(per_mask: pd.DataFrame, *, unit: str | None = None, models: list[str] | None = None,
                    digits: int = 3, title: str | None = None) -> str:
    """The headline table as Markdown text (what ``grid`` and ``summary`` print).

    Parameters
    ----------
    per_mask, unit, models, digits
        As :func:`headline_table`.
    title : str, optional
        A first line; default names the unit and the test.

    Returns
    -------
    str
        A title line, the Markdown table and a legend line, newline-separated (no
        trailing newline).
    """
    table = headline_table(per_mask, unit=unit, models=models, digits=digits)
    view = headline_view(per_mask)
    first = next(iter(_models(check_per_mask(view), models)))
    used = significance_table(view, first, unit=unit).attrs["unit"]
    if title is None:
        title = (f"accuracy under test dropout (mean over subjects and test masks); beside it the "
                 f"Mann-Whitney U marker against 0%, Bonferroni, unit: {used}")
    header = "| " + " | ".join(table.columns) + " |"
    rule = "|" + "---|" * len(table.columns)
    body = ["| " + " | ".join(str(v) for v in row) + " |" for row in table.itertuples(index=False)]
    legend = "markers: ns p >= 0.05, * p < 0.05, ** p < 0.01, *** p < 0.001, **** p < 0.0001 (corrected)"
    return "\n".join([title, header, rule, *body, legend])


def metric_name(model: str, augmentation: object, rate: float) -> str:
    """``("cnn3d", "combined", 0.1)`` -> ``"acc_cnn3d_augcombined_10"``."""
    return f"acc_{model}_aug{augmentation_key(augmentation)}_{round(float(rate) * 100):d}"


def headline_metrics(per_mask: pd.DataFrame) -> dict[str, float]:
    """The headline accuracies as MLflow metrics, ``{metric_name(...): accuracy}``.

    Returns
    -------
    dict
        One entry per (model, augmentation, rate) with results; values as in
        :func:`headline_table` (unrounded).
    """
    frame = check_per_mask(headline_view(per_mask))
    out: dict[str, float] = {}
    for model in _models(frame, None):
        acc = accuracy_table(frame, model)
        keys = {augmentation_label(k): k for k in augmentation_order(frame.loc[frame["model"] == model,
                                                                                "augmentation"])}
        rates = sorted(frame.loc[frame["model"] == model, "rate"].unique())
        for label in acc.index:
            for rate, column in zip(rates, acc.columns, strict=True):
                value = acc.loc[label, column]
                if not (isinstance(value, float) and math.isnan(value)):
                    out[metric_name(model, keys[label], rate)] = float(value)
    return out
