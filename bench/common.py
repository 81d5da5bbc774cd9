"""Helpers the bench scripts share: timing, the full-size synthetic subject, machine facts."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

#: Where the full-size synthetic subject used by the benches is cached (ignored by git).
BENCH_DATA = Path(__file__).resolve().parent.parent / "data" / "bench"


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (Linux), else platform.processor()."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine_line(threads: int) -> str:
    """One line naming the machine and the torch thread count the figures were taken with."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"machine: {cpu_name()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{threads} torch thread(s), load average {load:.1f} at start"
    )


def timed(function: Callable[[], object]) -> tuple[float, object]:
    """Wall time in seconds of one call, and its result."""
    start = time.perf_counter()
    result = function()
    return time.perf_counter() - start, result


def repeat_times(function: Callable[[], object], repeats: int, warmup: int = 1) -> list[float]:
    """Wall times (s) of ``repeats`` calls after ``warmup`` untimed calls."""
    for _ in range(warmup):
        function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return times


def median(values: list[float]) -> float:
    return statistics.median(values)


def full_size_subject(seed_subject: int = 1, *, context_s: float = 0.25):
    """Load the full-size synthetic subject (65 gestures x 5 repetitions, 2048 Hz).

    Writes ``data/bench/s{n}.mat`` on first use (about a minute or two) and reuses it.

    Returns
    -------
    robustemg.data.Segments
    """
    from robustemg.data import load_subject
    from robustemg.simulation.synthetic import ensure_subject_file

    path = ensure_subject_file(BENCH_DATA, seed_subject)
    return load_subject(path, context_s=context_s)


def random_prepared(
    seed: int, n_segments: int, fs: float = 2048.0, duration_s: float = 1.2, n_classes: int = 65
):
    """Random rectified float32 segments of the prepared size (timings depend on shapes only)."""
    from robustemg.data import Segments
    from robustemg.data.windows import seconds_to_samples

    rng = np.random.default_rng(seed)
    n_samples = seconds_to_samples(duration_s, fs)
    emg = rng.standard_normal((n_segments, 2, n_samples, 8, 8), dtype=np.float32)
    np.abs(emg, out=emg)
    return Segments(
        emg=emg,
        gesture=np.arange(n_segments) % n_classes,
        repetition=np.where(np.arange(n_segments) % 2 == 0, 2, 5),
        fs=fs,
        subject="random",
    )
