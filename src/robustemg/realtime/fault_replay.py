"""Replay of recorded segments with a contact fault injected mid-stream: detection and decisions.

:func:`replay_fault` streams each raw segment through several decoders (the same
model; with the quality monitor and a mitigation, without, or with the true faulty
electrodes zeroed from the onset: the paper's dropout, :class:`OracleMask`) and
reports, per segment, the majority decisions just before the fault's onset and at the
end of the labelled part, when each faulty electrode was first flagged, and the time
of each step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .decoder import StreamingDecoder

__all__ = ["FaultReplay", "OracleMask", "replay_fault"]


class OracleMask:
    """Stands in for a decoder's monitor: the true faulty electrodes, bad from the fault's onset.

    It has the part of :class:`~robustemg.realtime.quality_stream.StreamingQuality` the
    decoder uses (``push``, ``reset``, ``bad``), so a decoder built with a monitor and
    given this instead (``decoder.quality = OracleMask(...)``) zeroes exactly the faulty
    electrodes from the onset sample on: the paper's dropout of them.

    Parameters
    ----------
    mask : ndarray of bool, shape (n_grids, R, C)
    onset : int
        Sample of each stream (since the last reset) from which they are bad.
    """

    def __init__(self, mask: np.ndarray, onset: int):
        self.mask, self.onset = np.asarray(mask, dtype=bool), int(onset)
        self.events: list = []
        self.reset()

    def reset(self) -> None:
        self.n_received = 0
        self.bad = np.zeros(self.mask.shape, dtype=bool)

    def criteria(self) -> np.ndarray:
        """``"oracle"`` where :attr:`bad`, ``""`` elsewhere (what :class:`StreamingQuality` names)."""
        return np.where(self.bad, "oracle", "").astype(object)

    def push(self, chunk: np.ndarray) -> np.ndarray:
        n = np.shape(chunk)[1]
        t = self.n_received + np.arange(n)
        self.n_received += n
        self.bad = self.mask & (self.n_received > self.onset)
        return (t >= self.onset)[:, None, None, None] & self.mask[None]


@dataclass
class FaultReplay:
    """What :func:`replay_fault` measured.

    Attributes
    ----------
    segments : pandas.DataFrame
        One row per segment and decoder: ``segment, gesture, decoder``, ``before``
        (the majority of the last ``vote_steps`` predictions whose window ends before
        the onset and inside the labelled part; -1 if none), ``after`` (at the end of
        the labelled part) and ``correct_before``, ``correct_after``.
    latency_ms : pandas.DataFrame
        One row per segment and faulty electrode (of the decoders with a monitor, the
        first): ``segment, grid, row, col``, ``latency_ms`` (from the onset to the end of
        the window that flagged it; NaN if never flagged), ``criterion``.
    step_ms : dict of str to ndarray
        Wall time of each scored :meth:`~StreamingDecoder.push`, per decoder.
    """

    segments: pd.DataFrame
    latency_ms: pd.DataFrame
    step_ms: dict

    def accuracy(self) -> pd.DataFrame:
        """Share of correct decisions before and after the fault, one row per decoder."""
        return self.segments.groupby("decoder", sort=False)[["correct_before", "correct_after"]].mean()

    def percentiles(self, name: str) -> dict[str, float]:
        """``p50, p90, p99, max`` of decoder ``name``'s step times in ms."""
        t = self.step_ms[name]
        p50, p90, p99 = np.percentile(t, [50, 90, 99])
        return {"p50": p50, "p90": p90, "p99": p99, "max": float(t.max())}


def _vote(predictions: list[int], n_outputs: int, vote_steps: int) -> int:
    if not predictions:
        return -1
    return int(np.bincount(predictions[-vote_steps:], minlength=n_outputs).argmax())


def replay_fault(
    decoders: dict[str, StreamingDecoder],
    segments,
    faulted: np.ndarray,
    mask: np.ndarray,
    onset: int,
    *,
    vote_steps: int = 10,
) -> FaultReplay:
    """Stream each faulted segment through every decoder, as fast as possible.

    Parameters
    ----------
    decoders : dict of str to StreamingDecoder
        The same model's decoders, by the name to report (each reset before each segment).
    segments : robustemg.data.Segments
        The raw segments (their gestures, context and labelled part).
    faulted : ndarray, shape of ``segments.emg``
        The raw signal with the fault from sample ``onset`` of each segment on.
    mask : ndarray of bool, shape (n_grids, R, C)
        The faulty electrodes.
    onset : int
        First faulty sample of each segment.
    vote_steps : int
        Predictions in a majority decision.

    Returns
    -------
    FaultReplay
    """
    first_dec = next(iter(decoders.values()))
    step, window, fs = first_dec.step_samples, first_dec.window_samples, first_dec.fs
    first, last = segments.context_samples, segments.context_samples + segments.labelled_samples
    watched = next((name for name, d in decoders.items() if d.quality is not None
                    and not isinstance(d.quality, OracleMask)), None)
    rows, lat_rows = [], []
    times: dict[str, list[float]] = {name: [] for name in decoders}
    electrodes = np.argwhere(mask)
    for index in range(segments.n_segments):
        gesture = int(segments.gesture[index])
        for name, dec in decoders.items():
            dec.reset()
            before: list[int] = []
            after: list[int] = []
            flagged_at = np.full(len(electrodes), -1)
            criterion = [""] * len(electrodes)
            for start in range(0, segments.n_samples - step + 1, step):
                t0 = time.perf_counter()
                scores = dec.push(faulted[index, :, start : start + step])
                elapsed = time.perf_counter() - t0
                end = start + step
                if name == watched and dec.quality is not None:
                    bad = dec.quality.bad[tuple(electrodes.T)]
                    names = dec.quality.criteria()
                    for i in np.flatnonzero(bad & (flagged_at < 0)):
                        flagged_at[i] = end
                        criterion[i] = names[tuple(electrodes[i])]
                if scores is None:
                    continue
                times[name].append(elapsed * 1e3)
                if end - window >= first and end <= last:
                    (before if end <= onset else after).append(int(np.argmax(scores)))
            b, a = _vote(before, dec.n_outputs, vote_steps), _vote(after, dec.n_outputs, vote_steps)
            rows.append({"segment": index, "gesture": gesture, "decoder": name, "before": b, "after": a,
                         "correct_before": b == gesture, "correct_after": a == gesture})
            if name == watched:
                for (g, r, c), at, crit in zip(electrodes, flagged_at, criterion, strict=True):
                    # The flag is known at the end of the chunk that completed the flagging window.
                    ms = 1e3 * (at - onset) / fs if at >= 0 else np.nan
                    lat_rows.append({"segment": index, "grid": int(g), "row": int(r), "col": int(c),
                                     "latency_ms": ms, "criterion": crit})
    return FaultReplay(pd.DataFrame(rows), pd.DataFrame(lat_rows),
                       {k: np.asarray(v) for k, v in times.items()})
