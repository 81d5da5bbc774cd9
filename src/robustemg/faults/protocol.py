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


@dataclass(frozen=True)
class _RatePlan:
    """The test masks scored at one rate.

    Attributes
    ----------
    rate : float
        The dropout rate of the bank.
    n_bank : int
        Bank masks the rate stands for (``n_masks`` of them at most).
    masks : ndarray of bool, shape (m, n_grids, p, q)
        The masks scored: the first ``n_bank``; at rate 0 only the first (all
        of them are empty), its scores repeated ``n_bank`` times in the table.
    """

    rate: float
    n_bank: int
    masks: np.ndarray

    @property
    def repeat(self) -> int:
        """How many table rows each scored mask gives (``n_bank`` at rate 0, else 1)."""
        return self.n_bank if self.rate == 0.0 else 1


@dataclass(frozen=True)
class _Scoring:
    """What stays fixed while the protocol loops over faults, rates, masks and offsets.

    Attributes
    ----------
    model : Decoder
        The model, in eval mode while the protocol runs.
    device : torch.device
        Where the model's inputs go.
    raw_test : Segments
        Raw test segments (mV) with their context, ``emg`` (S, G, context + T + context, rows, cols).
    prepared : PreparedSubject
        The run's prepared subject (test split, band, z-score statistics).
    handlings : tuple of str
        From :data:`robustemg.faults.mitigation.HANDLINGS`.
    monitor : QualityMonitor or None
        The fitted quality monitor (the ``detect-*`` handlings need it).
    window_samples, step_samples, n_win : int
        Window geometry and windows per labelled segment.
    batch_size : int
        Segments per forward pass.
    patch : (int, int)
        The model's patch ``(p, q)``.
    offsets : list of (int, int)
        The shift offsets ``(row, col)`` of the patch scored.
    clean_z : ndarray of float32, shape (S, G, T, rows, cols)
        The clean test segments prepared (signed), the ``zero`` fault's input.
    gesture : torch.Tensor of int, shape (S,)
        The test segments' gestures, on ``device``.
    ranges, derivation, contacts
        As :func:`evaluate_faults` takes them.
    first_win, last_win : int
        The monitor windows wholly inside the labelled part (their flags are scored).
    """

    model: Decoder
    device: torch.device
    raw_test: Segments
    prepared: PreparedSubject
    handlings: tuple[str, ...]
    monitor: QualityMonitor | None
    window_samples: int
    step_samples: int
    n_win: int
    batch_size: int
    patch: tuple[int, int]
    offsets: list[tuple[int, int]]
    clean_z: np.ndarray
    gesture: torch.Tensor
    ranges: FaultRanges | None
    derivation: np.ndarray | None
    contacts: np.ndarray | None
    first_win: int
    last_win: int

    @property
    def detect(self) -> bool:
        """True when the monitor runs: it is given and a ``detect-*`` handling asks for it."""
        return self.monitor is not None and any(h.startswith("detect") for h in self.handlings)

    def rectify(self, x: np.ndarray) -> np.ndarray:
        """The decoder's input: rectified for the networks, signed for the LDA."""
        return np.abs(x) if getattr(self.model, "rectified_input", True) else np.asarray(x)


def _check_fault_inputs(
    model: Decoder, raw_test: Segments, prepared: PreparedSubject, *, window_samples: int,
    monitor: QualityMonitor | None, faults: Sequence[str], handlings: Sequence[str],
    contacts: np.ndarray | None, n_masks: int | None,
) -> tuple[str, ...]:
    """Check :func:`evaluate_faults`'s inputs (a ValueError naming the parameter); the handlings as a tuple."""
    test = prepared.test
    _check_inputs(model, test, window_samples)
    for f in faults:
        check_fault_type(f, "faults")
    handlings = _check_handlings(handlings)
    if any(h.startswith("detect") for h in handlings) and monitor is None:
        raise ValueError("monitor: the detect-* handlings need a fitted QualityMonitor")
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
    return handlings


def _plan(banks: MaskBanks, rates: Sequence[float], n_masks: int | None) -> list[_RatePlan]:
    """The masks scored at each rate, in the order of ``rates`` (a ValueError for a rate the bank lacks)."""
    plan = []
    for rate in rates:
        rate = float(rate)
        if rate not in banks.test:
            raise ValueError(f"rate {rate} has no test masks in the bank (has {sorted(banks.test)})")
        masks = np.asarray(banks.test[rate], dtype=bool)
        n_bank = len(masks) if n_masks is None else min(int(n_masks), len(masks))
        plan.append(_RatePlan(rate, n_bank, masks[:1] if rate == 0.0 else masks[:n_bank]))
    return plan


def _inject(
    sc: _Scoring, fault: str, patch_mask: np.ndarray, offset: tuple[int, int], seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fault the raw test segments at one mask placed at one offset, and prepare them.

    Parameters
    ----------
    sc : _Scoring
    fault : str
        The fault type.
    patch_mask : ndarray of bool, shape (G, p, q)
        The faulty electrodes of the patch.
    offset : (int, int)
        Where the patch sits on the grids.
    seed : int
        The fault's seed (one per fault, rate, mask, offset).

    Returns
    -------
    raw : ndarray of float32, shape (S, G, context + T + context, rows, cols)
        The faulted raw segments (mV), what the monitor reads.
    affected : ndarray of bool, shape (G, rows, cols)
        The channels the fault reaches (the oracle mask).
    z : ndarray of float32, shape (S, G, T, rows, cols)
        The faulted segments prepared (signed); for ``zero`` the clean ones with the
        affected channels zeroed (the paper's dropout after preprocessing).
    """
    raw_test, prepared = sc.raw_test, sc.prepared
    (r, c), (pr, pc) = offset, sc.patch
    grid_mask = np.zeros((prepared.test.n_grids, *raw_test.emg.shape[-2:]), dtype=bool)  # the mask on the whole grids
    grid_mask[:, r : r + pr, c : c + pc] = patch_mask
    faulted = inject_fault(
        raw_test.emg, fault, grid_mask, fs=raw_test.fs, ranges=sc.ranges, derivation=sc.derivation,
        contacts=sc.contacts, seed=seed,
    )
    affected = faulted.affected
    if fault == "zero":
        z = np.where(affected[:, None], np.float32(0), sc.clean_z)
    else:
        z = _preprocess(faulted.emg, prepared, raw_test.fs, raw_test.context_samples)
    return faulted.emg, affected, z


def _detect(sc: _Scoring, raw: np.ndarray, affected: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The monitor's flags on a faulted recording, and their confusion counts against the oracle.

    Parameters
    ----------
    sc : _Scoring
        With a monitor.
    raw : ndarray, shape (S, G, context + T + context, rows, cols)
        The faulted raw segments.
    affected : ndarray of bool, shape (G, rows, cols)
        The oracle mask.

    Returns
    -------
    detected : ndarray of bool, shape (S, G, T, rows, cols)
        The per-sample flags over the labelled part (what ``detect-*`` mitigates).
    counts : ndarray of int64, shape (4,)
        ``tp, fp, fn, tn`` over the monitor windows wholly inside the labelled
        part, every electrode.
    """
    assert sc.monitor is not None  # _Scoring.detect
    ctx = sc.raw_test.context_samples
    report = sc.monitor.score(raw)
    bad_w = report.bad[:, sc.first_win : sc.last_win]  # (S, n, G, rows, cols)
    truth = np.broadcast_to(affected, bad_w.shape)
    counts = np.array([
        (bad_w & truth).sum(), (bad_w & ~truth).sum(), (~bad_w & truth).sum(), (~bad_w & ~truth).sum(),
    ], dtype=np.int64)
    detected = report.sample_mask(sc.raw_test.n_samples, start=ctx)[:, :, : sc.prepared.test.n_samples]
    return detected, counts


def _handle(
    sc: _Scoring, handling: str, fault: str, z: np.ndarray, affected: np.ndarray,
    detected: np.ndarray | None, offset: tuple[int, int],
) -> np.ndarray:
    """The model's input under one handling: the patch at ``offset``, mitigated or not.

    Parameters
    ----------
    sc : _Scoring
    handling : str
        ``none``, ``oracle-zero``, ``oracle-interpolate``, ``detect-zero`` or ``detect-interpolate``.
    fault : str
        The fault type (``zero`` with ``oracle-zero`` is the dropout protocol's arithmetic).
    z : ndarray of float32, shape (S, G, T, rows, cols)
        The faulted segments prepared.
    affected : ndarray of bool, shape (G, rows, cols)
        The oracle mask.
    detected : ndarray of bool, shape (S, G, T, rows, cols), or None
        The monitor's flags (None without a monitor).
    offset : (int, int)
        The patch's offset.

    Returns
    -------
    ndarray of float32, shape (S, G, T, p, q)
    """
    (r, c), (pr, pc) = offset, sc.patch
    if handling == "none":
        return sc.rectify(z[..., r : r + pr, c : c + pc])
    if handling == "oracle-zero" and fault == "zero":
        # The dropout protocol's own arithmetic: prepared test times the keep mask.
        keep_patch = ~affected[:, r : r + pr, c : c + pc]
        return sc.prepared.test.emg[..., r : r + pr, c : c + pc] * keep_patch[:, None].astype(np.float32)
    source, how = handling.split("-")
    bad = affected if source == "oracle" else detected
    assert bad is not None  # detect-* handlings have a monitor (checked)
    return sc.rectify(mitigate(z, bad, how)[..., r : r + pr, c : c + pc])


def _score(sc: _Scoring, inputs: list[np.ndarray]) -> np.ndarray:
    """Correct windows of each mask's input, scored in batches of ``batch_size`` segments.

    Parameters
    ----------
    sc : _Scoring
    inputs : list of m ndarrays of shape (S, G, T, p, q)
        One handling's inputs, one per mask of a chunk.

    Returns
    -------
    ndarray of int64, shape (m,)
        Windows whose prediction is the segment's gesture, over all segments.
    """
    stack = torch.from_numpy(np.stack(inputs)).to(sc.device)  # (m, S, G, T, p, q)
    m, n_seg = stack.shape[:2]
    correct = np.zeros(m, dtype=np.int64)
    for s0 in range(0, n_seg, max(1, sc.batch_size)):
        part = stack[:, s0 : s0 + sc.batch_size]
        s = part.shape[1]
        part = part.reshape(m * s, *part.shape[2:])  # (m * s, G, T, p, q)
        pred = sc.model.forward_windows(part, sc.window_samples, sc.step_samples).argmax(-1)
        pred = pred.reshape(m, s, sc.n_win)
        target = sc.gesture[s0 : s0 + s].view(1, s, 1)
        correct += (pred == target).sum(dim=(1, 2)).cpu().numpy()
    return correct


def _score_chunk(
    sc: _Scoring, fault: str, chunk: np.ndarray, seeds: list[list[int]],
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Inject, handle and score a chunk of masks at every offset.

    Parameters
    ----------
    sc : _Scoring
    fault : str
    chunk : ndarray of bool, shape (m, G, p, q)
        The masks scored together (their inputs share forward passes).
    seeds : list of m lists of int
        ``seeds[j][oi]``: the fault's seed for mask ``j`` at offset ``oi``.

    Returns
    -------
    correct : dict of str -> ndarray of int64, shape (m,)
        Correct windows per handling, summed over the offsets.
    counts : ndarray of int64, shape (m, 4)
        The monitor's ``tp, fp, fn, tn`` (zeros without a monitor).
    """
    correct = {h: np.zeros(len(chunk), dtype=np.int64) for h in sc.handlings}
    counts = np.zeros((len(chunk), 4), dtype=np.int64)
    for oi, offset in enumerate(sc.offsets):
        inputs: dict[str, list[np.ndarray]] = {h: [] for h in sc.handlings}
        for j, patch_mask in enumerate(chunk):
            raw, affected, z = _inject(sc, fault, patch_mask, offset, seeds[j][oi])
            detected = None
            if sc.detect:
                detected, cnt = _detect(sc, raw, affected)
                counts[j] += cnt
            for h in sc.handlings:
                inputs[h].append(_handle(sc, h, fault, z, affected, detected, offset))
        for h in sc.handlings:
            correct[h] += _score(sc, inputs[h])
    return correct, counts


def _rate_rows(
    sc: _Scoring, fault: str, plan: _RatePlan, correct: dict[str, np.ndarray], counts: np.ndarray,
) -> tuple[list[dict], list[dict]]:
    """The result rows of one fault at one rate: accuracies per (mask, handling), detector counts per mask.

    ``correct[h]`` and ``counts`` have one entry per scored mask (shape (m,) and (m, 4)); at
    rate 0 each is repeated ``plan.n_bank`` times, so the table has a row per bank mask.
    """
    subject = sc.prepared.test.subject
    n_scored = sc.prepared.test.n_segments * sc.n_win * len(sc.offsets)
    rows: list[dict] = []
    for h in sc.handlings:
        acc = np.repeat(correct[h] / n_scored, plan.repeat)
        rows.extend(
            {"subject": subject, "fault": fault, "rate": plan.rate, "mask": i, "handling": h,
             "accuracy": float(a), "n_windows": n_scored}
            for i, a in enumerate(acc)
        )
    det_rows: list[dict] = []
    if sc.detect:
        for i, cnt in enumerate(np.repeat(counts, plan.repeat, axis=0)):
            det_rows.append({"subject": subject, "fault": fault, "rate": plan.rate, "mask": i,
                             "tp": int(cnt[0]), "fp": int(cnt[1]), "fn": int(cnt[2]), "tn": int(cnt[3])})
    return rows, det_rows


def _score_rate(
    sc: _Scoring, fault: str, plan: _RatePlan, seed_prefix: tuple[int, int, int], masks_per_pass: int, bar,
) -> tuple[list[dict], list[dict]]:
    """Score one fault at one rate: its masks in chunks of ``masks_per_pass``, every offset, every handling.

    Parameters
    ----------
    sc : _Scoring
    fault : str
    plan : _RatePlan
        The rate's masks, shape (m, G, p, q).
    seed_prefix : (int, int, int)
        ``(seed, fault index, rate index)``: mask ``i`` at offset ``oi`` is faulted with
        the seed drawn from ``SeedSequence([*seed_prefix, i, oi])``, whatever the chunking.
    masks_per_pass : int
        Masks whose inputs share forward passes.
    bar : tqdm
        Advanced by the masks scored.

    Returns
    -------
    rows, det_rows : list of dict
        The rows of :attr:`FaultResult.per_mask` and :attr:`FaultResult.detection`.
    """
    masks = plan.masks
    correct = {h: np.zeros(len(masks), dtype=np.int64) for h in sc.handlings}
    counts = np.zeros((len(masks), 4), dtype=np.int64)
    for m0 in range(0, len(masks), masks_per_pass):
        chunk = masks[m0 : m0 + masks_per_pass]
        seeds = [[int(_seed(*seed_prefix, m0 + j, oi).generate_state(1)[0]) for oi in range(len(sc.offsets))]
                 for j in range(len(chunk))]
        chunk_correct, counts[m0 : m0 + len(chunk)] = _score_chunk(sc, fault, chunk, seeds)
        for h in sc.handlings:
            correct[h][m0 : m0 + len(chunk)] = chunk_correct[h]
        bar.update(len(chunk))
    return _rate_rows(sc, fault, plan, correct, counts)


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
    handlings = _check_fault_inputs(
        model, raw_test, prepared, window_samples=window_samples, monitor=monitor, faults=faults,
        handlings=handlings, contacts=contacts, n_masks=n_masks,
    )
    test = prepared.test
    device = _model_device(model)
    patch = check_patch_inputs(model, test, banks)
    offsets = resolve_offsets(offsets, raw_test.emg.shape[-2:], patch)
    n_win = n_windows(test.n_samples, window_samples, step_samples)
    gesture = torch.from_numpy(test.gesture).to(device)
    ctx = raw_test.context_samples
    clean_z = _preprocess(raw_test.emg, prepared, raw_test.fs, ctx)  # (S, G, T, rows, cols), signed
    w_det = monitor.window_samples if monitor is not None else 1
    sc = _Scoring(
        model=model, device=device, raw_test=raw_test, prepared=prepared, handlings=handlings,
        monitor=monitor, window_samples=window_samples, step_samples=step_samples, n_win=n_win,
        batch_size=batch_size, patch=patch, offsets=offsets, clean_z=clean_z, gesture=gesture,
        ranges=ranges, derivation=derivation, contacts=contacts,
        # Monitor windows wholly inside the labelled part (their flags are scored).
        first_win=-(-ctx // w_det), last_win=(ctx + test.n_samples) // w_det,
    )
    plan = _plan(banks, rates, n_masks)
    from tqdm.auto import tqdm

    bar = tqdm(total=len(faults) * sum(len(p.masks) for p in plan), desc="fault protocol", unit="mask",
               disable=not progress, mininterval=1.0)
    was_training = model.training
    try:
        model.eval()
        rows: list[dict] = []
        det_rows: list[dict] = []
        masks_per_pass = max(1, batch_size // test.n_segments)
        for fi, fault in enumerate(faults):
            for ri, rate_plan in enumerate(plan):
                # One seed stream per fault, rate, mask and offset: (seed, fi, ri, mask, offset).
                r_rows, r_det = _score_rate(sc, fault, rate_plan, (seed, fi, ri), masks_per_pass, bar)
                rows.extend(r_rows)
                det_rows.extend(r_det)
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
        primary = source.primary_group(data, int(cfg["subject"]), train_session=cfg.get("session"))
        if primary is None:
            raise ValueError(f"source {data['source']!r}: test_groups gave groups {sorted(groups)} "
                             "but primary_group gave None; expected the group whose scores are the run's")
        index = groups[primary]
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
