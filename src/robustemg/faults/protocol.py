"""The fault protocol: accuracy of a trained model when contacts really fail.

For each fault type (:mod:`robustemg.faults.injection`) x test dropout rate x test
mask (the dropout protocol's ring-stratified masks, so every figure sits
beside the paper's zero-dropout one) x shift offset, the mask's electrodes of
the raw test segments (mV, with their filter context) are faulted, the
faulted segments go through the run's preprocessing (the same band-pass, the
training z-score statistics), and the model is scored in sequence mode as in
:func:`robustemg.evaluation.protocol.evaluate_dropout` under five handlings:

``none``
    the faulted signal as it is;
``oracle-zero`` / ``oracle-interpolate``
    the truly affected channels (the oracle mask) zeroed or interpolated
    from their live neighbours (:func:`robustemg.faults.mitigation.mitigate`);
``detect-zero`` / ``detect-interpolate``
    the same with the quality monitor's causal per-window flags
    (:class:`robustemg.faults.quality.QualityMonitor`, fitted on the training
    repetitions' raw signal), so detection errors and mitigation errors are
    told apart.

The ``zero`` fault is the paper's dropout (the channel is zero after
preprocessing); with ``oracle-zero`` it is :func:`evaluate_dropout` exactly
(the same inputs in the same batches).

A mask selects contacts. On a differential recording a contact fault reaches
both channels that share the contact: at the contact itself where its signal
is known (a synthetic subject: :func:`raw_test_contacts`), else through the
derivation (the database; see :func:`robustemg.faults.injection.inject_fault`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
import torch

from ..augmentation.masks import MaskBanks, resolve_offsets
from ..data import Segments
from ..data.windows import n_windows
from ..evaluation.protocol import _check_inputs, _model_device, check_patch_inputs
from ..models.decoder import Decoder
from ..preprocessing.prepare import PreparedSubject, apply_zscore, bandpass
from .injection import FAULT_TYPES, FaultRanges, check_fault_type, inject_fault
from .mitigation import HANDLINGS, mitigate
from .quality import QualityMonitor, QualityThresholds

__all__ = ["FaultResult", "evaluate_faults", "fault_metric_name", "DEFAULT_FAULT_RATES"]

#: Rates of the fault protocol unless given (0% is the clean run, ``acc_0``).
DEFAULT_FAULT_RATES = (0.1, 0.25, 0.5, 0.75)


def fault_metric_name(fault: str, rate: float, handling: str) -> str:
    """``fault_powerline_25_detect-zero`` (rate in percent)."""
    return f"fault_{fault}_{round(rate * 100):d}_{handling}"


@dataclass
class FaultResult:
    """Accuracies and detector counts of one model on one subject.

    Attributes
    ----------
    per_mask : pandas.DataFrame
        Columns ``subject, fault, rate, mask, handling, accuracy, n_windows``.
    detection : pandas.DataFrame
        Columns ``subject, fault, rate, mask, tp, fp, fn, tn``: the monitor's
        flags (after hysteresis) in the windows of the labelled part, over
        all electrodes of the grids and all offsets, against the oracle mask.
    """

    per_mask: pd.DataFrame
    detection: pd.DataFrame

    def accuracy_table(self) -> pd.DataFrame:
        """Mean accuracy, rows (fault, rate), columns handling."""
        return self.per_mask.pivot_table(
            index=["fault", "rate"], columns="handling", values="accuracy", aggfunc="mean", sort=False
        )

    def detector_table(self) -> pd.DataFrame:
        """Precision and recall per (fault, rate), from the summed counts."""
        sums = self.detection.groupby(["fault", "rate"], sort=False)[["tp", "fp", "fn", "tn"]].sum()
        sums["precision"] = sums["tp"] / (sums["tp"] + sums["fp"]).where(lambda v: v > 0)
        sums["recall"] = sums["tp"] / (sums["tp"] + sums["fn"]).where(lambda v: v > 0)
        sums["false_alarm_rate"] = sums["fp"] / (sums["fp"] + sums["tn"]).where(lambda v: v > 0)
        return sums

    def metrics(self) -> dict[str, float]:
        """``fault_<fault>_<pct>_<handling>`` accuracies and ``..._precision``/``_recall``."""
        out = {
            fault_metric_name(f, r, h): float(a)
            for (f, r, h), a in self.per_mask.groupby(["fault", "rate", "handling"])["accuracy"].mean().items()
        }
        for (f, r), row in self.detector_table().iterrows():
            for key in ("precision", "recall"):
                if np.isfinite(row[key]):
                    out[f"fault_{f}_{round(r * 100):d}_{key}"] = float(row[key])
        return out


def _check_handlings(handlings: Sequence[str]) -> tuple[str, ...]:
    handlings = tuple(handlings)
    bad = [h for h in handlings if h not in HANDLINGS]
    if bad or not handlings:
        raise ValueError(f"handlings={list(handlings)}: expected a non-empty subset of {list(HANDLINGS)}")
    return handlings


def _preprocess(raw: np.ndarray, prepared: PreparedSubject, fs: float, context: int) -> np.ndarray:
    """Band-pass with the context cropped, z-score with the training statistics (signed)."""
    band = bandpass(raw, fs, **prepared.filter_kwargs, crop_samples=context)
    return apply_zscore(band, prepared.mean, prepared.std, out=band)


def _seed(seed: int, *parts: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([seed, *parts])


@torch.inference_mode()
def evaluate_faults(
    model: Decoder,
    raw_test: Segments,
    prepared: PreparedSubject,
    banks: MaskBanks,
    *,
    window_samples: int,
    step_samples: int,
    monitor: QualityMonitor | None = None,
    faults: Sequence[str] = FAULT_TYPES,
    rates: Sequence[float] = DEFAULT_FAULT_RATES,
    n_masks: int | None = None,
    offsets: str | Sequence[tuple[int, int]] = "center",
    handlings: Sequence[str] = HANDLINGS,
    ranges: FaultRanges | None = None,
    derivation: np.ndarray | None = None,
    contacts: np.ndarray | None = None,
    seed: int = 0,
    batch_size: int = 16,
    progress: bool = False,
) -> FaultResult:
    """Score a trained model under every fault type, rate, mask and handling.

    Parameters
    ----------
    model : Decoder
        Trained CNN3D, CapsNet3D or fitted LDA (any module with ``forward_windows``); put
        in eval mode here and its mode restored on every exit (an exception included).
    raw_test : Segments
        The raw test segments (mV) with their context, in the order of
        ``prepared.test``; ``emg`` shape ``(n_segments, n_grids, n_samples, rows, cols)``.
    prepared : PreparedSubject
        The run's prepared subject: its test split (for the ``zero`` fault),
        its band and z-score statistics.
    banks : MaskBanks
        The test masks, ``banks.test[rate]`` of shape ``(n_masks, n_grids, p, q)`` (the
        model's patch).
    window_samples, step_samples : int
        Window geometry.
    monitor : QualityMonitor, optional
        Fitted on the training repetitions' raw signal; needed by the
        ``detect-*`` handlings.
    faults : sequence of str
        Fault types, from :data:`robustemg.faults.injection.FAULT_TYPES`.
    rates : sequence of float
        Rates whose bank masks select the faulty electrodes.
    n_masks : int, optional
        Only the first ``n_masks`` masks of each rate (a CPU budget).
    offsets : "all", "center" or list of (row, col)
        Shift patches scored.
    handlings : sequence of str
        From :data:`robustemg.faults.mitigation.HANDLINGS`.
    ranges : FaultRanges, optional
        Fault parameter ranges.
    derivation : ndarray, shape (n_channels, n_channels), optional
        Contact->channel matrix of a differential recording: a mask selects
        contacts and each reaches the channels that share it.
    contacts : ndarray, shape of ``raw_test.emg``, optional
        The monopolar contact signals behind ``raw_test`` where they exist
        (a synthetic subject, :func:`robustemg.simulation.synthetic.file_contacts`):
        a fault then replaces what the contact measures (a ``flat`` contact
        loses its EMG) and the channels are derived again; without them,
        what a fault adds is applied through ``derivation``
        (see :func:`robustemg.faults.injection.inject_fault`).
    seed : int
        Seed of the faults' parameters (one stream per fault, rate, mask, offset).
    batch_size : int
        Segments per forward pass, as :func:`evaluate_dropout`.
    progress : bool
        tqdm bar over (fault, rate, mask).

    Returns
    -------
    FaultResult
    """
    test = prepared.test
    _check_inputs(model, test, window_samples)
    for f in faults:
        check_fault_type(f, "faults")
    handlings = _check_handlings(handlings)
    if any(h.startswith("detect") for h in handlings) and monitor is None:
        raise ValueError("monitor: the detect-* handlings need a fitted QualityMonitor")
    ctx = raw_test.context_samples
    if raw_test.n_segments != test.n_segments or not np.array_equal(raw_test.gesture, test.gesture):
        raise ValueError(
            f"raw_test: {raw_test.n_segments} segments whose gestures do not match the "
            f"{test.n_segments} prepared test segments (expected the same segments, in order)"
        )
    if raw_test.labelled_samples != test.n_samples:
        raise ValueError(
            f"raw_test: {raw_test.labelled_samples} labelled samples per segment, expected "
            f"{test.n_samples} like the prepared test segments"
        )
    if contacts is not None and np.shape(contacts) != raw_test.emg.shape:
        raise ValueError(
            f"contacts: shape {np.shape(contacts)}, expected raw_test.emg's {raw_test.emg.shape}"
        )
    if n_masks is not None and (int(n_masks) != n_masks or n_masks < 1):
        raise ValueError(f"n_masks={n_masks!r}: expected a positive integer or None")
    device = _model_device(model)
    # The decoder's input: rectified for the networks, signed for the LDA.
    rectify = np.abs if getattr(model, "rectified_input", True) else np.asarray
    pr, pc = check_patch_inputs(model, test, banks)
    grid = raw_test.emg.shape[-2:]
    offsets = resolve_offsets(offsets, grid, (pr, pc))
    n_win = n_windows(test.n_samples, window_samples, step_samples)
    n_seg, n_grids = test.n_segments, test.n_grids
    fs = raw_test.fs
    gesture = torch.from_numpy(test.gesture).to(device)
    clean_z = _preprocess(raw_test.emg, prepared, fs, ctx)  # (S, G, T, rows, cols), signed
    plan = []
    for rate in rates:
        rate = float(rate)
        if rate not in banks.test:
            raise ValueError(f"rate {rate} has no test masks in the bank (has {sorted(banks.test)})")
        masks = np.asarray(banks.test[rate], dtype=bool)
        n_bank = len(masks) if n_masks is None else min(int(n_masks), len(masks))
        plan.append((rate, n_bank, masks[:1] if rate == 0.0 else masks[:n_bank]))
    from tqdm.auto import tqdm

    bar = tqdm(total=len(faults) * sum(len(m) for *_, m in plan), desc="fault protocol", unit="mask",
               disable=not progress, mininterval=1.0)
    was_training = model.training
    try:
        model.eval()
        rows: list[dict] = []
        det_rows: list[dict] = []
        w_det = monitor.window_samples if monitor is not None else 1
        # Monitor windows wholly inside the labelled part (their flags are scored).
        first_win = -(-ctx // w_det)
        last_win = (ctx + test.n_samples) // w_det
        masks_per_pass = max(1, batch_size // n_seg)
        for fi, fault in enumerate(faults):
            for ri, (rate, n_bank, masks) in enumerate(plan):
                correct = {h: np.zeros(len(masks), dtype=np.int64) for h in handlings}
                counts = np.zeros((len(masks), 4), dtype=np.int64)
                for m0 in range(0, len(masks), masks_per_pass):
                    chunk = masks[m0 : m0 + masks_per_pass]
                    for oi, (r, c) in enumerate(offsets):
                        inputs: dict[str, list[np.ndarray]] = {h: [] for h in handlings}
                        for j, patch_mask in enumerate(chunk):
                            grid_mask = np.zeros((n_grids, *grid), dtype=bool)  # the mask on the whole grids
                            grid_mask[:, r : r + pr, c : c + pc] = patch_mask
                            faulted = inject_fault(
                                raw_test.emg, fault, grid_mask, fs=fs, ranges=ranges, derivation=derivation,
                                contacts=contacts, seed=_seed(seed, fi, ri, m0 + j, oi).generate_state(1)[0],
                            )
                            affected = faulted.affected
                            z = clean_z if fault == "zero" else _preprocess(faulted.emg, prepared, fs, ctx)
                            if fault == "zero":
                                z = np.where(affected[:, None], np.float32(0), z)
                            detected = None
                            if monitor is not None and any(h.startswith("detect") for h in handlings):
                                report = monitor.score(faulted.emg)
                                bad_w = report.bad[:, first_win:last_win]  # (S, n, G, rows, cols)
                                truth = np.broadcast_to(affected, bad_w.shape)
                                counts[m0 + j] += [
                                    (bad_w & truth).sum(), (bad_w & ~truth).sum(),
                                    (~bad_w & truth).sum(), (~bad_w & ~truth).sum(),
                                ]
                                detected = report.sample_mask(raw_test.n_samples, start=ctx)[:, :, : test.n_samples]
                            keep_patch = ~affected[:, r : r + pr, c : c + pc]
                            for h in handlings:
                                if h == "none":
                                    x = rectify(z[..., r : r + pr, c : c + pc])
                                elif h == "oracle-zero" and fault == "zero":
                                    # The dropout protocol's own arithmetic: prepared test times the keep mask.
                                    x = test.emg[..., r : r + pr, c : c + pc] * keep_patch[:, None].astype(np.float32)
                                else:
                                    source, how = h.split("-")
                                    bad = affected if source == "oracle" else detected
                                    assert bad is not None  # detect-* handlings have a monitor (checked)
                                    x = rectify(mitigate(z, bad, how)[..., r : r + pr, c : c + pc])
                                inputs[h].append(x)
                        for h in handlings:
                            stack = torch.from_numpy(np.stack(inputs[h])).to(device)  # (m, S, G, T, p, q)
                            m = stack.shape[0]
                            for s0 in range(0, n_seg, max(1, batch_size)):
                                part = stack[:, s0 : s0 + batch_size]
                                s = part.shape[1]
                                part = part.reshape(m * s, *part.shape[2:])  # (m * s, G, T, p, q)
                                pred = model.forward_windows(part, window_samples, step_samples).argmax(-1)
                                pred = pred.reshape(m, s, n_win)
                                target = gesture[s0 : s0 + s].view(1, s, 1)
                                correct[h][m0 : m0 + m] += (pred == target).sum(dim=(1, 2)).cpu().numpy()
                    bar.update(len(chunk))
                n_scored = n_seg * n_win * len(offsets)
                repeat = n_bank if rate == 0.0 else 1
                for h in handlings:
                    acc = np.repeat(correct[h] / n_scored, repeat)
                    rows.extend(
                        {"subject": test.subject, "fault": fault, "rate": rate, "mask": i, "handling": h,
                         "accuracy": float(a), "n_windows": n_scored}
                        for i, a in enumerate(acc)
                    )
                if monitor is not None and any(h.startswith("detect") for h in handlings):
                    for i, cnt in enumerate(np.repeat(counts, repeat, axis=0)):
                        det_rows.append({"subject": test.subject, "fault": fault, "rate": rate, "mask": i,
                                         "tp": int(cnt[0]), "fp": int(cnt[1]), "fn": int(cnt[2]), "tn": int(cnt[3])})
    finally:
        bar.close()
        model.train(was_training)
    detection = pd.DataFrame(det_rows, columns=["subject", "fault", "rate", "mask", "tp", "fp", "fn", "tn"])
    return FaultResult(per_mask=pd.DataFrame(rows), detection=detection)


def recording_derivation(cfg: dict) -> np.ndarray | None:
    """The contact->channel matrix of a run's data, or None for a monopolar recording.

    ``faults.derivation`` ``auto``: what the run's source declares
    (:meth:`robustemg.sources.Source.geometry`: the database is differential;
    a synthetic file what its ``data.synthetic.recording`` says).
    ``differential`` forces the derivation on the declared grids (with their
    channel order, column-major where none is declared).
    """
    from ..data.derivation import derivation_matrix
    from ..sources import get_source

    choice = cfg["faults"]["derivation"]
    geometry = get_source(cfg["data"]["source"]).geometry(cfg["data"])
    if choice == "auto":
        choice = geometry.recording
    if choice == "monopolar":
        return None
    order = geometry.channel_order or "column-major"
    return derivation_matrix(
        geometry.n_grids, order if isinstance(order, str) else np.asarray(order), geometry.shape
    )


def raw_test_contacts(cfg: dict, path, raw_test: Segments) -> np.ndarray | None:
    """The contacts behind a differential subject's test segments, or None.

    Asks the run's source (:meth:`robustemg.sources.Source.raw_contacts`):
    for a synthetic file the contacts are simulated again from the settings
    the file stores and checked against ``raw_test`` (a ValueError naming
    the file if they do not derive to its channels); None for recordings
    (contacts unknown).

    Parameters
    ----------
    cfg : dict
        The run's config (its ``data`` section).
    path : str or Path
        The subject file.
    raw_test : Segments
        The test repetitions as loaded from ``path`` with the config's
        ``data`` settings (``select_repetitions``: file order).

    Returns
    -------
    ndarray of float32, shape of ``raw_test.emg``, or None
    """
    from ..sources import get_source

    return get_source(cfg["data"]["source"]).raw_contacts(cfg["data"], path, raw_test)


def run_fault_protocol(cfg: dict, run, model: Decoder, banks: MaskBanks, *, logger=None,
                       progress: bool = True) -> FaultResult:
    """Load the run's raw segments, fit the monitor on training, evaluate, log.

    Logs (when ``logger`` is given) ``faults/per_mask.csv`` and
    ``faults/detection.csv`` (with model and augmentation columns),
    ``faults/settings.json``, the ``fault_*`` metrics and ``seconds_faults``.
    """
    import time

    from ..sources import get_source

    t0 = time.perf_counter()
    f = cfg["faults"]
    data, pre = cfg["data"], cfg["preprocess"]
    source = get_source(data["source"])
    segments = source.load_segments(run.path, data, cfg.get("subject"), train_session=cfg.get("session"))
    # The source's splits, as the run was prepared (flexemg: the training session's trials).
    train_reps, test_reps = source.splits(data, int(cfg["subject"]), pre)
    raw_test = segments.select_repetitions(test_reps)
    raw_train = segments.select_repetitions(train_reps)
    prepared = run.prepared
    groups = source.test_groups(data, int(cfg["subject"]), prepared.test)
    if groups is not None:
        # A source with test sessions: the fault table is the run's own session (its acc_<rate>),
        # raw and prepared test segments selected alike (both in file order).
        index = groups[source.primary_group(data, int(cfg["subject"]), train_session=cfg.get("session"))]
        prepared = replace(prepared, test=prepared.test.select(index))
        raw_test = raw_test.select(index)
    derivation = recording_derivation(cfg)
    contacts = raw_test_contacts(cfg, run.path, raw_test) if derivation is not None else None
    thresholds = QualityThresholds.from_dict(f["detector"], name="faults.detector")
    monitor = QualityMonitor(segments.fs, thresholds).fit(raw_train.emg)
    del raw_train
    shifts = cfg["augment"].get("shifts")
    offsets = [tuple(o) for o in shifts] if f["offsets"] == "all" and shifts is not None else f["offsets"]
    result = evaluate_faults(
        model, raw_test, prepared, banks, window_samples=run.window_samples,
        step_samples=run.step_samples, monitor=monitor, faults=f["types"], rates=f["rates"],
        n_masks=f["n_masks"], offsets=offsets, handlings=f["handlings"],
        ranges=FaultRanges.from_dict(f["ranges"], name="faults.ranges"),
        derivation=derivation, contacts=contacts, seed=f["seed"],
        batch_size=cfg["evaluate"]["batch_size"], progress=progress,
    )
    seconds = time.perf_counter() - t0
    if logger is not None:
        tag = {"model": cfg["model"], "augmentation": cfg["augmentation"]}
        logger.log_dataframe(result.per_mask.assign(**tag), "faults/per_mask.csv")
        logger.log_dataframe(result.detection.assign(**tag), "faults/detection.csv")
        logger.log_dict({"faults": f, "thresholds": thresholds.as_dict(), "mains_hz": monitor.mains_hz_,
                         "bad_at_fit": monitor.bad_at_fit_}, "faults/settings.json")
        logger.log_metrics({**result.metrics(), "seconds_faults": seconds})
    return result


def format_fault_table(result: FaultResult, rates: Sequence[float] | None = None) -> str:
    """The fault x rate x handling accuracy table (percent) and the detector's precision/recall."""
    table = result.accuracy_table()
    if rates is not None:
        table = table[table.index.get_level_values("rate").isin([float(r) for r in rates])]
    table = (100 * table).round(1)
    table.index = [f"{f} {round(r * 100)}%" for f, r in table.index]
    det = result.detector_table()
    lines = ["accuracy (%) by fault, rate and handling", table.to_string()]
    if len(det):
        det = det[["precision", "recall", "false_alarm_rate"]].round(3)
        det.index = [f"{f} {round(r * 100)}%" for f, r in det.index]
        lines += ["", "detector (windows of the labelled part, all electrodes)", det.to_string()]
    return "\n".join(lines)
