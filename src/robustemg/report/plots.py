"""The figures of the paper and of the notebooks, as functions of data.

Every function returns a :class:`matplotlib.figure.Figure` and accepts ``ax`` (an
Axes, or a sequence of Axes for multi-panel figures) to draw into an existing
figure. Without ``ax`` a new pyplot figure is made, so that notebooks show it with
``plt.show()`` (or at the end of the cell) as any other; callers that make many
(a grid of runs) close it with ``plt.close(fig)``. Nothing depends on the backend
(Agg included), and nothing here reads or writes files; saving is the caller's job
(``fig.savefig(path)``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import cast

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle
from matplotlib.ticker import MaxNLocator

from robustemg.data import GRID_NAMES, Segments
from robustemg.evaluation.stats import (
    TEST_MANN_WHITNEY,
    TEST_WILCOXON,
    TESTS,
    UNIT_SUBJECT,
    compare_rates,
    compare_rates_paired,
)
from robustemg.report.tables import (
    augmentation_key,
    augmentation_label,
    bootstrap_ci_table,
    rate_label,
    rate_samples,
    resolve_unit,
)

__all__ = [
    "plot_accuracy_lines",
    "plot_model_lines",
    "plot_rate_boxes",
    "plot_dropout_masks",
    "plot_confusion",
    "plot_training_curves",
    "gesture_rms",
    "plot_rms_heatmaps",
    "plot_traces",
    "plot_label_timeline",
    "plot_shift_patches",
]

DROPPED_COLOR = "tab:red"
FUNCTIONAL_COLOR = "white"


def _single_ax(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Figure, Axes]:
    if ax is None:
        fig = plt.figure(figsize=figsize, layout="constrained")
        return fig, fig.add_subplot()
    # cast: the caller's Axes' figure, a Figure unless the caller drew the Axes on a
    # SubFigure (then that is returned as it is, as _axes_grid does; not a pyplot figure).
    return cast(Figure, ax.figure), ax


def _axes_grid(
    ax: Sequence[Axes] | np.ndarray | None, n_rows: int, n_cols: int, figsize: tuple[float, float]
) -> tuple[Figure, np.ndarray]:
    """A (n_rows, n_cols) array of Axes: new ones, or the caller's, checked for count."""
    if ax is None:
        fig = plt.figure(figsize=figsize, layout="constrained")
        axes = fig.subplots(n_rows, n_cols, squeeze=False)
        return fig, axes
    axes = np.asarray(ax, dtype=object)
    if axes.size != n_rows * n_cols:
        raise ValueError(f"ax must hold {n_rows * n_cols} Axes ({n_rows} x {n_cols}), got {axes.size}")
    axes = axes.reshape(n_rows, n_cols)  # (n_rows, n_cols) whatever shape the caller passed
    return axes[0, 0].figure, axes


def _rate_from_label(label: str) -> float:
    """Test dropout rate in percent from a column label such as "10%"."""
    return float(str(label).rstrip("%"))


# ---------------------------------------------------------------- results figures


def plot_accuracy_lines(
    per_mask: pd.DataFrame,
    model: str,
    *,
    ax: Axes | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
    unit: str | None = None,
) -> Figure:
    """Accuracy against test dropout rate, one line per augmentation (paper Figs. 3, 5).

    Each point is the mean over subjects and test masks (the accuracy table), the
    band its percentile bootstrap interval resampling ``unit``, the unit of the
    significance tests (:func:`robustemg.report.tables.bootstrap_ci_table`).

    Parameters
    ----------
    per_mask : pandas.DataFrame
        Per-mask results (see :mod:`robustemg.report.tables`).
    model : str
    ax : matplotlib Axes, optional
    n_boot, seed, level, unit
        Passed to :func:`~robustemg.report.tables.bootstrap_ci_table` (``unit``
        None: subject with 2 or more subjects, else mask).

    Returns
    -------
    matplotlib.figure.Figure
        One line (and one band) per augmentation, in table order.
    """
    ci = bootstrap_ci_table(per_mask, model, n_boot=n_boot, seed=seed, level=level, unit=unit)
    fig, ax = _single_ax(ax, (6.0, 4.0))
    rates = list(dict.fromkeys(ci.columns.get_level_values(0)))
    x = np.array([_rate_from_label(r) for r in rates])  # (n_rates,) in percent
    for row in ci.index:
        mean = ci.loc[row, [(r, "mean") for r in rates]].to_numpy(dtype=float)
        low = ci.loc[row, [(r, "low") for r in rates]].to_numpy(dtype=float)
        high = ci.loc[row, [(r, "high") for r in rates]].to_numpy(dtype=float)
        (line,) = ax.plot(x, mean, marker="o", label=row)
        ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xticks(x, rates)
    ax.set_xlabel("test dropout rate")
    ax.set_ylabel(f"accuracy ({level:.0%} bootstrap CI over {ci.attrs['unit']}s)")
    ax.set_ylim(0.0, 1.0)
    ax.set_title(model)
    ax.grid(alpha=0.3)
    ax.legend(title="training", fontsize="small")
    return fig


def plot_rate_boxes(
    per_mask: pd.DataFrame,
    model: str,
    augmentation: object = "combined",
    *,
    ax: Axes | None = None,
    baseline: float = 0.0,
    unit: str | None = None,
    test: str = TEST_MANN_WHITNEY,
) -> Figure:
    """Accuracy distribution at each test rate, with significance markers (Figs. 4, 6).

    A box per rate holds the values of the statistical unit the test uses: one per
    subject (its mean over test masks) or one per test mask (averaged over
    subjects). Above each non-baseline box is the marker of its Bonferroni-corrected
    test against the baseline (:func:`robustemg.evaluation.stats.compare_rates`, or
    :func:`robustemg.evaluation.stats.compare_rates_paired` for ``test="wilcoxon"``).

    Parameters
    ----------
    unit : {"subject", "mask"} or None
        None: subject with 2 or more subjects, else mask.
    test : {"mann-whitney", "wilcoxon"}
        The signed-rank test needs the subject unit.

    Returns
    -------
    matplotlib.figure.Figure
        One box (a patch) per rate and one marker text per compared rate; the title
        names the unit and the test.
    """
    unit = resolve_unit(per_mask, model, unit)
    if test not in TESTS:
        raise ValueError(f"test must be one of {list(TESTS)}, got {test!r}")
    if test == TEST_WILCOXON and unit != UNIT_SUBJECT:
        raise ValueError(f"the paired signed-rank test needs unit 'subject', got unit {unit!r}")
    samples = rate_samples(per_mask, model, augmentation, unit=unit)
    compare = compare_rates_paired if test == TEST_WILCOXON else compare_rates
    comparisons = compare(samples, baseline=baseline)
    fig, ax = _single_ax(ax, (6.0, 4.0))
    rates = list(samples)
    positions = np.arange(len(rates))
    ax.boxplot(
        [samples[r] for r in rates],
        positions=positions,
        widths=0.6,
        patch_artist=True,
        boxprops={"facecolor": "tab:blue", "alpha": 0.5},
        medianprops={"color": "black"},
    )
    for position, rate in zip(positions, rates, strict=True):
        if rate in comparisons.index:
            top = float(np.max(samples[rate]))
            ax.text(float(position), top + 0.02, comparisons.loc[rate, "marker"], ha="center", va="bottom")
    ax.set_xticks(positions, [rate_label(r) for r in rates])
    ax.set_xlabel("test dropout rate")
    if unit == UNIT_SUBJECT:
        ax.set_ylabel("accuracy per subject (mean over test masks)")
    else:
        ax.set_ylabel("accuracy per test mask (mean over subjects)")
    ax.set_ylim(0.0, 1.08)
    label = augmentation_label(augmentation_key(augmentation))
    ax.set_title(f"{model}, {label}: unit {unit}, {TESTS[test]}", fontsize="medium")
    ax.grid(axis="y", alpha=0.3)
    return fig


def plot_dropout_masks(
    masks_by_rate: Mapping[float, np.ndarray], *, ax: Sequence[Axes] | None = None
) -> Figure:
    """The electrode grid at each dropout rate (paper Fig. 1).

    Parameters
    ----------
    masks_by_rate : mapping float -> bool ndarray, shape (rows, cols)
        One mask per rate, True = dropped (e.g. ``banks.test[rate][0, 0]``).
    ax : sequence of Axes, optional
        One per rate, in the mapping's order.

    Returns
    -------
    matplotlib.figure.Figure
        One panel per rate; each electrode a circle patch, white = functional,
        red = dropped; the title gives the rate and the number dropped.
    """
    if len(masks_by_rate) == 0:
        raise ValueError("masks_by_rate is empty; expected at least one rate")
    masks = {}
    for rate, mask in masks_by_rate.items():
        array = np.asarray(mask)
        if array.ndim != 2 or array.dtype != np.bool_:
            raise ValueError(
                f"masks_by_rate[{rate}] must be a 2-D bool array (rows, cols), got {array.dtype} {array.shape}"
            )
        masks[rate] = array
    fig, axes = _axes_grid(ax, 1, len(masks), (2.2 * len(masks), 2.6))
    for panel, (rate, mask) in zip(axes[0], masks.items(), strict=True):
        n_rows, n_cols = mask.shape
        for r in range(n_rows):
            for c in range(n_cols):
                # Row 0 at the top, as the grid is printed.
                panel.add_patch(
                    Circle(
                        (c, n_rows - 1 - r),
                        0.38,
                        facecolor=DROPPED_COLOR if mask[r, c] else FUNCTIONAL_COLOR,
                        edgecolor="black",
                        linewidth=0.8,
                    )
                )
        panel.set_xlim(-0.6, n_cols - 0.4)
        panel.set_ylim(-0.6, n_rows - 0.4)
        panel.set_aspect("equal")
        panel.set_axis_off()
        panel.set_title(f"{rate_label(rate)} ({int(mask.sum())} dropped)", fontsize="small")
    return fig


def plot_confusion(
    cm: np.ndarray,
    labels: Sequence[str] | None = None,
    *,
    ax: Axes | None = None,
    normalize: bool = True,
) -> Figure:
    """A confusion matrix as an image, rows = true class, columns = predicted.

    Parameters
    ----------
    cm : ndarray, shape (n_classes, n_classes)
        Counts; row i, column j = windows of class i predicted as j.
    labels : sequence of str, optional
        Class names for the ticks (length n_classes).
    normalize : bool, default True
        Show each row as fractions of its total (the per-class recall on the
        diagonal); a row without windows stays 0.

    Returns
    -------
    matplotlib.figure.Figure
        One image and its colour bar; the title gives the overall accuracy
        (trace / total of the counts).
    """
    cm = np.asarray(cm, dtype=np.float64)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1]:
        raise ValueError(f"cm must be a square matrix (n_classes, n_classes), got shape {cm.shape}")
    n_classes = cm.shape[0]
    if labels is not None and len(labels) != n_classes:
        raise ValueError(f"labels must have {n_classes} entries (one per class), got {len(labels)}")
    total = cm.sum()
    accuracy = np.trace(cm) / total if total > 0 else float("nan")
    if normalize:
        totals = cm.sum(axis=1, keepdims=True)  # (n_classes, 1)
        cm = np.divide(cm, totals, out=np.zeros_like(cm), where=totals > 0)
    fig, ax = _single_ax(ax, (5.5, 4.5))
    image = ax.imshow(cm, cmap="viridis", vmin=0.0, vmax=1.0 if normalize else None)
    fig.colorbar(image, ax=ax, label="fraction of true class" if normalize else "windows")
    if labels is not None:
        ax.set_xticks(np.arange(n_classes), labels, rotation=90, fontsize="x-small")
        ax.set_yticks(np.arange(n_classes), labels, fontsize="x-small")
    ax.set_xlabel("predicted gesture")
    ax.set_ylabel("true gesture")
    ax.set_title(f"accuracy {accuracy:.3f} ({int(total)} windows)")
    return fig


def plot_training_curves(history: pd.DataFrame, *, ax: Sequence[Axes] | None = None) -> Figure:
    """Loss, accuracy and learning rate per epoch.

    Parameters
    ----------
    history : pandas.DataFrame
        Columns ``epoch``, ``train_loss``, ``train_acc``, ``lr``; optional
        ``val_acc`` and ``val_loss`` (drawn when they have a value).
    ax : sequence of 3 Axes, optional

    Returns
    -------
    matplotlib.figure.Figure
        Three panels: loss, accuracy, learning rate (log scale when positive).
    """
    required = ["epoch", "train_loss", "train_acc", "lr"]
    missing = [c for c in required if c not in history.columns]
    if missing:
        raise ValueError(f"history lacks columns {missing}; expected {required}, got {list(history.columns)}")
    # val_acc is None when there is no validation set: coerce to NaN.
    numeric = history.apply(lambda column: pd.to_numeric(column, errors="coerce"))
    fig, axes = _axes_grid(ax, 1, 3, (11.0, 3.2))
    loss_ax, acc_ax, lr_ax = axes[0]
    epoch = numeric["epoch"].to_numpy()
    loss_ax.plot(epoch, numeric["train_loss"], marker=".", label="train")
    acc_ax.plot(epoch, numeric["train_acc"], marker=".", label="train")
    for name, panel in (("val_loss", loss_ax), ("val_acc", acc_ax)):
        if name in numeric.columns and numeric[name].notna().any():
            panel.plot(epoch, numeric[name], marker=".", label="validation")
    lr_ax.plot(epoch, numeric["lr"], marker=".")
    if (numeric["lr"] > 0).all():
        lr_ax.set_yscale("log")
    for panel, title in ((loss_ax, "loss"), (acc_ax, "accuracy"), (lr_ax, "learning rate")):
        panel.set_xlabel("epoch")
        panel.xaxis.set_major_locator(MaxNLocator(integer=True))
        panel.set_title(title)
        panel.grid(alpha=0.3)
    loss_ax.legend(fontsize="small")
    acc_ax.legend(fontsize="small")
    return fig


# ------------------------------------------------------------------- data figures


def gesture_rms(segments: Segments) -> np.ndarray:
    """Root mean square of each electrode per gesture, over the labelled samples.

    Parameters
    ----------
    segments : robustemg.data.Segments
        ``emg`` of shape (n_segments, n_grids, n_samples, rows, cols); context samples are
        left out.

    Returns
    -------
    ndarray of float64, shape (max gesture + 1, n_grids, rows, cols)
        Over all segments of a gesture and their samples; NaN for a gesture with no
        segment.
    """
    context = segments.context_samples
    n_gestures = int(segments.gesture.max()) + 1
    rms = np.full((n_gestures, segments.n_grids) + segments.emg.shape[3:], np.nan)
    for g in range(n_gestures):
        index = np.flatnonzero(segments.gesture == g)
        if index.size == 0:
            continue
        # One gesture at a time: squaring the whole subject would double its memory.
        labelled = segments.emg[index, :, context : segments.n_samples - context]
        rms[g] = np.sqrt(np.mean(np.square(labelled, dtype=np.float64), axis=(0, 2)))
    return rms


def plot_rms_heatmaps(
    rms: np.ndarray,
    gestures: Sequence[int] | None = None,
    *,
    grid_names: Sequence[str] | None = None,
    ax: np.ndarray | Sequence[Axes] | None = None,
) -> Figure:
    """RMS of every electrode as a heat map, one row per gesture, one column per grid.

    Parameters
    ----------
    rms : ndarray, shape (n_gestures, n_grids, rows, cols)
        E.g. :func:`gesture_rms`.
    gestures : sequence of int, optional
        0-based gesture indices to show (titled 1-based, as in the database);
        default the first min(4, n_gestures).
    grid_names : sequence of str, optional
        One per grid (default: extensors, flexors for two grids, else grid 1, grid 2, ...).
    ax : array of Axes, shape (n_shown, n_grids), optional

    Returns
    -------
    matplotlib.figure.Figure
        n_shown x n_grids images on one shared colour scale, and one colour bar.
    """
    rms = np.asarray(rms, dtype=np.float64)
    if rms.ndim != 4:
        raise ValueError(f"rms must have shape (n_gestures, n_grids, rows, cols), got {rms.shape}")
    n_gestures, n_grids = rms.shape[:2]
    if grid_names is None:
        grid_names = GRID_NAMES if n_grids == len(GRID_NAMES) else [f"grid {g + 1}" for g in range(n_grids)]
    if len(grid_names) != n_grids:
        raise ValueError(f"grid_names must have {n_grids} entries (one per grid), got {list(grid_names)}")
    shown = list(range(min(4, n_gestures))) if gestures is None else [int(g) for g in gestures]
    bad = [g for g in shown if not 0 <= g < n_gestures]
    if bad or not shown:
        raise ValueError(f"gestures must be non-empty indices in [0, {n_gestures}), got {shown}")
    selected = rms[shown]  # (n_shown, n_grids, rows, cols)
    vmin, vmax = np.nanmin(selected), np.nanmax(selected)
    fig, axes = _axes_grid(ax, len(shown), n_grids, (2.6 * n_grids + 1.0, 2.4 * len(shown)))
    image = None
    for i, g in enumerate(shown):
        for k in range(n_grids):
            panel = axes[i, k]
            image = panel.imshow(selected[i, k], cmap="magma", vmin=vmin, vmax=vmax)
            panel.set_title(f"gesture {g + 1}, {grid_names[k]}", fontsize="small")
            panel.set_xticks([])
            panel.set_yticks([])
    # Drawn: shown is non-empty (checked above) and a grid of no column fails in _axes_grid.
    assert image is not None
    fig.colorbar(image, ax=list(axes.ravel()), label="RMS", shrink=0.8)
    return fig


def _trace_channels(
    data: np.ndarray, name: str, electrodes: Sequence[tuple[int, int, int]] | None
) -> tuple[np.ndarray, list[str] | None]:
    """(n_samples, n_channels) from a 1-D, 2-D or (n_grids, n_samples, rows, cols) array."""
    if data.ndim == 4:
        n_grids = data.shape[0]
        chosen = list(electrodes) if electrodes is not None else [(g, 3, 3) for g in range(n_grids)]
        try:
            columns = [data[g, :, r, c] for g, r, c in chosen]
        except (IndexError, ValueError) as error:
            raise ValueError(
                f"electrodes must be (grid, row, col) within {name}'s shape {data.shape}, got {chosen}"
            ) from error
        names = [GRID_NAMES[g] if g < len(GRID_NAMES) else f"grid {g}" for g, _, _ in chosen]
        labels = [f"{n} r{r} c{c}" for n, (_, r, c) in zip(names, chosen, strict=True)]
        return np.stack(columns, axis=1), labels  # (n_samples, n_channels)
    if data.ndim not in (1, 2) or data.shape[0] == 0:
        raise ValueError(
            f"{name} must have shape (n_samples,), (n_samples, n_channels) or "
            f"(n_grids, n_samples, rows, cols), got {data.shape}"
        )
    return data.reshape(data.shape[0], -1), None  # (n_samples, n_channels)


def plot_traces(
    raw: np.ndarray,
    filtered: np.ndarray | None,
    fs: float,
    *,
    electrodes: Sequence[tuple[int, int, int]] | None = None,
    channel_labels: Sequence[str] | None = None,
    ax: Sequence[Axes] | None = None,
) -> Figure:
    """A few channels before and after preprocessing, stacked with a vertical offset.

    Parameters
    ----------
    raw : ndarray, shape (n_samples,), (n_samples, n_channels) or (n_grids, n_samples, rows, cols)
        One segment, e.g. ``segments.emg[0]`` (the 4-D form, from which
        ``electrodes`` are picked).
    filtered : ndarray or None
        The same in the same layout after filtering (it may be shorter, e.g. context
        cropped); None draws the raw panel only.
    fs : float
        Sampling rate in Hz (time axis in seconds).
    electrodes : sequence of (grid, row, col), optional
        Channels to draw from 4-D input; default electrode (3, 3) of every grid.
    channel_labels : sequence of str, optional
        One per channel (default "extensors r3 c3", ... for 4-D input, else 0, 1, ...).
    ax : sequence of Axes, optional
        One per panel (1 without ``filtered``, 2 with).

    Returns
    -------
    matplotlib.figure.Figure
        A "raw" and a "filtered" panel with one line per channel each.
    """
    if fs is None or not fs > 0:
        raise ValueError(f"fs must be > 0 Hz, got {fs}")
    panels = []
    labels = None
    for name, data in (("raw", raw), ("filtered", filtered)):
        if data is None:
            continue
        channels, default_labels = _trace_channels(np.asarray(data, dtype=np.float64), name, electrodes)
        panels.append((name, channels))
        labels = labels or default_labels
    n_channels = panels[0][1].shape[1]
    if any(data.shape[1] != n_channels for _, data in panels):
        raise ValueError(f"raw and filtered must have the same channels, got {[d.shape for _, d in panels]}")
    if channel_labels is not None:
        labels = list(channel_labels)
    labels = labels or [str(ch) for ch in range(n_channels)]
    if len(labels) != n_channels:
        raise ValueError(f"channel_labels must have {n_channels} entries, got {len(labels)}")
    fig, axes = _axes_grid(ax, len(panels), 1, (8.0, 1.0 + 0.6 * n_channels * len(panels)))
    for panel, (name, data) in zip(axes[:, 0], panels, strict=True):
        # Offset by four standard deviations of the widest channel so that the
        # channels do not overlap.
        spacing = 4.0 * float(np.max(np.std(data, axis=0))) or 1.0
        time_s = np.arange(data.shape[0]) / fs
        for ch in range(n_channels):
            panel.plot(time_s, data[:, ch] - ch * spacing, linewidth=0.6)
        panel.set_yticks(-spacing * np.arange(n_channels), labels)
        panel.set_title(name)
        panel.set_xlabel("time (s)")
    return fig


def plot_label_timeline(
    labels: Mapping[str, np.ndarray] | np.ndarray,
    fs: float,
    *,
    duration_s: float = 1.2,
    window_labels: str | None = None,
    time_range_s: tuple[float, float] | None = None,
    ax: Axes | None = None,
) -> Figure:
    """Per-sample gesture labels over the session, with the transient window of each movement.

    The shaded spans are what the loader keeps: ``round(duration_s * fs)`` samples
    from the first sample of each labelled movement segment (a run of one non-zero
    label, :func:`robustemg.data.loader.label_runs`).

    Parameters
    ----------
    labels : mapping str -> ndarray of shape (n_samples,), or ndarray (n_samples,)
        Label vectors, 0 = rest (e.g. ``{"class": ..., "adjusted_class": ...}``).
    fs : float
        Sampling rate in Hz.
    duration_s : float, default 1.2
        Length of the transient window.
    window_labels : str, optional
        Which vector defines the segments; default ``"adjusted_class"`` when given,
        else the first.
    time_range_s : (float, float), optional
        Part of the session to show, in seconds (default all of it).
    ax : Axes, optional

    Returns
    -------
    matplotlib.figure.Figure
        One step line per label vector and one shaded span per movement segment
        that starts in the shown range.
    """
    from robustemg.data.loader import label_runs
    from robustemg.data.windows import seconds_to_samples

    if not fs > 0:
        raise ValueError(f"fs must be > 0 Hz, got {fs}")
    vectors = {"label": labels} if isinstance(labels, np.ndarray) else dict(labels)
    if not vectors:
        raise ValueError("labels is empty; expected at least one label vector")
    vectors = {name: np.asarray(v).reshape(-1) for name, v in vectors.items()}  # (n_samples,) each
    sizes = {name: v.size for name, v in vectors.items()}
    if len(set(sizes.values())) != 1 or 0 in sizes.values():
        raise ValueError(f"label vectors must be non-empty and equally long, got lengths {sizes}")
    if window_labels is None:
        window_labels = "adjusted_class" if "adjusted_class" in vectors else next(iter(vectors))
    if window_labels not in vectors:
        raise ValueError(f"window_labels {window_labels!r} is not one of {list(vectors)}")
    n_samples = next(iter(sizes.values()))
    start_s, stop_s = (0.0, n_samples / fs) if time_range_s is None else map(float, time_range_s)
    fig, ax = _single_ax(ax, (10.0, 3.0))
    for name, vector in vectors.items():
        # Only the change points: a session has millions of samples but few changes.
        changes = np.concatenate(([0], np.flatnonzero(np.diff(vector)) + 1, [n_samples - 1]))
        ax.plot(changes / fs, vector[changes], drawstyle="steps-post", linewidth=0.9, label=name)
    window = seconds_to_samples(duration_s, fs)
    cls = vectors[window_labels].astype(np.int64)
    runs = label_runs(cls, np.ones_like(cls))
    for first in runs.start:
        if start_s <= first / fs < stop_s:
            ax.axvspan(first / fs, (first + window) / fs, color="tab:orange", alpha=0.25, linewidth=0)
    ax.set_xlim(start_s, stop_s)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("gesture label")
    ax.set_title(f"labels and the {duration_s:g} s transient window of each movement ({window_labels})")
    ax.legend(fontsize="small", loc="upper right")
    return fig


def plot_shift_patches(
    grid_size: int | tuple[int, int] = 8,
    patch_size: int | tuple[int, int] = 6,
    *,
    ax: np.ndarray | Sequence[Axes] | None = None,
) -> Figure:
    """The electrode-shift patches: each patch cut from the grid (9 for 6x6 of 8x8, 3 for 14x4 of 16x4).

    Offsets come from :func:`robustemg.augmentation.masks.shift_offsets` (the one owner of that
    decision); panel (i, j) shows the patch at the i-th row offset and j-th column
    offset. Sizes are ints (square) or ``(rows, cols)``.

    Returns
    -------
    matplotlib.figure.Figure
        One panel per offset: the grid's electrodes as dots, the patch's filled, and
        one rectangle around the patch.
    """
    from robustemg.augmentation.masks import patch_shape, shift_offsets

    (n_rows, n_cols), (p, q) = patch_shape(grid_size, "grid_size"), patch_shape(patch_size, "patch_size")
    offsets = shift_offsets((n_rows, n_cols), (p, q))
    row_offsets = sorted({r for r, _ in offsets})
    col_offsets = sorted({c for _, c in offsets})
    fig, axes = _axes_grid(
        ax, len(row_offsets), len(col_offsets), (2.0 * len(col_offsets), 2.0 * len(row_offsets))
    )
    rows, cols = np.meshgrid(np.arange(n_rows), np.arange(n_cols), indexing="ij")  # (rows, cols)
    for r0, c0 in offsets:
        panel = axes[row_offsets.index(r0), col_offsets.index(c0)]
        inside = (rows >= r0) & (rows < r0 + p) & (cols >= c0) & (cols < c0 + q)
        # y = -row so that row 0 is at the top.
        panel.scatter(cols[~inside], -rows[~inside], s=12, color="lightgray")
        panel.scatter(cols[inside], -rows[inside], s=12, color="tab:blue")
        panel.add_patch(
            Rectangle(
                (c0 - 0.5, -(r0 + p - 0.5)),
                q,
                p,
                fill=False,
                edgecolor="tab:blue",
                linewidth=1.5,
            )
        )
        panel.set_xlim(-0.8, n_cols - 0.2)
        panel.set_ylim(-n_rows + 0.2, 0.8)
        panel.set_aspect("equal")
        panel.set_xticks([])
        panel.set_yticks([])
        panel.set_title(f"offset ({r0}, {c0})", fontsize="small")
    return fig


def plot_model_lines(
    per_mask: pd.DataFrame,
    augmentation: object,
    models: Sequence[str] | None = None,
    *,
    ax: Axes | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> Figure:
    """Accuracy against test dropout rate, one line per model, for one training augmentation.

    The points and bands of :func:`plot_accuracy_lines`, with the models (the networks
    and the LDA baseline) side by side instead of the augmentations.

    Parameters
    ----------
    per_mask : pandas.DataFrame
        Per-mask results (see :mod:`robustemg.report.tables`).
    augmentation : object
        Training augmentation ("0", "combined", ...).
    models : sequence of str, optional
        Default: every model of ``per_mask`` trained with ``augmentation``, sorted.
    ax : matplotlib Axes, optional
    n_boot, seed, level
        Passed to :func:`~robustemg.report.tables.bootstrap_ci_table`.

    Returns
    -------
    matplotlib.figure.Figure
        One line (and one band) per model.
    """
    key = augmentation_key(augmentation)
    label = augmentation_label(key)
    if models is None:
        models = sorted(set(per_mask.loc[[augmentation_key(a) == key for a in per_mask["augmentation"]], "model"]))
    if not models:
        raise ValueError(f"augmentation {augmentation!r}: no model in per_mask was trained with it")
    fig, ax = _single_ax(ax, (6.0, 4.0))
    for model in models:
        ci = bootstrap_ci_table(per_mask, model, n_boot=n_boot, seed=seed, level=level)
        if label not in ci.index:
            raise ValueError(f"model {model!r} has no results for augmentation {augmentation!r}")
        rates = list(dict.fromkeys(ci.columns.get_level_values(0)))
        x = np.array([_rate_from_label(r) for r in rates])  # (n_rates,) in percent
        row = ci.loc[label]
        mean, low, high = (row[[(r, stat) for r in rates]].to_numpy(dtype=float) for stat in ("mean", "low", "high"))
        (line,) = ax.plot(x, mean, marker="o", label=model)
        ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xticks(x, rates)
    ax.set_xlabel("test dropout rate")
    ax.set_ylabel(f"accuracy (mean over masks, {level:.0%} CI)")
    ax.set_ylim(0.0, 1.0)
    ax.set_title(f"models trained with {label}")
    ax.grid(alpha=0.3)
    ax.legend(title="model", fontsize="small")
    return fig
