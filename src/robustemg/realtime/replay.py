"""Replay of recorded segments through a :class:`StreamingDecoder`: step latency and decisions."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .decoder import StreamingDecoder

__all__ = ["ReplayReport", "replay"]


@dataclass
class ReplayReport:
    """What :func:`replay` measured.

    Attributes
    ----------
    step_ms : ndarray of float, shape (n_steps,)
        Wall time of each :meth:`StreamingDecoder.push` that returned scores, in ms.
    late_steps : int
        Steps whose processing ran past the arrival of the next chunk (real-time
        replay only; 0 with ``speed=0``).
    segments : pandas.DataFrame
        One row per replayed segment: ``segment, gesture, repetition, n_steps,
        step_accuracy`` (scored windows inside the labelled part whose argmax is the
        gesture) and ``decision`` (the majority of the last ``vote_steps`` predictions
        at the end of the labelled part) with ``correct``, and ``dropped_chunks``
        (chunks in which the decoder dropped at least one electrode for bad samples).
    """

    step_ms: np.ndarray
    late_steps: int
    segments: pd.DataFrame

    def percentiles(self) -> dict[str, float]:
        """``p50, p90, p99, max`` of the step times in ms."""
        p50, p90, p99 = np.percentile(self.step_ms, [50, 90, 99])
        return {"p50": p50, "p90": p90, "p99": p99, "max": float(self.step_ms.max())}


def replay(
    decoder: StreamingDecoder,
    segments,
    *,
    speed: float = 1.0,
    vote_steps: int = 10,
    clock: Callable[[], float] | None = None,
    sleep: Callable[[float], None] | None = None,
) -> ReplayReport:
    """Stream raw segments through ``decoder``, one after another, at real time or faster.

    Each segment (raw signal with its context, as loaded) is a separate stream: the
    decoder is reset before it, fed ``step_samples`` chunks from its first sample,
    and the windows that lie inside the labelled part are scored against the
    segment's gesture.

    Parameters
    ----------
    decoder : StreamingDecoder
    segments : robustemg.data.Segments
        Raw (unfiltered) segments, ``emg`` ``(n, n_grids, n_samples, rows, cols)``, with
        ``context_samples`` on each side of the labelled part.
    speed : float
        1 replays at the recording's pace (a chunk every ``step_samples / fs`` s), 2
        twice as fast, 0 as fast as possible.
    vote_steps : int
        Predictions in the majority vote of the decision.
    clock, sleep : callable, optional
        ``time.perf_counter`` and ``time.sleep`` by default (tests pass fakes).

    Returns
    -------
    ReplayReport
    """
    if not (isinstance(speed, int | float) and speed >= 0 and math.isfinite(speed)):
        raise ValueError(f"speed={speed!r}: expected a number >= 0 (0 = as fast as possible)")
    if isinstance(vote_steps, bool) or not isinstance(vote_steps, int) or vote_steps < 1:
        raise ValueError(f"vote_steps must be an int >= 1, got {vote_steps!r}")
    clock = clock or time.perf_counter
    sleep = sleep or time.sleep
    step, window = decoder.step_samples, decoder.window_samples
    period_s = step / decoder.fs / speed if speed > 0 else 0.0
    first, last = segments.context_samples, segments.context_samples + segments.labelled_samples
    times, rows, late = [], [], 0
    for index in range(segments.n_segments):
        decoder.reset()
        gesture = int(segments.gesture[index])
        predictions = []
        dropped_chunks = 0
        due = clock()
        for start in range(0, segments.n_samples - step + 1, step):
            if period_s:
                due += period_s  # the chunk is complete at this time
                wait = due - clock()
                if wait > 0:
                    sleep(wait)
                elif start:
                    late += 1
            t0 = clock()
            scores = decoder.push(segments.emg[index, :, start : start + step])
            elapsed = clock() - t0
            dropped_chunks += bool(decoder.dropped.any())
            end = start + step  # the window ends with this chunk
            if scores is None:
                continue
            times.append(elapsed * 1e3)
            if end - window >= first and end <= last:
                predictions.append(int(np.argmax(scores)))
        votes = np.bincount(predictions[-vote_steps:], minlength=decoder.n_outputs)
        decision = int(votes.argmax()) if predictions else -1
        rows.append(
            {
                "segment": index,
                "gesture": gesture,
                "repetition": int(segments.repetition[index]),
                "n_steps": len(predictions),
                "step_accuracy": float(np.mean(np.equal(predictions, gesture)))
                if predictions
                else float("nan"),
                "decision": decision,
                "correct": decision == gesture,
                "dropped_chunks": dropped_chunks,
            }
        )
    if not times:
        raise ValueError(
            f"no segment is long enough for a window: {segments.n_samples} samples, window {window}"
        )
    return ReplayReport(step_ms=np.asarray(times), late_steps=late, segments=pd.DataFrame(rows))
