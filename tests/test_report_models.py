"""Models side by side in the report: one Table I/II row and one line per model (the LDA beside the networks)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from robustemg.report import plots, tables

MODELS = {"cnn3d": 0.9, "capsnet3d": 0.85, "lda": 0.7}  # accuracy at 0%


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def per_mask() -> pd.DataFrame:
    rows = []
    for m, (model, base) in enumerate(MODELS.items()):
        for aug, slope in (("0", 1.0), ("combined", 0.3)):
            for subject in ("1", "2"):
                for rate in (0.0, 0.25, 0.5):
                    for mask in range(5):
                        acc = base - slope * rate * (1 + m) / 3 + (0.01 * mask if rate else 0.0)
                        rows.append((model, aug, subject, rate, mask, acc + 0.02 * int(subject), 40))
    # The LDA also has a row the networks lack: it must not leak into their tables.
    rows += [("lda", "0.5", s, r, k, 0.5, 40) for s in ("1", "2") for r in (0.0, 0.25, 0.5) for k in range(5)]
    return pd.DataFrame(rows, columns=list(tables.PER_MASK_COLUMNS))


@pytest.mark.parametrize("augmentation", ["0", "combined"])
def test_model_rows_are_the_rows_of_each_models_own_table(augmentation):
    frame = per_mask()
    acc = tables.model_comparison_table(frame, augmentation, ["lda", "cnn3d"])
    assert list(acc.index) == ["lda", "cnn3d"] and list(acc.columns) == ["0%", "25%", "50%"]
    label = tables.augmentation_label(augmentation)
    for model in acc.index:
        pd.testing.assert_series_equal(
            acc.loc[model], tables.accuracy_table(frame, model).loc[label], check_names=False
        )
        # Hand-computed cell: the mean over masks of the subject-averaged accuracy at 0%.
        assert acc.loc[model, "0%"] == pytest.approx(MODELS[model] + 0.03)
    sig = tables.model_comparison_table(frame, augmentation, significance=True)
    assert list(sig.index) == sorted(MODELS)
    assert (sig["0%"] == tables.BASELINE_MARK).all()
    for model in sig.index:
        assert list(sig.loc[model]) == list(tables.significance_table(frame, model).loc[label])


def test_model_rows_refuse_a_model_without_the_augmentation():
    with pytest.raises(ValueError, match="cnn3d"):
        tables.model_comparison_table(per_mask(), "0.5", ["lda", "cnn3d"])
    assert list(tables.model_comparison_table(per_mask(), "0.5").index) == ["lda"]


def test_model_lines_draw_one_line_per_model_at_the_table_values():
    frame = per_mask()
    fig = plots.plot_model_lines(frame, "combined", n_boot=50)
    ax = fig.axes[0]
    labels = [line.get_label() for line in ax.get_lines()]
    assert labels == sorted(MODELS)
    table = tables.model_comparison_table(frame, "combined")
    for line in ax.get_lines():
        np.testing.assert_allclose(line.get_xdata(), [0, 25, 50])
        np.testing.assert_allclose(line.get_ydata(), table.loc[line.get_label()].to_numpy(dtype=float))
