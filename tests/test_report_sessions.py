"""Tables of a grid recorded in sessions: views per (training, test) session, drops, the cross-session table."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from robustemg.report import sessions, tables


def _per_mask() -> pd.DataFrame:
    """Accuracy = base(train, test) * (1 - rate) + mask / 100, two masks per rate."""
    base = {(1, 1): 0.9, (1, 3): 0.4, (3, 1): 0.3, (3, 3): 0.8}
    rows = []
    for aug in ("0", "combined"):
        for (train, test), b in base.items():
            for rate in (0.0, 0.1, 0.25, 0.5, 0.75):
                for mask in (0, 1):
                    acc = b * (1 - rate) * (1.0 if aug == "0" else 1.05) + mask / 100
                    rows.append({"model": "cnn3d", "augmentation": aug, "subject": 1, "train_session": train,
                                 "test_session": test, "rate": rate, "mask": mask, "accuracy": acc,
                                 "n_windows": 10})
    return pd.DataFrame(rows)


def test_views_split_by_session_and_feed_the_paper_tables():
    per_mask = _per_mask()
    views = sessions.session_views(per_mask)
    assert [(a, b) for a, b, _ in views] == [(1, 1), (1, 3), (3, 1), (3, 3)]
    for _, _, view in views:
        assert "test_session" not in view.columns and len(view) == 2 * 5 * 2
    acc = tables.accuracy_table(views[1][2], "cnn3d")  # trained on 1, tested on 3
    assert acc.loc["0% Augmentation", "0%"] == pytest.approx(0.4 + 0.005)
    assert acc.loc["0% Augmentation", "25%"] == pytest.approx(0.4 * 0.75 + 0.005)
    # A grid without sessions: one view, the table itself.
    plain = per_mask.drop(columns=["train_session", "test_session"]).iloc[:20]
    ((a, b, same),) = sessions.session_views(plain)
    assert (a, b) == (None, None) and same is plain
    assert sessions.session_label(1, 1).endswith("(within session)")
    assert sessions.session_label(3, 1) == "trained on session 3, tested on session 1 (across sessions)"


def test_dropout_table_holds_means_and_relative_drops():
    table = sessions.dropout_session_table(_per_mask())
    row = table.loc[("cnn3d", "Combined", 3, 1)]
    acc0 = 0.3 * 1.05 + 0.005
    acc10 = 0.3 * 0.9 * 1.05 + 0.005
    acc25 = 0.3 * 0.75 * 1.05 + 0.005
    assert row["0%"] == pytest.approx(acc0) and row["10%"] == pytest.approx(acc10)
    assert row["drop 10%"] == pytest.approx(1 - acc10 / acc0)
    assert row["drop 25%"] == pytest.approx(1 - acc25 / acc0)
    assert list(table.index.get_level_values("augmentation")[:4]) == ["0% Augmentation"] * 4


def test_cross_session_table_scores_centre_mean_and_best_offset():
    rows = []
    # Offsets rows 0, 1 (centre), 2; a model of session 1 tested on session 3 is best one row up.
    acc = {(1, 1): (0.8, 0.9, 0.7), (1, 3): (0.2, 0.3, 0.6), (3, 1): (0.5, 0.4, 0.1), (3, 3): (0.9, 1.0, 0.9)}
    for train_offsets, gain in (("all", 0.0), ("center", -0.1)):
        for (train, test), values in acc.items():
            for r, a in enumerate(values):
                rows.append({"model": "lda", "augmentation": "0", "subject": 1, "train_session": train,
                             "test_session": test, "row": r, "col": 0, "centre": r == 1,
                             "accuracy": a + gain, "train_offsets": train_offsets})
    table = sessions.cross_session_table(pd.DataFrame(rows))
    assert list(table.index) == [("lda", "0% Augmentation", "no", 1), ("lda", "0% Augmentation", "no", 3),
                                 ("lda", "0% Augmentation", "yes", 1), ("lda", "0% Augmentation", "yes", 3)]
    yes1 = table.loc[("lda", "0% Augmentation", "yes", 1)]
    assert yes1[(3, "centre")] == pytest.approx(0.3)
    assert yes1[(3, "mean")] == pytest.approx((0.2 + 0.3 + 0.6) / 3)
    assert yes1[(3, "best")] == pytest.approx(0.6)
    no3 = table.loc[("lda", "0% Augmentation", "no", 3)]
    assert no3[(1, "centre")] == pytest.approx(0.3) and no3[(1, "best")] == pytest.approx(0.4)
    assert np.isnan(table.to_numpy()).sum() == 0
    with pytest.raises(ValueError, match=r"per_offset: expected a non-empty table"):
        sessions.cross_session_table(pd.DataFrame(rows).drop(columns=["centre"]))
