"""Tables of a grid recorded in sessions (FlexEMG): within and across sessions, with and without shift.

A run of such a grid trains on one session (``train_session``, the grid's
``session`` axis) and is scored on the test trials of every test session
(``test_session`` in its per-mask table). The paper's tables are made per
(training session, test session) from :func:`session_views`; the cross-session
table (:func:`cross_session_table`) reads the runs' clean per-offset scores
(``results/per_offset.csv``, :func:`robustemg.experiment.run.clean_offset_table`).

Shift testing on a 16x4 array: the 14x4 patch has three offsets along the
array's long axis, rows 0-13, 1-14 (the centre) and 2-15; none across its 4
columns. "centre" scores the centre patch alone, "mean" averages the three
offsets (how the dropout protocol scores every run, the paper's way), "best"
takes the offset that scores highest in that session (an oracle realignment:
what an array moved by one row would need).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .tables import augmentation_label, augmentation_order, check_per_mask

__all__ = [
    "session_views",
    "session_label",
    "dropout_session_table",
    "cross_session_table",
]

_SESSION_COLUMNS = ("train_session", "test_session")


def session_label(train_session: int | None, test_session: int | None) -> str:
    """``"trained on session 1, tested on session 3 (across sessions)"``; ``""`` without sessions."""
    if train_session is None and test_session is None:
        return ""
    if train_session is None:
        return f"tested on session {test_session}"
    if test_session is None:
        return f"trained on session {train_session}"
    kind = "within session" if int(train_session) == int(test_session) else "across sessions"
    return f"trained on session {train_session}, tested on session {test_session} ({kind})"


def session_views(per_mask: pd.DataFrame) -> list[tuple[int | None, int | None, pd.DataFrame]]:
    """The per-mask table cut into one table per (training session, test session).

    Each part has the session columns dropped, so the paper's tables
    (:mod:`robustemg.report.tables`) take it as they take a session-less grid's.

    Parameters
    ----------
    per_mask : DataFrame
        A grid's per-mask table; ``train_session`` and/or ``test_session`` where it has them.

    Returns
    -------
    list of (train_session or None, test_session or None, DataFrame)
        ``[(None, None, per_mask)]`` for a grid without sessions; else sorted by
        training then test session.
    """
    present = [c for c in _SESSION_COLUMNS if c in per_mask.columns]
    if not present:
        return [(None, None, per_mask)]
    out = []
    for values, part in per_mask.groupby(present, sort=True):
        values = values if isinstance(values, tuple) else (values,)
        found = dict(zip(present, (int(v) for v in values), strict=True))
        out.append((found.get("train_session"), found.get("test_session"),
                    part.drop(columns=present).reset_index(drop=True)))
    return out


def dropout_session_table(
    per_mask: pd.DataFrame,
    augmentations: tuple[str, ...] = ("0", "combined"),
    rates: tuple[float, ...] = (0.0, 0.1, 0.25),
    drops: tuple[float, ...] = (0.1, 0.25),
) -> pd.DataFrame:
    """Accuracy under dropout per model, augmentation, training and test session, with relative drops.

    Returns
    -------
    DataFrame
        Index (model, augmentation label, train session, test session); columns
        the mean accuracy at each of ``rates`` ("0%", "10%", ...) and the
        relative drop from 0% at each of ``drops`` ("drop 10%" =
        1 - acc(10%) / acc(0%)). Means are over the test masks (and subjects).
    """
    frame = check_per_mask(per_mask) if "test_session" not in per_mask.columns else per_mask.copy()
    frame["augmentation"] = frame["augmentation"].astype(str)
    frame = frame[frame["augmentation"].isin(augmentations)]
    keys = ["model", "augmentation", *[c for c in _SESSION_COLUMNS if c in frame.columns]]
    means = frame.groupby([*keys, "rate"])["accuracy"].mean().unstack("rate")
    means.columns = [round(float(r), 9) for r in means.columns]
    table = pd.DataFrame(index=means.index)
    for rate in rates:
        table[f"{rate:.0%}"] = means.get(round(float(rate), 9), np.nan)
    for rate in drops:
        table[f"drop {rate:.0%}"] = 1.0 - means.get(round(float(rate), 9), np.nan) / means[0.0]
    order = {a: i for i, a in enumerate(augmentation_order(frame["augmentation"]))}
    models = list(dict.fromkeys(frame["model"]))
    table = table.reset_index()
    table = table.sort_values(
        [*keys], key=lambda col: col.map({m: i for i, m in enumerate(models)}) if col.name == "model"
        else col.map(order) if col.name == "augmentation" else col,
    )
    table["augmentation"] = [augmentation_label(a) for a in table["augmentation"]]
    return table.set_index(keys)


def cross_session_table(per_offset: pd.DataFrame) -> pd.DataFrame:
    """Clean (0 %) accuracy per training and test session, trained with and without shift, tested three ways.

    Parameters
    ----------
    per_offset : DataFrame
        :func:`load_offset_results`' rows: one per (run, twin, test session, offset).

    Returns
    -------
    DataFrame
        Index (model, augmentation label, "train shift" yes/no, train session);
        columns (test session, test mode) with test modes "centre" (the centre
        patch alone), "mean" (mean over the shift offsets: the protocol's
        scoring) and "best" (the best offset); means over subjects.

    Raises
    ------
    ValueError
        If a column is missing or the table is empty.
    """
    need = ["model", "augmentation", "subject", "train_session", "test_session", "centre", "accuracy",
            "train_offsets"]
    missing = [c for c in need if c not in per_offset.columns]
    if missing or per_offset.empty:
        raise ValueError(f"per_offset: expected a non-empty table with columns {need}, missing {missing}")
    frame = per_offset.copy()
    frame["augmentation"] = frame["augmentation"].astype(str)
    frame["centre"] = frame["centre"].astype(str).str.lower().isin(["true", "1"])
    run = ["model", "augmentation", "train_offsets", "train_session", "subject", "test_session"]
    by_run = frame.groupby(run)
    scores = pd.DataFrame({
        "centre": by_run.apply(lambda g: g.loc[g["centre"], "accuracy"].mean(), include_groups=False),
        "mean": by_run["accuracy"].mean(),
        "best": by_run["accuracy"].max(),
    })
    scores = scores.groupby([c for c in run if c != "subject"]).mean()  # over subjects
    table = scores.unstack("test_session")
    table.columns = table.columns.swaplevel(0, 1)
    modes = ["centre", "mean", "best"]
    table = table.reindex(columns=pd.MultiIndex.from_product(
        [sorted(frame["test_session"].unique()), modes], names=["test session", "test"]))
    models = {m: i for i, m in enumerate(dict.fromkeys(frame["model"]))}
    order = {a: i for i, a in enumerate(augmentation_order(frame["augmentation"]))}
    shift = {"center": 0, "all": 1}
    rows = sorted(table.index, key=lambda k: (models[k[0]], order[k[1]], shift.get(k[2], 2), k[3]))
    table = table.reindex(rows)
    table.index = pd.MultiIndex.from_tuples(
        [(m, augmentation_label(a), {"center": "no", "all": "yes"}.get(o, o), int(t)) for m, a, o, t in rows],
        names=["model", "augmentation", "train shift", "train session"],
    )
    return table
