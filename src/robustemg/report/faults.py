"""Tables and plots of the fault protocol, read from a grid's logged runs."""

from __future__ import annotations

import pandas as pd

__all__ = ["fault_table", "fault_comparison", "detector_table", "plot_fault_accuracy"]

#: Fault types in table order: the paper's dropout first.
FAULT_ORDER = ("zero", "flat", "powerline", "saturation", "motion", "noise", "intermittent", "bridge")
#: The augmentations :func:`fault_comparison` sets side by side (those present, in this order).
COMPARED_AUGMENTATIONS = ("0", "combined", "faults+combined")


def fault_table(per_mask: pd.DataFrame, model: str, augmentation: str, rates=None) -> pd.DataFrame:
    """Accuracy (mean over masks, then subjects): rows fault type (``zero`` first), columns (rate, handling)."""
    sel = per_mask[(per_mask["model"] == model) & (per_mask["augmentation"] == str(augmentation))]
    if rates is not None:
        sel = sel[sel["rate"].isin([float(r) for r in rates])]
    by_subject = sel.groupby(["fault", "rate", "handling", "subject"], sort=False)["accuracy"].mean()
    table = by_subject.groupby(["fault", "rate", "handling"], sort=False).mean().unstack(["rate", "handling"])
    order = [f for f in FAULT_ORDER if f in table.index]
    return table.loc[order].sort_index(axis=1, level=0, sort_remaining=False)


def fault_comparison(per_mask: pd.DataFrame, model: str, augmentations=COMPARED_AUGMENTATIONS,
                     rates=None) -> pd.DataFrame:
    """One model's augmentations side by side under every fault type, rate and handling.

    Parameters
    ----------
    per_mask : DataFrame
        The logged ``faults/per_mask.csv`` rows of a grid (columns model, augmentation,
        subject, fault, rate, handling, accuracy, ...).
    model : str
    augmentations : sequence of str
        The augmentations compared, in column order; those without fault results are left
        out (default: ``0``, ``combined``, ``faults+combined``).
    rates : sequence of float, optional
        Only these rates.

    Returns
    -------
    DataFrame
        Rows fault type (``zero`` first), columns (rate, handling, augmentation); accuracy
        as :func:`fault_table` (mean over masks, then subjects). Empty when none of
        ``augmentations`` has results for ``model``.
    """
    present = set(per_mask.loc[per_mask["model"] == model, "augmentation"].astype(str))
    augs = [str(a) for a in augmentations if str(a) in present]
    if not augs:
        return pd.DataFrame()
    parts = {a: fault_table(per_mask, model, a, rates) for a in augs}
    table = pd.concat(parts, axis=1, names=["augmentation"])  # columns (augmentation, rate, handling)
    table = table.reorder_levels([1, 2, 0], axis=1)
    rate_order = sorted(set(table.columns.get_level_values(0)))
    handling_order = list(dict.fromkeys(table.columns.get_level_values(1)))
    columns = [(r, h, a) for r in rate_order for h in handling_order for a in augs if (r, h, a) in table.columns]
    order = [f for f in FAULT_ORDER if f in table.index] + [f for f in table.index if f not in FAULT_ORDER]
    return table.loc[order, columns]


def detector_table(detection: pd.DataFrame) -> pd.DataFrame:
    """Precision and recall of the monitor by (model, augmentation, fault, rate) from the summed counts."""
    keys = ["model", "augmentation", *(["train_session"] if "train_session" in detection.columns else []),
            "fault", "rate"]
    sums = detection.groupby(keys, sort=False)[["tp", "fp", "fn", "tn"]].sum()
    sums["precision"] = sums["tp"] / (sums["tp"] + sums["fp"]).where(lambda v: v > 0)
    sums["recall"] = sums["tp"] / (sums["tp"] + sums["fn"]).where(lambda v: v > 0)
    sums["false_alarm_rate"] = sums["fp"] / (sums["fp"] + sums["tn"]).where(lambda v: v > 0)
    return sums[["precision", "recall", "false_alarm_rate"]]


def plot_fault_accuracy(per_mask: pd.DataFrame, model: str, augmentation: str):
    """One panel per handling: accuracy against rate, one line per fault type."""
    import matplotlib.pyplot as plt

    sel = per_mask[(per_mask["model"] == model) & (per_mask["augmentation"] == str(augmentation))]
    handlings = list(dict.fromkeys(sel["handling"]))
    fig, axes = plt.subplots(1, len(handlings), figsize=(3.2 * len(handlings), 3.2), sharey=True, squeeze=False)
    for ax, handling in zip(axes[0], handlings, strict=True):
        part = sel[sel["handling"] == handling]
        for fault, rows in part.groupby("fault", sort=False):
            mean = rows.groupby("rate")["accuracy"].mean()
            ax.plot(100 * mean.index, mean.to_numpy(), marker="o", label=fault,
                    linestyle="--" if fault == "zero" else "-", color="black" if fault == "zero" else None)
        ax.set_title(handling)
        ax.set_xlabel("faulty electrodes (%)")
    axes[0, 0].set_ylabel("accuracy")
    axes[0, -1].legend(fontsize=7, loc="best")
    fig.suptitle(f"{model}, augmentation {augmentation}: contact faults")
    fig.tight_layout()
    return fig


def plot_fault_examples(segments, prepared, monitor, *, segment: int = 0, electrode=(0, 3, 3),
                        rate: float = 0.25, seed: int = 0, derivation=None, contacts=None, ranges=None):
    """One faulted segment per fault type: raw, after preprocessing, and the monitor's flags.

    Parameters
    ----------
    segments : Segments
        Raw segments (mV) with their context, e.g. the run's test repetitions.
    prepared : PreparedSubject
        The run's band and z-score statistics.
    monitor : QualityMonitor
        Fitted on the training repetitions.
    segment : int
        Which segment to show.
    electrode : (grid, row, col)
        The electrode shown; it is faulty in every row, with ``rate`` of the
        other electrodes of the 8 x 8 grids drawn at random (seeded).
    derivation, contacts : optional
        As :func:`robustemg.faults.protocol.evaluate_faults`: the recording's
        contact->channel matrix and, where known, the contacts behind
        ``segments`` (shape of ``segments.emg``).

    Returns
    -------
    matplotlib.figure.Figure
        One row per fault type: the raw trace (clean in grey), the prepared
        (z-scored, rectified) trace, and the electrode's flags (shaded, with
        the criterion's name) over the segment.
    """
    import matplotlib.pyplot as plt
    import numpy as np

    from ..faults.injection import FAULT_TYPES, inject_fault
    from ..faults.quality import CRITERIA
    from ..preprocessing.prepare import apply_zscore, bandpass

    g, r, c = electrode
    rng = np.random.default_rng(seed)
    mask = rng.random((segments.n_grids, *segments.emg.shape[-2:])) < rate  # the whole grids
    mask[g, r, c] = True
    one = segments.select(np.array([segment]))
    one_contacts = None if contacts is None else np.asarray(contacts)[segment : segment + 1]
    ctx, fs = one.context_samples, one.fs
    t_raw = (np.arange(one.n_samples) - ctx) / fs
    t_pre = np.arange(one.labelled_samples) / fs
    fig, axes = plt.subplots(len(FAULT_TYPES), 2, figsize=(11, 1.6 * len(FAULT_TYPES)), sharex=True)
    for row, fault in zip(axes, FAULT_TYPES, strict=True):
        faulted = inject_fault(one.emg, fault, mask, fs=fs, seed=seed, derivation=derivation,
                               contacts=one_contacts, ranges=ranges)
        z = apply_zscore(bandpass(faulted.emg, fs, **prepared.filter_kwargs, crop_samples=ctx),
                         prepared.mean, prepared.std)
        if fault == "zero":
            z = np.where(faulted.affected[:, None], np.float32(0), z)  # the dropout acts after preprocessing
        report = monitor.score(faulted.emg)
        row[0].plot(t_raw, one.emg[0, g, :, r, c], color="0.7", lw=0.6, label="clean")
        row[0].plot(t_raw, faulted.emg[0, g, :, r, c], lw=0.6, label=fault)
        row[0].set_ylabel(f"{fault}\nmV", fontsize=8)
        row[1].plot(t_pre, np.abs(z[0, g, :, r, c]), lw=0.6)
        row[1].set_ylabel("z-score, rectified", fontsize=7)
        w = report.window_samples
        for j in np.flatnonzero(report.bad[0, :, g, r, c]):
            start, stop = ((j + 1) * w - ctx) / fs, ((j + 2) * w - ctx) / fs
            for ax in row:
                ax.axvspan(start, stop, color="tab:red", alpha=0.15, lw=0)
        crit = report.criterion[0, :, g, r, c]
        named = [CRITERIA[k - 1] for k in np.unique(crit[crit > 0])]
        row[1].set_title(f"flagged: {', '.join(named) if named else 'never'}", fontsize=8, loc="right")
    axes[-1, 0].set_xlabel("s from the segment start (context before 0)")
    axes[-1, 1].set_xlabel("s")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"electrode {electrode} of segment {segment}: raw (left), prepared (right); "
                 "red: the monitor's flags")
    fig.tight_layout()
    return fig
