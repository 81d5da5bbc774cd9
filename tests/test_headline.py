"""The headline table grid/summary print and the summary run's metrics (report.headline)."""

import numpy as np
import pandas as pd
import pytest
from scipy.stats import mannwhitneyu

from robustemg.evaluation.stats import marker
from robustemg.report.headline import format_headline, headline_metrics, headline_table, metric_name


def _per_mask(seed: int = 0) -> pd.DataFrame:
    """Two models x two augmentations, one subject, 0/50% x 8 masks; combined CNN3D drops a lot."""
    rng = np.random.default_rng(seed)
    rows = []
    for model in ("lda", "cnn3d"):
        for aug in ("0", "combined"):
            for rate in (0.0, 0.5):
                drop = 0.3 if (model == "cnn3d" and rate == 0.5) else 0.0
                for mask in range(8):
                    acc = 0.8 - drop + (rng.uniform(-0.01, 0.01) if rate else 0.0)
                    rows.append((model, aug, 1, rate, mask, acc, 100))
    return pd.DataFrame(rows, columns=["model", "augmentation", "subject", "rate", "mask", "accuracy", "n_windows"])


def test_headline_cells_are_means_with_the_corrected_marker():
    per_mask = _per_mask()
    table = headline_table(per_mask, unit="mask")
    assert list(table.columns) == ["model", "augmentation", "0%", "50%"]
    assert list(table["model"]) == ["CNN3D", "CNN3D", "LDA", "LDA"]  # the paper's models first
    assert list(table["augmentation"]) == ["0% Augmentation", "Combined"] * 2
    for (model, aug), row in zip([("cnn3d", "0"), ("cnn3d", "combined"), ("lda", "0"), ("lda", "combined")],
                                 table.itertuples(index=False), strict=True):
        sel = per_mask[(per_mask.model == model) & (per_mask.augmentation == aug)]
        base, at50 = sel[sel.rate == 0.0]["accuracy"], sel[sel.rate == 0.5]["accuracy"]
        p = min(1.0, mannwhitneyu(at50, base, alternative="two-sided").pvalue * 1)  # one comparison
        assert row[2] == f"{base.mean():.3f}"  # the baseline: no marker
        assert row[3] == f"{at50.mean():.3f} {marker(p)}"


def test_format_headline_is_a_markdown_table_with_title_and_legend():
    text = format_headline(_per_mask(), unit="mask")
    lines = text.splitlines()
    assert "unit: mask" in lines[0] and "Mann-Whitney" in lines[0]
    assert lines[1] == "| model | augmentation | 0% | 50% |"
    assert lines[2] == "|---|---|---|---|"
    assert len(lines) == 3 + 4 + 1 and lines[-1].startswith("markers: ns")
    assert lines[3].startswith("| CNN3D | 0% Augmentation | 0.800 | 0.4") and lines[3].endswith(" *** |")


def test_headline_metrics_names_and_values():
    per_mask = _per_mask()
    metrics = headline_metrics(per_mask)
    assert len(metrics) == 2 * 2 * 2
    sel = per_mask[(per_mask.model == "cnn3d") & (per_mask.augmentation == "combined") & (per_mask.rate == 0.5)]
    assert metrics["acc_cnn3d_augcombined_50"] == pytest.approx(sel["accuracy"].mean())
    assert metrics["acc_lda_aug0_0"] == pytest.approx(0.8)
    assert metric_name("capsnet3d", "0.10", 0.25) == "acc_capsnet3d_aug0.1_25"


def test_a_session_grid_is_headlined_by_its_first_training_session_tested_on_itself():
    import pandas as pd

    from robustemg.report.headline import headline_metrics, headline_view

    rows = []
    for train in (1, 3):
        for test in (1, 2, 3):
            for rate in (0.0, 0.1):
                for mask in (0, 1):
                    # Accuracy encodes the pairing, so the kept rows are known by their values.
                    rows.append({"model": "cnn3d", "augmentation": "0", "subject": "1", "rate": rate, "mask": mask,
                                 "accuracy": train / 10 + test / 100 + rate, "n_windows": 10,
                                 "train_session": train, "test_session": test})
    per_mask = pd.DataFrame(rows)
    view = headline_view(per_mask)
    assert len(view) == 4 and "test_session" not in view.columns
    assert view["accuracy"].round(6).tolist() == [0.11, 0.11, 0.21, 0.21]
    assert headline_metrics(per_mask) == pytest.approx(headline_metrics(view))
    plain = per_mask.drop(columns=["train_session", "test_session"]).iloc[:4]
    assert headline_view(plain) is plain  # a grid without sessions is read as it is
